"""Coarse verification runs of the scenes of issue 5 (CPU, seconds each): the tolerances fail when
the physics is wrong (no viscosity, wrong sign, no walls, wrong wave speeds), not on noise."""
import math

import numpy as np
import pytest
import torch

from torchsph.app import compose, run
from torchsph.eos import IdealGas

# torch's intra-op worker threads do not inherit set_flush_denormal: with 2+ threads kernel tails
# make subnormals and the CPU runs ~100x slower. One thread keeps these tests fast.
torch.set_num_threads(1)

BASE = ["output.trajectory=false", "output.plots=false", "output.progress=false", "dtype=float64"]


def _run(tmp_path, overrides):
    return run(compose(overrides + BASE), tmp_path, progress=False)


def _last(res, key):
    return float(res.diagnostics[key][-1])


def test_laminar_viscosity_shear_wave():
    """Morris viscosity on a periodic shear wave u = sin(k y): dv/dt = -nu k^2 u within 5 %."""
    from torchsph.app import build_scene
    from torchsph.solver import Solver
    from torchsph.terms import LaminarViscosity, make_pairs

    cfg = compose(["scene=taylor_green", "scene.resolution=40"])
    sc = build_scene(cfg)
    sol = Solver(sc, cfg.solver, "cpu", torch.float64)
    s = sol.initial_state()
    k = 2 * math.pi
    vel = torch.zeros_like(s.vel)
    vel[:, 0] = torch.sin(k * s.pos[:, 1])
    s = s.replace(vel=vel, rho=torch.ones_like(s.rho), m=torch.full_like(s.m, 1 / 1600))
    nb = sol.allocate(s)
    s = s.permute(nb.order)
    pr = make_pairs(s.pos, nb, sol.kernel, sol.h, sc.domain)
    a = LaminarViscosity(nu=0.01)(s, pr, 0).dv_dt
    ex = -0.01 * k * k * torch.sin(k * s.pos[:, 1])
    assert float((a[:, 0] * ex).sum() / (ex * ex).sum()) == pytest.approx(1.0, abs=0.05)
    assert float(a[:, 1].abs().max()) < 1e-10


def test_ideal_gas():
    eos = IdealGas(gamma=1.4)
    rho, e = torch.tensor([1.0, 0.125]), torch.tensor([2.5, 2.0])
    assert torch.allclose(eos.pressure(rho, e), torch.tensor([1.0, 0.1]))
    assert torch.allclose(eos.sound_speed(rho, e), torch.sqrt(1.4 * eos.pressure(rho, e) / rho))


def test_taylor_green_decay(tmp_path):
    res = _run(tmp_path, ["scene=taylor_green", "scene.resolution=20", "scene.t_end=0.4"])
    err = _last(res, "decay_rate_err")
    assert abs(err) < 0.4  # 20^2: ~+20 %; inviscid or unstable runs give -1 or >> 1
    amp = res.diagnostics["amp"]
    assert np.all(np.diff(amp) < 0) and amp[-1] > 0.5
    assert (tmp_path / "diagnostics.csv").exists() and (tmp_path / "config.yaml").exists()


def test_poiseuille_startup(tmp_path):
    res = _run(tmp_path, ["scene=poiseuille", "scene.resolution=10", "scene.t_end=0.05"])
    assert _last(res, "profile_err") < 0.03  # of u_max; measured 1.4 % at 10 across
    assert _last(res, "u_center") == pytest.approx(_last(res, "u_center_exact"), rel=0.03)


def test_hydrostatic_tank(tmp_path):
    res = _run(tmp_path, ["scene=hydrostatic", "scene.resolution=8", "scene.t_star_end=2"])
    assert _last(res, "p_err_max") < 0.08  # of rho g H, 8 particles across H
    assert int(res.diagnostics["n_outside"].max()) == 0
    assert float(res.diagnostics["ke_norm"].max()) < 1e-3


