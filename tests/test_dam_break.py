"""The 2D dam break end to end (coarse): front against the reference, mass, containment, files;
and a tank at rest that must stay at rest."""
import math
import subprocess
import sys

import h5py
import numpy as np
import pytest

from torchsph.app import compose, run
from torchsph.data import load_csv
from torchsph.io import read_table, read_trajectory

SQRT_G = math.sqrt(9.81)


@pytest.fixture(scope="module")
def coarse(tmp_path_factory):
    out = tmp_path_factory.mktemp("db")
    res = run(compose(["scene.H_over_dx=10", f"scene.t_end={2.1 / SQRT_G}", "output.plots=false"]), out, progress=False)
    return res, read_trajectory(out / "trajectory.h5")


def test_front_follows_reference(coarse):
    res, _ = coarse
    d = res.diagnostics
    ref = load_csv("dambreak2d_front_reference_H_2H_tank5.366H.csv")
    ts = d["time"] * SQRT_G
    # H/dx = 10 is coarse: the front lags the H/400 reference by about 0.19 H at t* = 1 and 0.38 H
    # at t* = 2 (0.1 H and 0.19 H at H/dx = 20; the reference's own H/40 run lags by 0.05 and 0.1 H)
    for t, tol in ((1.0, 0.3), (2.0, 0.5)):
        err = abs(np.interp(t, ts, d["front_x"]) - np.interp(t, ref["t_star"], ref["wcsph_H400"]))
        assert err < tol, (t, err)
    # the front must move: a frozen or exploding solver fails
    assert d["front_x"][-1] > 4.0 and d["max_speed"].max() < 3 * 2 * SQRT_G


def test_mass_conserved_and_volume_nearly_constant(coarse):
    res, tr = coarse
    d = res.diagnostics
    assert np.ptp(d["mass"]) <= 1e-9 * d["mass"][0]
    fluid = tr["particle_type"] == 0
    rho = tr["density"][:, fluid]
    assert np.abs(rho.mean(axis=1) / 1000.0 - 1).max() < 0.01


def test_no_particle_leaves_the_tank(coarse):
    _, tr = coarse
    fluid = tr["particle_type"] == 0
    x = tr["position"][:, fluid]
    assert x[..., 0].min() > 0.0 and x[..., 0].max() < 5.366 and x[..., 1].min() > 0.0


def test_tank_at_rest_stays_at_rest(tmp_path):
    """Full-width column (no dam): hydrostatic pressure kept, spurious speed small after t sqrt(g/H) = 20."""
    ov = ["scene.H_over_dx=10", "scene.column_length=1.0", "scene.tank_length=1.0", "scene.tank_height=1.5",
          "scene.c0=20", f"scene.t_end={20 / SQRT_G}", "scene.frame_dt=0.5", "output.plots=false"]
    res = run(compose(ov), tmp_path, progress=False)
    tr = read_trajectory(tmp_path / "trajectory.h5")
    fluid = tr["particle_type"] == 0
    y = tr["position"][-1, fluid, 1]
    p = tr["pressure"][-1, fluid]
    deep = y < 0.7
    exact = 1000 * 9.81 * (1.0 - y[deep])
    assert np.abs(p[deep] - exact).mean() < 0.05 * 1000 * 9.81  # mean error < 5 % of rho g H
    # spurious speed at t* = 20, H/dx = 10: 0.075 m/s = 0.024 sqrt(gH) with the kernel-gradient
    # correction (the default; its switch-off at tr M / d < 0.9 under the free surface drives
    # corner currents at this coarse resolution), 0.046 m/s without; a wall leak or a blow-up is O(1)
    assert res.diagnostics["max_speed"][-1] < 0.03 * SQRT_G
    # particles relax by a fraction of a spacing (dx = 0.1 m here; measured 0.051 m at the free-surface corners)
    assert np.abs(tr["position"][-1, fluid] - tr["position"][0, fluid]).max() < 0.1


def test_cli_writes_all_files(tmp_path):
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "torchsph", "scene=dam_break", "scene.H_over_dx=8", "scene.t_end=0.05",
           f"output.dir={out}", "device=cpu", "output.progress=false"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    for name in ("trajectory.h5", "trajectory.xdmf", "diagnostics.csv", "pressure_field.png", "front_position.png",
                 "wall_pressure_P1.png", "config.yaml"):
        assert (out / name).exists(), name
    d = read_table(out / "diagnostics.csv")
    for col in ("time", "step", "dt", "kinetic_energy", "mass", "max_speed", "front_x", "p_wall_P1"):
        assert col in d
    with h5py.File(out / "trajectory.h5") as f:
        g = f["00000"]
        n_frames = g["time"].shape[0]
        assert g["position"].shape[0] == n_frames and g["position"].shape[2] == 2
        assert g["position"].dtype == np.float32
        assert set(np.unique(g["particle_type"][:])) == {0, 1}
        for k in ("velocity", "density", "pressure"):
            assert g[k].shape[0] == n_frames
        for k in ("dx", "h", "dim", "scene", "config", "git_commit", "version"):
            assert k in f.attrs
    assert "frame0" in (out / "trajectory.xdmf").read_text()


def test_open_top_leaves_room_for_spray():
    """The run-up jet can rise above the walls of the open tank (H/dx = 80: above 3 H at t* = 4.35)
    and falls back; only particles far above the walls count as lost."""
    from torchsph.app import build_scene

    scene = build_scene(compose(["scene.H_over_dx=8"]))
    assert scene.domain.hi[1] >= 2 * 3.0
    assert scene.domain.hi[0] < 5.366 + 1.0  # the sides stay tight around the walls
