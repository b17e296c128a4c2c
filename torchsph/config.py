"""Typed (structured) configs for Hydra. Unknown keys are rejected; values are checked in
``validate`` before any particle is made. Hydra keys equal the parameter names they set.

Groups: scene (one dataclass per scene, registered by the scene module), solver, output, run.
Top-level keys: device (cpu | cuda), dtype (float32 | float64), seed.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

from omegaconf import MISSING


@dataclass
class SolverConfig:
    kernel: str = "wendland_c2"  # cubic_spline | wendland_c2
    h_over_dx: float = 1.3  # smoothing length h = h_over_dx * dx
    integrator: str = "tvd_rk3"  # tvd_rk3 | euler
    cfl: float = 0.25  # dt <= cfl * h / (c + |v|)_max
    force_cfl: float = 0.25  # dt <= force_cfl * sqrt(h / |a|_max)
    viscous_cfl: float = 0.125  # dt <= viscous_cfl * h^2 / nu (scenes with a physical viscosity)
    dt: Optional[float] = None  # fixed time step (s); None: adaptive
    neighbors: str = "auto"  # auto (cuda on GPUs, cpp on CPUs) | torch | cpp | cuda | torch_cluster
    cell_hash: str = "linear"  # linear | morton
    skin: float = 0.1  # neighbour-list skin, in units of h (the list is reused over RK stages)
    rebuild_every: int = 1  # neighbour list rebuilt every n steps (skin must cover n steps)
    neighbor_safety: float = 1.5  # capacity safety factor at allocation
    max_neighbors: Optional[int] = None  # None: sized from the initial state
    interactions: str = "auto"  # auto (fused where the scene's terms allow) | fused | pairs (torchsph.fused)
    compile: str = "auto"  # torch.compile: auto (on for CUDA, off on CPUs) | true | false
    compile_scope: str = "rhs"  # rhs (right-hand side + stage update) | step (the whole step) | auto (step for graphs on fused kernels)
    cuda_graphs: Optional[bool] = None  # replay the compiled step as a CUDA graph (None: on when compiled on CUDA)
    graph_rebuild: bool = True  # capture the neighbour rebuild in a graph too (cuda backend)


@dataclass
class OutputConfig:
    dir: Optional[str] = None  # None: Hydra's run folder
    frame_dt: Optional[float] = None  # time between frames (s); None: the scene's default
    trajectory: bool = True  # write trajectory.h5 + trajectory.xdmf
    plots: bool = True  # write PNG pictures at the end
    progress: bool = True  # progress bar on stderr


@dataclass
class RunConfig:
    checkpoint_every: Optional[float] = None  # simulated seconds between checkpoints (at frames); None: off
    checkpoint_every_steps: Optional[int] = None  # or: time steps between checkpoints (at frames); None: off
    resume: Any = False  # false | true (latest checkpoint in output.dir) | auto (true if one exists) | path
    sync_every: int = 0  # max steps between host checks; 0: once per frame
    max_steps: Optional[int] = None  # stop after this many steps (None: run to t_end)
    density_bounds: tuple[float, float] = (0.5, 2.0)  # allowed rho/rho0 for fluid particles
    traceback: bool = False  # print full Python tracebacks on errors


@dataclass
class Config:
    scene: Any = MISSING
    solver: SolverConfig = field(default_factory=SolverConfig)
    output: OutputConfig = field(default_factory=OutputConfig)
    run: RunConfig = field(default_factory=RunConfig)
    device: str = "cpu"
    dtype: str = "float32"
    seed: int = 0


def conf_dir() -> Path:
    """The folder of Hydra configs (``config.yaml`` and the groups): the source tree's top-level
    ``conf/`` beside the package."""
    return Path(__file__).resolve().parent.parent / "conf"


class ConfigError(ValueError):
    """A config value that cannot run; the message is one line for the user."""


def require_positive(c, keys, prefix: str = "scene") -> None:
    """ConfigError unless every ``c.<key>`` is > 0."""
    for k in keys:
        v = getattr(c, k)
        if not v > 0:
            raise ConfigError(f"{prefix}.{k} must be positive, got {v}")


def require_resolution(c, lo: int, hi: int, key: str = "resolution") -> None:
    """ConfigError unless ``c.<key>`` is an integer in [lo, hi] (particles across the scene's length)."""
    v = getattr(c, key)
    if not isinstance(v, int) or v < lo:
        raise ConfigError(f"scene.{key} must be an integer >= {lo}, got {v}")
    if v > hi:
        raise ConfigError(f"scene.{key}={v} is absurdly fine (over {hi})")


def register_configs() -> None:
    """Register the schemas with Hydra's ConfigStore (scene schemas register themselves)."""
    from hydra.core.config_store import ConfigStore

    from .scenes import SCENES

    cs = ConfigStore.instance()
    cs.store(name="base_config", node=Config)
    cs.store(group="solver", name="base_solver", node=SolverConfig)
    cs.store(group="output", name="base_output", node=OutputConfig)
    cs.store(group="run", name="base_run", node=RunConfig)
    for name, (cfg_cls, _) in SCENES.items():
        cs.store(group="scene", name=f"base_{name}", node=cfg_cls)


def validate(cfg) -> None:
    """Check the whole config before any particle is made; raises ConfigError with one line."""
    import torch

    from .integrators import INTEGRATORS
    from .kernels import KERNELS
    from .scenes import SCENES

    s = cfg.solver
    if cfg.scene.name not in SCENES:
        raise ConfigError(f"unknown scene {cfg.scene.name!r}; choose one of {sorted(SCENES)}")
    if s.kernel not in KERNELS:
        raise ConfigError(f"unknown kernel {s.kernel!r}; choose one of {sorted(KERNELS)}")
    if s.integrator not in INTEGRATORS:
        raise ConfigError(f"unknown integrator {s.integrator!r}; choose one of {sorted(INTEGRATORS)}")
    if s.neighbors not in ("auto", "torch", "cpp", "cuda", "torch_cluster"):
        raise ConfigError(f"unknown neighbour backend {s.neighbors!r}; choose auto, torch, cpp, cuda or torch_cluster")
    if s.cell_hash not in ("linear", "morton"):
        raise ConfigError(f"unknown cell hash {s.cell_hash!r}; choose linear or morton")
    for key in ("h_over_dx", "cfl", "force_cfl", "viscous_cfl", "neighbor_safety"):
        if not getattr(s, key) > 0:
            raise ConfigError(f"solver.{key} must be positive, got {getattr(s, key)}")
    if s.cfl > 1.0:
        raise ConfigError(f"solver.cfl={s.cfl} is above 1: the explicit scheme is unstable there")
    if s.skin < 0:
        raise ConfigError(f"solver.skin must be >= 0, got {s.skin}")
    if s.rebuild_every < 1:
        raise ConfigError(f"solver.rebuild_every must be >= 1, got {s.rebuild_every}")
    if s.dt is not None and not s.dt > 0:
        raise ConfigError(f"solver.dt must be positive (or null for adaptive), got {s.dt}")
    if cfg.dtype not in ("float32", "float64"):
        raise ConfigError(f"unknown dtype {cfg.dtype!r}; choose float32 or float64")
    if cfg.device not in ("cpu", "cuda") and not str(cfg.device).startswith("cuda:"):
        raise ConfigError(f"unknown device {cfg.device!r}; choose cpu or cuda")
    if str(cfg.device).startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(f"device={cfg.device} asked for, but no CUDA GPU is available here (use device=cpu)")
    if s.neighbors == "cuda" and not str(cfg.device).startswith("cuda"):
        raise ConfigError("solver.neighbors=cuda needs device=cuda")
    if s.neighbors == "cpp" and str(cfg.device) != "cpu":
        raise ConfigError("solver.neighbors=cpp (the CUDA kernels compiled for the CPU) needs device=cpu")
    if not cfg.scene.t_end > 0:
        raise ConfigError(f"scene.t_end must be positive, got {cfg.scene.t_end}")
    if cfg.output.frame_dt is not None and not cfg.output.frame_dt > 0:
        raise ConfigError(f"output.frame_dt must be positive, got {cfg.output.frame_dt}")
    lo, hi = cfg.run.density_bounds
    if not 0 < lo < 1 < hi:
        raise ConfigError(f"run.density_bounds must satisfy 0 < lo < 1 < hi, got {list(cfg.run.density_bounds)}")
    if cfg.run.checkpoint_every is not None and not cfg.run.checkpoint_every > 0:
        raise ConfigError(f"run.checkpoint_every must be positive, got {cfg.run.checkpoint_every}")
    every_n = getattr(cfg.run, "checkpoint_every_steps", None)
    if every_n is not None and not every_n >= 1:
        raise ConfigError(f"run.checkpoint_every_steps must be at least 1, got {every_n}")
    if cfg.run.sync_every < 0:
        raise ConfigError(f"run.sync_every must be >= 0 (0: once per frame), got {cfg.run.sync_every}")
    if cfg.run.max_steps is not None and not cfg.run.max_steps >= 1:
        raise ConfigError(f"run.max_steps must be at least 1 (or null), got {cfg.run.max_steps}")
    if not isinstance(cfg.run.resume, (bool, str)) or (isinstance(cfg.run.resume, str) and not cfg.run.resume.strip()):
        raise ConfigError(f"run.resume must be false, true, auto or a checkpoint path, got {cfg.run.resume!r}")
    SCENES[cfg.scene.name][0].validate(cfg.scene)
