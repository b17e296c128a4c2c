"""Scene registry and contract: every scene runs under its own name alone, h is derived once
(scene -> solver), the shared tank opening, and a user's scene module outside the package."""
from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from torchsph import scenes
from torchsph.app import build_scene, compose, run
from torchsph.config import ConfigError, conf_dir
from torchsph.scenes import SCENE_MODULES, SCENES, Discretisation, discretise, register, resolve_scene_overrides

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "sloshing_tank.py"
QUIET = ["output.plots=false", "output.trajectory=false", "output.progress=false"]
PACKAGE_SCENES = sorted(n for n, m in SCENE_MODULES.items() if m.startswith("torchsph.scenes."))


def test_every_config_file_is_a_registered_scene_and_back():
    files = sorted(p.stem for p in (conf_dir() / "scene").glob("*.yaml"))
    assert files == PACKAGE_SCENES


# the two scenes whose default resolution takes over a minute for 3 steps on a CPU (~100k and 40k particles)
SMALLER = {"dam_break_3d": ["scene.resolution=6"], "pressure_wave": ["scene.dx=0.004"]}


@pytest.mark.parametrize("name", PACKAGE_SCENES)
def test_every_scene_runs_under_its_own_name(name, tmp_path):
    """Nothing but scene=NAME (and a step limit): the scene's config brings the run settings it
    needs (the shock tube its density bounds, which the default run config would trip at step 1)."""
    res = run(compose([f"scene={name}", "run.max_steps=3"] + SMALLER.get(name, []) + QUIET), tmp_path, progress=False)
    assert res.steps == 3 and res.frames == 2  # t = 0 and the frame where the step limit stopped the run
    for key in ("time", "kinetic_energy", "mass", "max_speed"):
        assert all(math.isfinite(v) for v in res.diagnostics[key]), key
    assert res.diagnostics["mass"][-1] == pytest.approx(res.diagnostics["mass"][0], rel=1e-6)


def test_scene_carries_h_and_kernel_the_solver_uses():
    from torchsph.solver import Solver

    cfg = compose(["scene=hydrostatic", "scene.resolution=8", "solver.h_over_dx=1.5", "solver.kernel=cubic_spline"])
    sc = build_scene(cfg)
    assert sc.dx == pytest.approx(1.0 / 8) and sc.h == pytest.approx(1.5 / 8)
    assert sc.kernel.name == "cubic_spline" and sc.kernel.dim == 2
    sol = Solver(sc, cfg.solver)
    assert sol.h == sc.h and sol.kernel is sc.kernel


def test_quintic_kernel_runs_a_tank_at_rest_on_the_pair_path(tmp_path):
    """The quintic spline (support 3h) sizes the neighbour search by its own support and, which
    the fused kernel does not know, runs on the pair path; a tank at rest stays at rest."""
    from torchsph.app import run

    cfg = compose(["scene=hydrostatic", "scene.resolution=8", "scene.t_end=0.05", "solver.h_over_dx=1.0",
                   "solver.kernel=quintic_spline", "output.plots=false", "output.trajectory=false"])
    res = run(cfg, tmp_path / "q", progress=False)
    summary = json.loads((tmp_path / "q" / "run_summary.json").read_text())
    assert summary["interactions"] == "pairs" and "quintic_spline" in summary["interactions_reason"]
    assert max(res.diagnostics["max_speed"]) < 0.05 * math.sqrt(9.81)
    assert res.diagnostics["mass"][-1] == pytest.approx(res.diagnostics["mass"][0], rel=1e-6)


def test_a_scene_brings_its_solver_settings():
    """scene=dam_break selects conf/solver/dam_break.yaml (cfl 0.75, the rest the defaults); other
    scenes keep the general cfl 0.25; the command line still wins over the scene's choice."""
    base = compose(["scene=hydrostatic"]).solver
    db = compose(["scene=dam_break"]).solver
    assert base.cfl == 0.25 and db.cfl == 0.75
    assert {k: v for k, v in db.items() if k != "cfl"} == {k: v for k, v in base.items() if k != "cfl"}
    assert compose(["scene=dam_break", "solver.cfl=0.3"]).solver.cfl == 0.3
    assert compose(["scene=dam_break", "solver=default"]).solver.cfl == 0.25
    assert compose(["scene=pressure_wave"]).solver.cfl == 0.25


def test_discretise_from_the_scene_resolution_and_solver_settings():
    cfg = compose(["scene=shock_tube", "scene.resolution=100", "solver.integrator=euler"])
    from omegaconf import OmegaConf

    d = discretise(OmegaConf.to_object(cfg.scene), cfg.solver)
    assert d.dim == 1 and d.dx == pytest.approx(0.08)  # dx_R = 8 dx_L, the spacing that sets h
    assert d.h == pytest.approx(1.3 * 0.08) and d.stages == 1 and d.cfl == cfg.solver.cfl
    assert d.w(0.0) == pytest.approx(float(d.kernel.w(torch.tensor(0.0, dtype=torch.float64), d.h)))
    assert d.w(2.0 * d.h) == 0.0