def test_hydrostatic_kernel_gradient_correction_halves_the_pressure_error(tmp_path):
    """The plain symmetric pressure term settles ~3 % too high (the kernel's lattice moment, 0.974
    for Wendland C2 at h = 1.3 dx); the corrected one balances rho g. 10 across H to t* = 6
    (measured: median probe error 0.94 % with the correction, 3.4 % without)."""
    med = {}
    for kgc in (True, False):
        res = _run(tmp_path / str(kgc), ["scene=hydrostatic", "scene.resolution=10", "scene.t_star_end=6",
                                         f"scene.kernel_correction={str(kgc).lower()}"])
        med[kgc] = float(np.median(res.diagnostics["p_err_probe"][1:]))
        assert int(res.diagnostics["n_outside"].max()) == 0
    assert med[True] < 0.03
    assert med[True] < 0.6 * med[False]


def test_hydrostatic_local_density_diffusion_beats_the_textbook_setting(tmp_path):
    """The scene's alpha 0.1, delta 0.4 and local hydrostatic correction against the textbook
    alpha 0.02, delta 0.1, linear correction (10 across H to t* = 6, float64; measured median
    probe error 0.94 % against 1.74 %): the stronger, local density diffusion holds the density on
    the compressed column's profile, which removes most of the pressure deficit near the surface."""
    med = {}
    for name, ov in (("scene", []), ("textbook", ["scene.alpha=0.02", "scene.delta=0.1", "scene.dd_hydrostatic=linear"])):
        res = _run(tmp_path / name, ["scene=hydrostatic", "scene.resolution=10", "scene.t_star_end=6"] + ov)
        med[name] = float(np.median(res.diagnostics["p_err_probe"][1:]))
        assert int(res.diagnostics["n_outside"].max()) == 0
    assert med["scene"] < 0.013
    assert med["scene"] < 0.7 * med["textbook"]


def test_high_sound_speed_at_the_cfl_limit_needs_density_diffusion(tmp_path):
    """The hard case of a large sound-speed ratio at the largest CFL the config accepts: c0 =
    100 sqrt(g H), solver.cfl = 1, 8 across H to t* = 6 (3,696 steps, float64). With density
    diffusion the tank holds (measured 2.4 %; the probe at y = 0.1 H sits 0.8 dx above the floor);
    without it the continuity equation's density noise, times c0^2, wrecks the pressure (2.6 % at
    t* = 3, 30 % at t* = 5, 95 % at t* = 6; 70 % median over t* 2-20 at 10 across:
    results/validation/stability_cfl.md)."""
    err = {}
    for name, ov in (("scene", []), ("no_dd", ["scene.delta=0"])):
        res = _run(tmp_path / name, ["scene=hydrostatic", "scene.resolution=8", "scene.t_star_end=6",
                                     "scene.c0_factor=100", "solver.cfl=1.0"] + ov)
        err[name] = _last(res, "p_err_probe")
        assert int(res.diagnostics["n_outside"].max()) == 0
    assert err["scene"] < 0.035
    assert err["no_dd"] > 3 * err["scene"]


def test_dam_break_at_the_cfl_limit_matches_the_small_step(tmp_path):
    """A small CFL margin: the dam break at solver.cfl = 1 (dt 4x that of cfl 0.25) runs through the
    right-wall impact (t* = 3, H/10) and its front stays within 0.01 H of the cfl = 0.25 run
    (measured 0.004 H; results/validation/stability_cfl.md has H/20 to t* = 5.5)."""
    fronts = {}
    for cfl in (0.25, 1.0):
        res = _run(tmp_path / str(cfl), ["scene=dam_break", "scene.H_over_dx=10", "scene.t_end=0.958",
                                         f"solver.cfl={cfl}"])
        fronts[cfl] = np.asarray(res.diagnostics["front_x"])
    assert len(fronts[1.0]) == len(fronts[0.25])
    assert float(np.abs(fronts[1.0] - fronts[0.25]).max()) < 0.01
    assert fronts[1.0].max() > 5.3  # it reached the right wall (5.366 m)


