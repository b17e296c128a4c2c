"""examples/elliptical_drop.py: the exact ellipse of Monaghan's ODE, and a coarse run of the scene
(the terms' defaults, no walls) against it, through the command line with its picture."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from support import run_cli

from torchsph.io import read_table

SCENE = Path(__file__).resolve().parent.parent / "examples" / "elliptical_drop.py"


def _exact():
    import sys

    from torchsph.scenes import SCENE_MODULES, load_scene_module

    (name,) = load_scene_module(str(SCENE))  # imported once, as scene=examples/elliptical_drop.py does
    return sys.modules[SCENE_MODULES[name]].exact_axes


def test_exact_ellipse_keeps_its_area_and_matches_a_small_time_expansion():
    exact_axes = _exact()
    t = np.array([0.0, 1e-5, 0.0076])
    e = exact_axes(t, 1.0, 100.0)
    np.testing.assert_allclose(e["a"] * e["b"], 1.0, rtol=1e-12)  # a b = R^2
    # small t: dA/dt = 0 at t = 0, so a = R exp(-A0 t) + O(t^3)
    assert math.isclose(e["a"][1], math.exp(-100.0 * 1e-5), rel_tol=1e-9)
    assert math.isclose(e["p0_over_rho"][0], 0.5 * 100.0**2, rel_tol=1e-12)  # p0 = rho A0^2 R^2 / 2
    assert 1.94 < e["b"][2] < 1.95  # b(7.6 ms) = 1.945 R: the stretch the docs quote


def test_coarse_drop_follows_the_exact_ellipse(tmp_path, monkeypatch, capsys):
    """R/dx = 10 (316 particles) to t = 2 ms, no solver.h_over_dx given: the scene's own h = 2 dx
    is used and recorded; semi-axis b and the area a b within 1 % of exact, the centre pressure
    within 15 % of p0(t); the plots hook draws its picture."""
    out = tmp_path / "out"
    code, _, err = run_cli([f"scene={SCENE}", "scene.R_over_dx=10", "scene.t_end=0.002", "scene.frame_dt=0.0005",
                            "output.progress=false", f"output.dir={out}"], monkeypatch, capsys, tmp_path)
    assert code == 0, err
    d = read_table(out / "diagnostics.csv")
    assert d["time"][-1] == 0.002
    assert np.abs(d["b_error"]).max() < 0.01
    assert np.abs(d["area_error"]).max() < 0.01
    assert abs(d["p_centre"][-1] / d["p_centre_exact"][-1] - 1) < 0.15
    assert (out / "elliptical_drop.png").stat().st_size > 10_000
    assert "h_over_dx: 2.0" in (out / ".hydra" / "config.yaml").read_text()
    import h5py

    with h5py.File(out / "trajectory.h5") as f:
        assert math.isclose(float(f.attrs["h"]), 2.0 * float(f.attrs["dx"]), rel_tol=1e-12)
