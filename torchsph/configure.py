"""The config as a whole, with the scenes: Hydra registration of every schema, the list of
schemas, and validation of a whole config.

``torchsph.config`` holds the typed schemas and the checks of the settings, below the scenes
(which use its helpers); what needs the scene registry sits here, above them, so that the
imports go one way: config <- scenes <- configure <- app.
"""
from __future__ import annotations

import dataclasses

from .config import Config, ConfigError, OutputConfig, RunConfig, SolverConfig, conf_dir
from .config import validate as validate_settings
from .scenes import SCENES, scene_h_over_dx


def register_configs() -> None:
    """Register the schemas with Hydra's ConfigStore (scene schemas register themselves) and the
    resolvers the YAML configs name."""
    from hydra.core.config_store import ConfigStore
    from omegaconf import OmegaConf

    from .output_dir import register_resolvers

    register_resolvers()  # hydra.run.dir / hydra.sweep.dir in conf/config.yaml
    # solver.h_over_dx in conf/solver/default.yaml: the scene's declared h / dx, else 1.3
    OmegaConf.register_new_resolver("torchsph_h_over_dx", scene_h_over_dx, replace=True)
    cs = ConfigStore.instance()
    cs.store(name="base_config", node=Config)
    cs.store(group="solver", name="base_solver", node=SolverConfig)
    cs.store(group="output", name="base_output", node=OutputConfig)
    cs.store(group="run", name="base_run", node=RunConfig)
    scene_yaml = conf_dir() / "scene"
    for name, (cfg_cls, _) in SCENES.items():
        cs.store(group="scene", name=f"base_{name}", node=cfg_cls)
        if not (scene_yaml / f"{name}.yaml").is_file():  # a user's scene: its schema is its config
            cs.store(group="scene", name=name, node=cfg_cls)


def schemas() -> dict[str, type]:
    """Every config dataclass by class name (top level, groups, scenes and their nested parts)."""
    out: dict[str, type] = {}

    def add(cls):
        if cls.__name__ in out:
            return
        out[cls.__name__] = cls
        for f in dataclasses.fields(cls):
            t = f.type if isinstance(f.type, type) else None
            if t is None and f.default_factory is not dataclasses.MISSING:
                t = type(f.default_factory())
            if t is not None and dataclasses.is_dataclass(t):
                add(t)

    for cls in (Config, SolverConfig, OutputConfig, RunConfig, *(c for c, _ in SCENES.values())):
        add(cls)
    return out


def validate(cfg) -> None:
    """Check the whole config before any particle is made: the scene's name, the settings
    (``torchsph.config.validate``) and the scene's own checks; raises ConfigError with one line."""
    if cfg.scene.name not in SCENES:
        raise ConfigError(f"unknown scene {cfg.scene.name!r}; choose one of {sorted(SCENES)}")
    validate_settings(cfg)
    SCENES[cfg.scene.name][0].validate(cfg.scene)