def test_hydrostatic_weight_reference():
    """p_err_probe_w compares with the weight of the (compressed) water above each probe: at t = 0
    the pressure is rho0 g (H - y) exactly, so the two references differ by the column's extra
    weight, g int (rho - rho0) dy with the Tait density, here integrated numerically."""
    from torchsph.app import build_scene
    from torchsph.solver import Solver

    cfg = compose(["scene=hydrostatic", "scene.resolution=20"] + BASE)
    sc = build_scene(cfg)
    sol = Solver(sc, cfg.solver, "cpu", torch.float64)
    s = sol.initial_state()
    d = sc.diagnostics(s, 0.0)
    for k in ("p_rel_y20", "p_rel_y40", "p_rel_y70"):
        assert abs(d[k]) < 1e-6, k
    eos, H, g = sc.eos, 1.0, 9.81
    u = np.linspace(0.0, 0.9 * H, 20001)  # depth below the surface, down to the y = 0.1 H probe
    rho = eos.rho0 * (1.0 + eos.rho0 * g * u / eos.B) ** (1.0 / eos.gamma)
    weight = g * float(np.sum(0.5 * (rho[1:] + rho[:-1]) * np.diff(u)))
    expect = 1.0 - eos.rho0 * g * 0.9 * H / weight  # |p - p_w| / p_w at y = 0.1 H, the largest
    assert expect == pytest.approx(0.0045, abs=0.0005)  # c0 = 10 sqrt(g H): 0.45 % at 0.9 H depth
    assert d["p_err_probe_w"] == pytest.approx(expect, rel=0.02)


def test_sod_shock_tube(tmp_path):
    res = _run(tmp_path, ["scene=shock_tube", "run=shock_tube", "scene.resolution=400"])
    for k in ("err_head_h", "err_contact_h", "err_shock_h"):
        assert _last(res, k) < 2.0, k
    assert _last(res, "osc") < 0.05  # plateaus, 400/m (h = 0.026 m): 3.7 % (goal 5 %)
    assert _last(res, "fan_dev") < 0.12  # kink rounding in the fan: 9.4 % at 400/m, 7.7 % at 800/m
    assert _last(res, "rho_l1") < 0.05


def test_dam_break_3d_builds_and_steps(tmp_path):
    res = _run(tmp_path, ["scene=dam_break_3d", "scene.resolution=4", "run.max_steps=2"])
    assert res.steps == 2
    assert set(res.diagnostics) >= {"p_P1", "p_P3", "front_x"}
    assert np.isfinite(res.diagnostics["kinetic_energy"]).all()


@pytest.mark.parametrize("roof", [True, False])
def test_dam_break_3d_roof_closes_the_tank(roof):
    """With the roof (default) wall particles cover the whole top of the tank, so the run-up that
    goes over 1 m stays inside; without it nothing lies above the walls but the domain's headroom."""
    from torchsph.app import build_scene, compose
    from torchsph.state import FLUID

    sc = build_scene(compose(["scene=dam_break_3d", "scene.resolution=6", f"scene.roof={str(roof).lower()}"]))
    wall = sc.state.pos[sc.state.ptype != FLUID]
    above = wall[wall[:, 2] > 1.0]
    dx = sc.dx
    if roof:
        inside = above[(above[:, 0] > 0) & (above[:, 0] < 3.22) & (above[:, 1].abs() < 0.5)]
        # every (x, y) column of the tank's interior has a roof particle over it
        cols = {(round(float(x) / dx), round(float(y) / dx)) for x, y in inside[:, :2]}
        nx, ny = round(3.22 / dx), round(1.0 / dx)
        assert len(cols) >= nx * ny
        assert sc.domain.hi[2] < 1.5
    else:
        assert above.shape[0] == 0
        assert sc.domain.hi[2] > 2.0


def test_hydrostatic_bad_density_diffusion_form_raises():
    from torchsph.app import build_scene
    from torchsph.config import ConfigError

    with pytest.raises(ConfigError, match="dd_hydrostatic must be linear or local"):
        build_scene(compose(["scene=hydrostatic", "scene.dd_hydrostatic=exact"] + BASE))


def test_hydrostatic_negative_damping_raises():
    from torchsph.app import build_scene
    from torchsph.config import ConfigError

    with pytest.raises(ConfigError, match="scene.damp_t_star must be >= 0"):
        build_scene(compose(["scene=hydrostatic", "scene.damp_t_star=-1"] + BASE))