def test_water_tank_is_hydrostatic_with_full_support_walls():
    from torchsph.eos import Tait
    from torchsph.kernels import make_kernel
    from torchsph.state import FLUID, SOLID_WALL

    dx, h = 0.1, 0.16  # 2h / dx = 3.2: four wall layers
    d = Discretisation(dim=2, dx=dx, h=h, kernel=make_kernel("wendland_c2", 2), cfl=0.25, stages=3)
    eos = Tait(rho0=1000.0, c0=20.0, gamma=7.0)
    tank = scenes.water_tank(d, eos, ((0.0, 0.0), (1.0, 0.5)), ((0.0, 0.0), (2.0, 1.0)), rho0=1000.0, g=9.81)
    s = tank.state
    fluid = s.ptype == FLUID
    assert tank.layers == 4 and tank.gravity == (0.0, -9.81) and tank.pad == pytest.approx(0.6)
    assert int(fluid.sum()) == 10 * 5 and bool((s.ptype[~fluid] == SOLID_WALL).all())
    assert float(s.pos[~fluid, 0].min()) == pytest.approx(-3.5 * dx)  # 4 layers, the first dx/2 out
    torch.testing.assert_close(s.p[fluid], 1000.0 * 9.81 * (0.5 - s.pos[fluid, 1]))
    assert bool((s.rho[~fluid] == 1000.0).all())
    torch.testing.assert_close(s.m, s.rho * dx**2)
    with pytest.raises(ValueError, match="overlap"):  # water box reaching into the walls
        scenes.water_tank(d, eos, ((-0.2, 0.0), (1.0, 0.5)), ((0.0, 0.0), (2.0, 1.0)), rho0=1000.0, g=9.81)


def test_register_checks_the_contract():
    from dataclasses import dataclass
    from typing import ClassVar

    @dataclass
    class NoSpacing:
        name: str = "x_test"
        dim: ClassVar[int] = 2

        @staticmethod
        def validate(c):
            pass

    with pytest.raises(TypeError, match="spacing"):
        register("x_test", NoSpacing)(lambda c, d: None)
    with pytest.raises(TypeError, match="must default to 'y_test'"):
        register("y_test", NoSpacing)(lambda c, d: None)
    cls, _ = SCENES["dam_break"]
    with pytest.raises(TypeError, match="registered twice"):
        register("dam_break", cls)(lambda c, d: None)  # another module's builder under a package name
    assert "x_test" not in SCENES and SCENE_MODULES["dam_break"] == "torchsph.scenes.dam_break"


@pytest.mark.parametrize("choice, message", [
    ("no/such/file.py", "does not exist"),
    ("no_such_pkg.scene", "neither a scene in conf/scene nor an importable module"),
    ("json", None),  # not a module spec (no dot, slash or colon): left to Hydra, which knows no such config
    ("torchsph.geometry", "registers no scene"),
    ("torchsph.scenes.dam_break:other", "registers no scene 'other'"),
])
def test_bad_scene_choices(choice, message):
    if message is None:
        assert resolve_scene_overrides([f"scene={choice}"]) == [f"scene={choice}"]
        return
    with pytest.raises(ConfigError, match=message):
        resolve_scene_overrides([f"scene={choice}"])


def test_package_scene_choices_pass_unchanged():
    over = ["scene=dam_break,shock_tube", "scene.t_end=0.1", "solver.kernel=cubic_spline"]
    assert resolve_scene_overrides(over) == over
    assert resolve_scene_overrides(["scene=torchsph.scenes.poiseuille"]) == ["scene=poiseuille"]


def test_user_scene_from_the_command_line(tmp_path):
    """examples/sloshing_tank.py, a scene outside the package, run by path from another folder."""
    out = tmp_path / "out"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.run([sys.executable, "-m", "torchsph", f"scene={EXAMPLE}", "scene.depth_over_dx=8",
                           "run.max_steps=3", f"output.dir={out}", "solver.neighbors=torch", "solver.interactions=pairs"]
                          + QUIET, cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    head = (out / "diagnostics.csv").read_text().splitlines()
    assert "run_up" in head[0].split(",") and len(head) >= 2
    assert "name: sloshing_tank" in (out / "config.yaml").read_text()


def test_missing_scene_file_is_one_line(tmp_path, monkeypatch, capsys):
    from torchsph.__main__ import main

    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "argv", ["torchsph", "scene=missing_scene.py", f"output.dir={tmp_path}"])
    with pytest.raises(SystemExit) as exit_:
        main()
    os.environ.pop("HYDRA_FULL_ERROR", None)
    assert exit_.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["torchsph: error: scene file missing_scene.py does not exist"]
