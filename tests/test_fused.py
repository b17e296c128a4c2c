"""The fused interaction kernel (solver.interactions=fused, its CPU build) against the pair-sum path."""
from __future__ import annotations

import dataclasses

import pytest
import torch
from omegaconf import OmegaConf

from torchsph.app import build_scene, compose
from torchsph.fused import FusedWCSPH, UnsupportedScene, load
from torchsph.runner import Runner
from torchsph.solver import Solver
from torchsph.terms import ArtificialViscosity, Continuity, DensityDiffusion, PressureGradient

TOL = {torch.float64: 1e-12, torch.float32: 2e-5}


def _solver(ov, mode, dtype=torch.float64, kernel="wendland_c2", scene=None, **over):
    cfg = compose(list(ov) + [f"solver.kernel={kernel}"])
    scene = build_scene(cfg) if scene is None else scene
    sc = OmegaConf.to_object(cfg.solver)
    sc.interactions = mode
    sc.compile = over.pop("compile", False)
    for k, v in over.items():
        setattr(sc, k, v)
    return Solver(scene, sc, "cpu", dtype)


def _perturbed(sol, seed=0):
    s = sol.initial_state()
    g = torch.Generator().manual_seed(seed)
    dt = s.rho.dtype
    s = s.replace(vel=s.vel + 0.3 * torch.randn(s.vel.shape, generator=g, dtype=dt),
                  rho=s.rho * (1 + 0.01 * torch.randn(s.rho.shape, generator=g, dtype=dt)))
    s = s.replace(p=sol.scene.eos.pressure(s.rho, s.e), cs=sol.scene.eos.sound_speed(s.rho, s.e))
    nb = sol.allocate(s)
    return s.permute(nb.order), nb


def _rel(x, y):
    return float((x - y).abs().max() / y.abs().max())


def _compare(pa, fu, dtype, seed=0):
    s, nb = _perturbed(pa, seed)
    t = torch.zeros((), dtype=torch.float64)
    sa, ra = pa.rhs(s, t, nb)
    sb, rb = fu.rhs(s, t, nb)
    assert _rel(sb.p, sa.p) <= TOL[dtype]
    assert _rel(sb.rho, sa.rho) <= TOL[dtype]
    fl = s.ptype == 0  # wall rows: zero rates in the fused kernel (walls are fixed; never used)
    assert _rel(rb.drho_dt[fl], ra.drho_dt[fl]) <= TOL[dtype]
    assert _rel(rb.dv_dt[fl], ra.dv_dt[fl]) <= TOL[dtype]
    assert not rb.drho_dt[~fl].any()


def _check_flag(ov_on, ov_off, flag, dtype, field, min_change):
    """The fused kernel's branch for ``flag`` (set by ``ov_on``) against the pair path, and the
    branch changes ``field`` of the rates against ``ov_off`` by more than ``min_change`` (relative):
    the flag is not silently dropped."""
    pa, fu = _solver(ov_on, "pairs", dtype), _solver(ov_on, "fused", dtype)
    assert fu.fused is not None and fu.fused.flags & flag
    _compare(pa, fu, dtype)
    off = _solver(ov_off, "fused", dtype)
    s, nb = _perturbed(off)
    t = torch.zeros((), dtype=torch.float64)
    assert _rel(getattr(off.rhs(s, t, nb)[1], field), getattr(fu.rhs(s, t, nb)[1], field)) > min_change


@pytest.mark.parametrize("ov", [["scene.H_over_dx=10"], ["scene=hydrostatic", "scene.resolution=8"],
                                ["scene=dam_break_3d", "scene.resolution=3"]], ids=["dam_break", "hydrostatic", "3d"])
@pytest.mark.parametrize("kernel", ["wendland_c2", "cubic_spline"])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=["f64", "f32"])
def test_rates_match_pair_path(ov, kernel, dtype):
    pa, fu = _solver(ov, "pairs", dtype, kernel), _solver(ov, "fused", dtype, kernel)
    assert pa.fused is None and fu.fused is not None
    _compare(pa, fu, dtype)


@pytest.mark.parametrize("ov", [["scene.H_over_dx=10"], ["scene=hydrostatic", "scene.resolution=8"],
                                ["scene=dam_break_3d", "scene.resolution=3"]], ids=["dam_break", "hydrostatic", "3d"])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=["f64", "f32"])
