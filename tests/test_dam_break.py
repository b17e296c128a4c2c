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
                 "wall_pressure_P1.png", "wall_pressure_P2.png", "config.yaml"):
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


# -- wall pressure at Buchner's sensor P1 (y = 0.267 H) -------------------------------------------
def _crossing(ts, p, level):
    above = np.nonzero(p >= level)[0]
    return math.nan if len(above) == 0 else float(np.interp(level, p[above[0] - 1:above[0] + 1],
                                                              ts[above[0] - 1:above[0] + 1]))


def test_wall_sensors_read_the_hydrostatic_pressure_of_a_tank_at_rest():
    """Every P1 sensor of the scene on a full tank at rest (walls extrapolated once), against
    rho g (H - y): the Shepard interpolation and the wall particles to 1 % at their own heights,
    the wall-force sensor to 4 % (the pair force carries the lattice moment of the kernel, 2.6 %
    low for Wendland C2 at h = 1.3 dx; measured 2.9 % low at 20 across)."""
    import torch

    from torchsph.app import build
    from torchsph.scenes.dam_break import LOW_OFFSET, P1_HALF_SEGMENT, P1_HEIGHT, SPAN_LENGTH

    sim = build(compose(["scene.H_over_dx=20", "scene.column_length=1.0", "scene.tank_length=1.0"]))
    sim.runner.start()
    s0 = sim.runner.s
    s, _ = sim.solver.rhs(s0, torch.zeros((), dtype=torch.float64), sim.runner.nbrs)
    d = sim.scene.diagnostics(s.in_original_order(), 0.0)
    dx, rho_g = sim.scene.dx, 1000.0 * 9.81
    rows = np.arange(0.5 * dx, 1.0, dx)  # wall rows at (k + 1/2) dx
    band = rows[np.abs(rows - P1_HEIGHT) <= P1_HALF_SEGMENT + 0.5 * dx + 1e-9]
    exact_rows = rho_g * (1.0 - band.mean())
    assert d["p_P1_shepard"] == pytest.approx(rho_g * (1.0 - P1_HEIGHT), rel=0.01)
    assert d["p_wall_P1"] == d["p_P1_shepard"]  # the scene's default sensor
    assert d["p_P1_wall"] == pytest.approx(exact_rows, rel=0.01)
    assert d["p_P1_force"] == pytest.approx(exact_rows, rel=0.04)
    assert d["p_P1_force"] < exact_rows  # the lattice moment: low, never high
    assert d["runup"] == pytest.approx(1.0 - 0.5 * dx, abs=1e-6)  # the top row of the water
    # the probes placed as published simulations place theirs: a point at 0.2 H, a span below P1
    assert d["p_P1_low"] == pytest.approx(rho_g * (1.0 - (P1_HEIGHT - LOW_OFFSET)), rel=0.01)
    assert d["p_P1_span"] == pytest.approx(rho_g * (1.0 - (P1_HEIGHT - 0.5 * SPAN_LENGTH)), rel=0.02)


@pytest.fixture(scope="module")
def impact(tmp_path_factory):
    """H/dx = 20 to t* = 2.8 with the scene's defaults (cfl 0.75): the surge reaches the right wall (t* ~ 2.4),
    runs up past P1."""
    out = tmp_path_factory.mktemp("impact")
    res = run(compose(["scene.H_over_dx=20", f"scene.t_end={2.8 / SQRT_G}", "output.plots=false",
                       "output.trajectory=false"]), out, progress=False)
    return res.diagnostics


def test_p1_rises_when_the_run_up_passes_the_sensor(impact):
    """The P1 rise at H/dx = 20: nothing at P1 until the run-up jet along the wall passes the
    sensor's height (measured t* = 2.569), then the rise to 0.1 rho g H at t* = 2.694 (Shepard) and
    2.704 (wall force); margins of two frames (0.06 in t*). The jet at P1 is thin and fast, so the
    rise is late against Buchner's experiment (t* = 2.47 to 0.1): docs/validation.md, dam break.
    The probes placed lower, as published simulations place theirs, see the flow turning in the
    corner long before: the point at 0.2 H rises to 0.1 at t* = 2.444, the span 0.117-0.267 H
    (with 2h) at 2.376 (measured)."""
    d = impact
    ts = d["time"] * SQRT_G
    rho_g = 1000.0 * 9.81
    t_runup = _crossing(ts, d["runup"], 0.267)
    assert t_runup == pytest.approx(2.569, abs=0.04)
    before = ts < t_runup - 0.02
    for sensor in ("p_wall_P1", "p_P1_force"):
        assert np.all(np.abs(d[sensor][before]) < 0.01 * rho_g), sensor
    assert _crossing(ts, d["p_wall_P1"] / rho_g, 0.1) == pytest.approx(2.694, abs=0.06)
    assert _crossing(ts, d["p_P1_force"] / rho_g, 0.1) == pytest.approx(2.704, abs=0.06)
    assert _crossing(ts, d["p_P1_low"] / rho_g, 0.1) == pytest.approx(2.444, abs=0.06)
    assert _crossing(ts, d["p_P1_span"] / rho_g, 0.1) == pytest.approx(2.376, abs=0.06)
    assert _crossing(ts, d["p_P1_low"] / rho_g, 0.1) < _crossing(ts, d["p_wall_P1"] / rho_g, 0.1) - 0.15


@pytest.mark.parametrize("override, message", [("scene.wall_sensor=transducer", "scene.wall_sensor must be one of"),
                                               ("scene.probe_every=-1", "scene.probe_every must be >= 0")])
def test_bad_sensor_settings_are_refused(override, message):
    from torchsph.app import build_scene
    from torchsph.config import ConfigError

    with pytest.raises(ConfigError, match=message):
        build_scene(compose(["scene.H_over_dx=8", override]))


def test_every_wall_sensor_can_be_the_scene_sensor():
    """scene.wall_sensor picks which sensor p_wall_P1 reports; every one is also p_P1_<sensor>."""
    import torch

    from torchsph.app import build
    from torchsph.scenes.dam_break import WALL_SENSORS

    for name in WALL_SENSORS:
        sim = build(compose(["scene.H_over_dx=10", "scene.column_length=1.0", "scene.tank_length=1.0",
                             f"scene.wall_sensor={name}"]))
        sim.runner.start()
        s, _ = sim.solver.rhs(sim.runner.s, torch.zeros((), dtype=torch.float64), sim.runner.nbrs)
        d = sim.scene.diagnostics(s.in_original_order(), 0.0)
        assert d["p_wall_P1"] == d[f"p_P1_{name}"] > 0.5 * 1000 * 9.81, name
