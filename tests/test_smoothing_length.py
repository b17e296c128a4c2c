"""The smoothing length h = (h / dx) dx: solver.h_over_dx where set, else the scene's own
``h_over_dx`` (a class attribute of its config), else 1.3 (torchsph.scenes.smoothing_ratio and the
``${torchsph_h_over_dx:...}`` of conf/solver/default.yaml)."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import pytest
from support import run_cli

from torchsph.app import build_scene, compose
from torchsph.config import SolverConfig, conf_dir
from torchsph.scenes import (DEFAULT_H_OVER_DX, SCENE_MODULES, SCENES, discretise, register, scene_h_over_dx,
                             smoothing_ratio)

ROOT = Path(__file__).resolve().parent.parent
DROP = ROOT / "examples" / "elliptical_drop.py"
PACKAGE_SCENES = sorted(n for n, m in SCENE_MODULES.items() if m.startswith("torchsph.scenes."))


def _dataset_compose(overrides):
    from hydra import compose as hcompose
    from hydra import initialize_config_dir

    from torchsph.dataset.config import register as register_dataset

    register_dataset()
    with initialize_config_dir(config_dir=str(conf_dir()), version_base=None):
        return hcompose(config_name="dataset_app", overrides=list(overrides))


@pytest.mark.parametrize("name", PACKAGE_SCENES)
def test_package_scenes_keep_h_1_3(name):
    assert DEFAULT_H_OVER_DX == 1.3 and scene_h_over_dx(name) == 1.3
    assert compose([f"scene={name}"]).solver.h_over_dx == 1.3


@pytest.mark.parametrize("recipe", sorted(p.stem for p in (conf_dir() / "dataset").glob("*.yaml")))
def test_dataset_recipes_keep_h_1_3_and_their_hash(recipe):
    from torchsph.dataset.config import config_hash

    cfg = _dataset_compose([f"dataset={recipe}"])
    assert cfg.solver.h_over_dx == 1.3
    assert config_hash(cfg) == config_hash(_dataset_compose([f"dataset={recipe}", "solver.h_over_dx=1.3"]))


def test_a_scene_declares_its_smoothing_length_and_the_command_line_wins():
    cfg = compose([f"scene={DROP}", "scene.R_over_dx=8"])
    assert cfg.solver.h_over_dx == 2.0  # resolved in the composed config
    scene = build_scene(cfg)
    assert scene.h == pytest.approx(2.0 * scene.dx, rel=1e-12)
    cfg = compose([f"scene={DROP}", "scene.R_over_dx=8", "solver.h_over_dx=1.5"])
    assert cfg.solver.h_over_dx == 1.5 and build_scene(cfg).h == pytest.approx(1.5 * scene.dx, rel=1e-12)
    cfg = compose([f"scene={DROP}", "scene.R_over_dx=8", "solver.h_over_dx=null"])  # null: the scene's
    assert cfg.solver.h_over_dx is None and build_scene(cfg).h == pytest.approx(2.0 * scene.dx, rel=1e-12)
    c = SCENES["elliptical_drop"][0](R_over_dx=8)
    assert smoothing_ratio(c, SolverConfig()) == 2.0 and discretise(c, SolverConfig()).h == pytest.approx(0.25)
    assert smoothing_ratio(c, SolverConfig(h_over_dx=1.3)) == 1.3


def test_checkpoint_identity_and_help_show_the_resolved_value(tmp_path, monkeypatch, capsys):
    from torchsph.checkpoint import identity

    assert identity(compose([f"scene={DROP}"]))["h_over_dx"] == 2.0
    assert identity(compose([f"scene={DROP}", "solver.h_over_dx=null"]))["h_over_dx"] == 2.0
    assert identity(compose(["scene=hydrostatic"]))["h_over_dx"] == 1.3
    code, out, _ = run_cli([f"scene={DROP}", "--help"], monkeypatch, capsys, tmp_path)
    assert code == 0 and "solver.h_over_dx=2.0" in out, out
    code, out, _ = run_cli(["--help"], monkeypatch, capsys, tmp_path)
    assert code == 0 and "solver.h_over_dx=1.3" in out


def test_register_checks_the_declared_smoothing_length():
    def spacing(self):
        return 0.1

    def validate(c):
        return None

    @dataclass
    class AsField:
        name: str = "h_as_field"
        dim: ClassVar[int] = 2
        h_over_dx: float = 2.0
        t_end: float = 1.0

    @dataclass
    class NotPositive:
        name: str = "h_not_positive"
        dim: ClassVar[int] = 2
        h_over_dx: ClassVar[float] = 0.0
        t_end: float = 1.0

    for cls, words in ((AsField, "ClassVar[float]"), (NotPositive, "positive")):
        cls.spacing, cls.validate = spacing, staticmethod(validate)
        with pytest.raises(TypeError, match=words.replace("[", r"\[").replace("]", r"\]")):
            register(cls.name, cls)(lambda c, d: None)
        assert cls.name not in SCENES
    assert scene_h_over_dx("no_such_scene") == 1.3


def test_api_md_documents_the_scene_smoothing_length():
    """docs/api.md, which a scene author writes from, names the class attribute and the rule."""
    import inspect

    text = (ROOT / "docs" / "api.md").read_text()
    assert "h_over_dx: ClassVar[float]" in text
    params = ", ".join(inspect.signature(smoothing_ratio).parameters)
    assert f"smoothing_ratio({params})" in text  # the current parameter names
    assert "h_over_dx: ClassVar[float] = 2.0" in (ROOT / "examples" / "elliptical_drop.py").read_text()