def test_kernel_gradient_correction_matches_pair_path(ov, dtype):
    """PressureGradient(kernel_correction=True): the fused kernel's moment matrix, its inverse (by
    the adjugate, 2D and 3D) and the free-surface switch (tr M / d < 0.9 -> L = I) against the pair
    path's; and the correction changes the rates (it is not silently dropped)."""
    _check_flag(ov + ["scene.kernel_correction=true"], ov + ["scene.kernel_correction=false"], 64, dtype,
                "dv_dt", 1e-3)


def test_periodic_minimum_image_and_wall_viscosity():
    """A periodic box (Taylor-Green geometry) with Continuity, pressure, AV on walls too, and
    density diffusion without gravity: every flag path of the kernel."""
    base = build_scene(compose(["scene=taylor_green", "scene.resolution=12"]))
    eos = base.eos
    terms = (Continuity(), PressureGradient(), ArtificialViscosity(alpha=0.5, beta=1.0, walls=True),
             DensityDiffusion(delta=0.1, c0=eos.c0, rho0=base.rho0))
    scene = dataclasses.replace(base, terms=terms, boundary=None)
    ov = ["scene=taylor_green", "scene.resolution=12"]
    pa = _solver(ov, "pairs", scene=scene)
    fu = _solver(ov, "fused", scene=scene)
    assert fu.fused.periodic == (1, 1) and fu.fused.walls is None
    _compare(pa, fu, torch.float64, seed=3)


def test_short_run_matches_pair_path():
    a = Runner(_solver(["scene.H_over_dx=10"], "pairs"), max_steps=15).start().advance_to(1e9)
    b = Runner(_solver(["scene.H_over_dx=10"], "fused"), max_steps=15).start().advance_to(1e9)
    sa, sb = a.frame_state(), b.frame_state()
    assert a.step_count == b.step_count == 15
    torch.testing.assert_close(sb.pos, sa.pos, rtol=0, atol=1e-10)
    torch.testing.assert_close(sb.rho, sa.rho, rtol=1e-11, atol=0)


def test_compiled_fused_step_matches_eager():
    a = Runner(_solver(["scene.H_over_dx=8"], "fused"), max_steps=4).start().advance_to(1e9)
    b = Runner(_solver(["scene.H_over_dx=8"], "fused", compile=True), max_steps=4).start().advance_to(1e9)
    torch.testing.assert_close(b.frame_state().pos, a.frame_state().pos, rtol=0, atol=1e-12)


def test_unsupported_scene():
    ov = ["scene=taylor_green", "scene.resolution=12"]  # LaminarViscosity
    with pytest.raises(UnsupportedScene, match="LaminarViscosity"):
        _solver(ov, "fused")
    assert _solver(ov, "auto").interactions == "pairs"
    assert _solver(["scene.H_over_dx=8"], "auto").interactions == "fused"
    with pytest.raises(ValueError, match="interactions"):
        _solver(["scene.H_over_dx=8"], "bogus")
    with pytest.raises(UnsupportedScene, match="kernels"):
        FusedWCSPH.from_scene(build_scene(compose(["scene.H_over_dx=8"])), "gaussian", 0.1)


def test_opcheck():
    ops = load(cuda=False)
    sol = _solver(["scene.H_over_dx=6"], "fused")
    s, nb = _perturbed(sol)
    f = sol.fused
    args = (s.pos, s.vel, s.rho, s.p, s.cs, s.m, s.ptype, nb.idx, list(f.box), list(f.periodic), f.kernel, f.h,
            f.flags, f.alpha, f.beta, 0.01, f.delta, f.c0, f.rho0, list(f.dd_gravity))
    torch.library.opcheck(ops.wcsph_rates.default, args, test_utils=("test_schema", "test_faketensor"))
    torch.library.opcheck(ops.adami_wall_pressure.default,
                          (s.pos, s.rho, s.p, s.ptype, nb.idx, list(f.box), list(f.periodic), f.kernel, f.h,
                           [0.0, -9.81]), test_utils=("test_schema", "test_faketensor"))


def test_bad_inputs_raise():
    ops = load(cuda=False)
    sol = _solver(["scene.H_over_dx=6"], "fused")
    s, nb = _perturbed(sol)
    f = sol.fused
    with pytest.raises(RuntimeError, match="dtype"):
        ops.wcsph_rates(s.pos, s.vel.float(), s.rho, s.p, s.cs, s.m, s.ptype, nb.idx, list(f.box), list(f.periodic),
                        f.kernel, f.h, f.flags, 0.0, 0.0, 0.01, 0.0, 0.0, 0.0, [0.0, 0.0])
    with pytest.raises(RuntimeError, match="kernel"):
        ops.wcsph_rates(s.pos, s.vel, s.rho, s.p, s.cs, s.m, s.ptype, nb.idx, list(f.box), list(f.periodic),
                        7, f.h, f.flags, 0.0, 0.0, 0.01, 0.0, 0.0, 0.0, [0.0, 0.0])


def test_threads_per_row_is_an_argument_checked_on_both_sides():
    """threads_per_row (the CUDA kernels' threads per neighbour row) travels as an op argument:
    the CPU build walks each row whole, so any valid value gives the same rates; invalid values
    are refused by FusedWCSPH and by the op."""
    sol = _solver(["scene.H_over_dx=6"], "fused")
    s, nb = _perturbed(sol)
    t = torch.zeros((), dtype=torch.float64)
    ref = sol.rhs(s, t, nb)[1]
    sol.fused = dataclasses.replace(sol.fused, threads_per_row=4)
    got = sol.rhs(s, t, nb)[1]
    assert torch.equal(got.dv_dt, ref.dv_dt) and torch.equal(got.drho_dt, ref.drho_dt)
    with pytest.raises(ValueError, match="threads_per_row"):
        FusedWCSPH.from_scene(sol.scene, "wendland_c2", sol.h, threads_per_row=3)
    f, ops = sol.fused, load(cuda=False)
    with pytest.raises(RuntimeError, match="threads_per_row"):
        ops.wcsph_rates(s.pos, s.vel, s.rho, s.p, s.cs, s.m, s.ptype, nb.idx, list(f.box), list(f.periodic),
                        f.kernel, f.h, f.flags, 0.0, 0.0, 0.01, 0.0, 0.0, 0.0, [0.0, 0.0], 3)


def test_profiler_label_on_the_fused_call():
    sol = _solver(["scene.H_over_dx=6"], "fused")
    s, nb = _perturbed(sol)
    with torch.profiler.profile() as prof:
        sol.fused(s, nb, load(cuda=False), torch.zeros((), dtype=torch.float64))
    keys = {e.key for e in prof.key_averages()}
    assert "torchsph.interactions.fused" in keys and "torchsph_cpu::wcsph_rates" in keys


def test_auto_picks_the_cpp_neighbour_backend_on_cpus():
    sol = _solver(["scene.H_over_dx=8"], "auto")
    assert sol.backend == "cpp" and sol.interactions == "fused"


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=["f64", "f32"])
def test_local_hydrostatic_density_diffusion_matches_pair_path(dtype):
    """DensityDiffusion(hydrostatic="local"): the fused kernel's DD_LOCAL branch against the pair
    path, and it changes the rates (the flag is not dropped)."""
    ov = ["scene=hydrostatic", "scene.resolution=8"]
    _check_flag(ov + ["scene.dd_hydrostatic=local"], ov + ["scene.dd_hydrostatic=linear"], 128, dtype,
                "drho_dt", 1e-6)


@pytest.mark.parametrize("t_star", [0.0, 1.5, 3.0])
def test_startup_damping_matches_pair_path_and_fades_out(t_star):
    """StartupDamping (hydrostatic tank, scene.damp_t_star=2, damp_rate=3): fused and pair paths
    agree, and both equal the undamped rates minus xi(t) v with xi = 3 sqrt(g/H) (1 + cos(pi t*/2))/2
    before t* = 2 and exactly the undamped rates after it."""
    import math

    base = ["scene=hydrostatic", "scene.resolution=8"]
    ov = base + ["scene.damp_t_star=2", "scene.damp_rate=3"]
    pa, fu, off = _solver(ov, "pairs"), _solver(ov, "fused"), _solver(base, "fused")
    assert fu.fused.damping is not None and off.fused.damping is None
    s, nb = _perturbed(fu)
    tscale = math.sqrt(1.0 / 9.81)
    t = torch.tensor(t_star * tscale, dtype=torch.float64)
    fl = s.ptype == 0
    ra, rb, r0 = pa.rhs(s, t, nb)[1], fu.rhs(s, t, nb)[1], off.rhs(s, t, nb)[1]
    assert _rel(rb.dv_dt[fl], ra.dv_dt[fl]) <= TOL[torch.float64]
    xi = 3.0 / tscale * 0.5 * (1.0 + math.cos(math.pi * min(t_star / 2.0, 1.0)))
    expected = r0.dv_dt - xi * s.vel
    assert torch.allclose(rb.dv_dt[fl], expected[fl], rtol=1e-12, atol=1e-12 * float(r0.dv_dt.abs().max()))
    if t_star >= 2.0:
        assert torch.equal(rb.dv_dt[fl], r0.dv_dt[fl])
    else:
        assert _rel(rb.dv_dt[fl], r0.dv_dt[fl]) > 1e-3
