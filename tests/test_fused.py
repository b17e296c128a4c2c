"""The fused interaction kernel (solver.interactions=fused, its CPU build) against the pair-sum path."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf

from torchsph.app import build_scene, compose
from torchsph.fused import (ENERGY, ENERGY_AV, KGC_CONT, KGC_EIG, MOMENT, SPRAY_AV, TENSILE, THERMO_TERMS, FusedWCSPH,
                            UnsupportedScene, load)
from torchsph.runner import Runner
from torchsph.solver import Solver
from torchsph.spray import AmbientSpray
from torchsph.terms import (ArtificialViscosity, Continuity, DensityDiffusion, InternalEnergy, PressureGradient,
                            TensileCorrection)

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


def _compare(pa, fu, dtype, seed=0, state=None, t=0.0):
    s, nb = _perturbed(pa, seed) if state is None else state
    t = torch.tensor(t, dtype=torch.float64)
    sa, ra = pa.rhs(s, t, nb)
    sb, rb = fu.rhs(s, t, nb)
    assert _rel(sb.p, sa.p) <= TOL[dtype]
    assert _rel(sb.rho, sa.rho) <= TOL[dtype]
    fl = s.ptype == 0  # wall rows: zero rates in the fused kernel (walls are fixed; never used)
    assert _rel(rb.drho_dt[fl], ra.drho_dt[fl]) <= TOL[dtype]
    assert _rel(rb.dv_dt[fl], ra.dv_dt[fl]) <= TOL[dtype]
    assert not rb.drho_dt[~fl].any()
    assert (rb.de_dt is None) == (ra.de_dt is None)
    if ra.de_dt is not None:
        assert _rel(rb.de_dt[fl], ra.de_dt[fl]) <= TOL[dtype]
        assert not rb.de_dt[~fl].any()
    return ra, rb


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
    terms = (Continuity(kernel_correction=False), PressureGradient(kernel_correction=False), ArtificialViscosity(alpha=0.5, beta=1.0, walls=True),
             DensityDiffusion(delta=0.1, c0=eos.c0, rho0=base.rho0))
    scene = dataclasses.replace(base, terms=terms, boundary=None)
    ov = ["scene=taylor_green", "scene.resolution=12"]
    pa = _solver(ov, "pairs", scene=scene)
    fu = _solver(ov, "fused", scene=scene)
    assert fu.fused.periodic == (1, 1) and fu.fused.walls is None
    _compare(pa, fu, torch.float64, seed=3)


PW = ["scene=pressure_wave", "scene.dx=0.004", "scene.tensile_correction=true"]  # 25 x 25 particles, stress on


def _pw_state(sol, seed=0):
    """A pressure-wave state with every term of comparable size: the deposited e, velocities
    N(0, 5 m/s) and densities 1e-4 off rho0 (p of either sign, ~1e6-1e7 Pa, so that the artificial
    stress acts where p < 0 and the AV (alpha c mu / rho) is of the order of p / rho^2)."""
    s = sol.initial_state()
    g = torch.Generator().manual_seed(seed)
    dt = s.rho.dtype
    s = s.replace(vel=5.0 * torch.randn(s.vel.shape, generator=g, dtype=dt),
                  rho=s.rho * (1 + 1e-4 * torch.randn(s.rho.shape, generator=g, dtype=dt)))
    s = s.replace(p=sol.scene.eos.pressure(s.rho, s.e), cs=sol.scene.eos.sound_speed(s.rho, s.e))
    nb = sol.allocate(s)
    return s.permute(nb.order), nb


@pytest.mark.parametrize("kgc, tensile", [(False, True), (False, False), (True, True)],
                         ids=["tensile", "no_tensile", "kgc_tensile"])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=["f64", "f32"])
def test_pressure_wave_rates_match_pair_path(kgc, tensile, dtype):
    """The pressure wave (polynomial EOS, internal energy with AV heating, artificial stress, with
    or without the kernel-gradient-corrected continuity and pressure terms) takes the fused path
    under auto; drho/dt, dv/dt, de/dt agree with the pair path to round-off."""
    ov = PW + [f"scene.tensile_correction={str(tensile).lower()}", f"scene.kernel_correction={str(kgc).lower()}"]
    pa, fu = _solver(ov, "pairs", dtype), _solver(ov, "auto", dtype)
    assert fu.interactions == "fused" and pa.interactions == "pairs"
    want = ENERGY | ENERGY_AV | (TENSILE if tensile else 0)
    assert fu.fused.flags & THERMO_TERMS == want
    assert fu.fused.flags & (KGC_CONT | 64) == ((KGC_CONT | 64) if kgc else 0)
    s, nb = _pw_state(pa)
    assert float(s.p.min()) < 0 < float(s.p.max())
    ra, rb = _compare(pa, fu, dtype, state=(s, nb))
    assert rb.de_dt.shape == s.rho.shape


def test_energy_and_tensile_branches_change_the_rates():
    """Each new branch of the kernel does something the pair path also does: the artificial
    stress changes dv/dt and de/dt, the AV heating changes de/dt (and both agree with the pair path)."""
    base = build_scene(compose(PW))
    av = next(t for t in base.terms if isinstance(t, ArtificialViscosity))
    tc = next(t for t in base.terms if isinstance(t, TensileCorrection))
    core = (Continuity(kernel_correction=False), PressureGradient(kernel_correction=False), av)
    variants = {"full": core + (InternalEnergy(alpha=av.alpha), tc), "no_tc": core + (InternalEnergy(alpha=av.alpha),),
                "no_heat": core + (InternalEnergy(), tc),
                "heat_only": (Continuity(kernel_correction=False), PressureGradient(kernel_correction=False), InternalEnergy(alpha=0.5, beta=1.0), tc)}
    rates = {}
    for name, terms in variants.items():
        scene = dataclasses.replace(base, terms=terms)
        pa, fu = _solver(PW, "pairs", scene=scene), _solver(PW, "fused", scene=scene)
        rates[name] = _compare(pa, fu, torch.float64, state=_pw_state(pa))[1]
    assert _rel(rates["no_tc"].dv_dt, rates["full"].dv_dt) > 1e-4
    assert _rel(rates["no_tc"].de_dt, rates["full"].de_dt) > 1e-4
    assert _rel(rates["no_heat"].de_dt, rates["full"].de_dt) > 1e-4
    assert torch.equal(rates["no_heat"].dv_dt, rates["full"].dv_dt)  # the heating is in de/dt only


def test_pressure_wave_beam_source_matches_pair_path():
    """A finite pulse (BeamDeposition, a pointwise de/dt on top of the kernel) with density diffusion:
    the same rates as the pair path inside the pulse and after it."""
    ov = PW + ["scene.pulse_length=2e-6", "scene.delta=0.1"]
    pa, fu = _solver(ov, "pairs"), _solver(ov, "auto")
    assert fu.interactions == "fused" and len(fu.fused.sources) == 1
    st = _pw_state(pa)
    on = _compare(pa, fu, torch.float64, state=st, t=1e-6)[1]
    off = _compare(pa, fu, torch.float64, state=st, t=3e-6)[1]
    assert _rel(on.de_dt, off.de_dt) > 1e-3


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=["f64", "f32"])
def test_periodic_box_with_energy_and_tensile(dtype):
    """Energy equation and artificial stress across the periodic boundaries (Taylor-Green box,
    minimum-image pairs), with an internal-energy field on the state so that the stress's work
    term runs too."""
    ov = ["scene=taylor_green", "scene.resolution=12"]
    base = build_scene(compose(ov))
    w_dp = float(base.kernel.w(torch.tensor(base.dx, dtype=torch.float64), base.h))
    terms = (Continuity(kernel_correction=False), PressureGradient(kernel_correction=False), ArtificialViscosity(alpha=0.3, beta=0.5),
             InternalEnergy(alpha=0.3, beta=0.5), TensileCorrection(w_dp=w_dp, epsilon=0.3))
    scene = dataclasses.replace(base, terms=terms, boundary=None)
    pa, fu = _solver(ov, "pairs", dtype, scene=scene), _solver(ov, "auto", dtype, scene=scene)
    assert fu.interactions == "fused" and fu.fused.periodic == (1, 1)
    s, nb = _perturbed(pa, seed=2)
    x = s.pos[:, 0]
    s = s.replace(e=1.0 + torch.sin(6.0 * x))
    assert float(s.p.min()) < 0
    _compare(pa, fu, dtype, state=(s, nb))


def test_tensile_correction_without_internal_energy():
    """TensileCorrection on a state without e (dam break, Adami walls: wall pairs included): dv/dt
    as the pair path, no de/dt on either path."""
    ov = ["scene.H_over_dx=10", "scene.kernel_correction=false"]
    base = build_scene(compose(ov))
    w_dp = float(base.kernel.w(torch.tensor(base.dx, dtype=torch.float64), base.h))
    scene = dataclasses.replace(base, terms=base.terms + (TensileCorrection(w_dp=w_dp, epsilon=0.5),))
    pa, fu = _solver(ov, "pairs", scene=scene), _solver(ov, "fused", scene=scene)
    assert fu.fused.flags & TENSILE
    s, nb = _perturbed(pa)
    s = s.replace(p=s.p - 0.3 * s.p.max())  # tension somewhere (the Tait EOS of the scene clamps p at 0)
    ra, rb = _compare(pa, fu, torch.float64, state=(s, nb))
    assert ra.de_dt is None and rb.de_dt is None


@pytest.mark.parametrize("kgc", [True, False], ids=["kgc", "plain"])
def test_dam_break_runs_the_kernel_it_ran_before(kgc):
    """The dam break sets none of the energy / artificial-stress flags: the row code without them
    runs, and no de/dt is allocated (the op returns an empty one). Without the kernel-gradient
    correction, forcing the other instantiation with a term of zero effect (TensileCorrection with
    epsilon = 0) gives bit-identical rates: the shared terms are the same code in both."""
    sol = _solver(["scene.H_over_dx=10", f"scene.kernel_correction={str(kgc).lower()}"], "auto")
    assert sol.interactions == "fused" and sol.fused.flags & THERMO_TERMS == 0
    s, nb = _perturbed(sol)
    t = torch.zeros((), dtype=torch.float64)
    s1, ref = sol.rhs(s, t, nb)
    assert ref.de_dt is None
    f, ops = sol.fused, load(cuda=False)
    out = ops.wcsph_rates(s1.pos, s1.vel, s1.rho, s1.p, s1.cs, s1.m, s1.ptype, nb.idx, list(f.box), list(f.periodic),
                          f.kernel, f.h, f.flags, f.alpha, f.beta, 0.01, f.delta, f.c0, f.rho0, list(f.dd_gravity))
    assert out[2].numel() == 0 and torch.equal(out[0], ref.drho_dt)
    if not kgc:
        sol.fused = dataclasses.replace(f, flags=f.flags | TENSILE, tc_epsilon=0.0, tc_w_dp=1.0)
        got = sol.rhs(s, t, nb)[1]
        assert torch.equal(got.dv_dt, ref.dv_dt) and torch.equal(got.drho_dt, ref.drho_dt) and got.de_dt is None


def test_av_heating_unlike_the_av_force_falls_back():
    """AV heating with other coefficients than the AV force (the kernel has one Pi_ij):
    UnsupportedScene under fused, the pair path under auto."""
    base = build_scene(compose(PW))
    odd = dataclasses.replace(base, terms=(Continuity(kernel_correction=False), PressureGradient(kernel_correction=False), ArtificialViscosity(alpha=0.1),
                                           InternalEnergy(alpha=0.2)))
    with pytest.raises(UnsupportedScene, match="AV heating"):
        _solver(PW, "fused", scene=odd)
    assert _solver(PW, "auto", scene=odd).interactions == "pairs"


@pytest.mark.parametrize("guard", ["eigenvalue", "trace"])
@pytest.mark.parametrize("ov, pressure_kgc", [(["scene.H_over_dx=10"], True), (["scene.H_over_dx=10"], False),
                                              (["scene=dam_break_3d", "scene.resolution=3"], True)],
                         ids=["2d-kgc_pressure", "2d-plain_pressure", "3d-kgc_pressure"])
def test_corrected_continuity_matches_pair_path(ov, pressure_kgc, guard):
    """Continuity(kernel_correction=True): sum_ab L_ab J_ab (2D and 3D adjugates, the guard's
    switch to L = I: the smallest eigenvalue of M (Sylvester's minors) or tr M / d) against the
    pair path's L_i^T v_ij, with the pressure term corrected or not; and it changes drho/dt (the
    flag is not dropped)."""
    base = build_scene(compose(ov))
    rest = tuple(t for t in base.terms if not isinstance(t, (Continuity, PressureGradient)))
    scene = dataclasses.replace(base, terms=(Continuity(kernel_correction=True, correction_guard=guard),
                                             PressureGradient(kernel_correction=pressure_kgc, correction_guard=guard))
                                + rest)
    pa, fu = _solver(ov, "pairs", scene=scene), _solver(ov, "fused", scene=scene)
    assert fu.fused.flags & KGC_CONT and bool(fu.fused.flags & 64) == pressure_kgc
    assert bool(fu.fused.flags & KGC_EIG) == (guard == "eigenvalue")
    st = _perturbed(pa)
    ra, rb = _compare(pa, fu, torch.float64, state=st)
    plain = _solver(ov, "fused", scene=dataclasses.replace(
        scene, terms=(Continuity(kernel_correction=False),) + scene.terms[1:]))
    r0 = plain.rhs(*st[:1], torch.zeros((), dtype=torch.float64), st[1])[1]
    assert _rel(r0.drho_dt, rb.drho_dt) > 1e-4
    if not pressure_kgc:
        assert torch.equal(r0.dv_dt, rb.dv_dt)


@pytest.mark.parametrize("kgc", [False, True], ids=["plain", "kgc"])
def test_shock_tube_1d_energy_matches_pair_path(kgc):
    """1D: the shock tube without artificial conductivity (AV with beta, its heating, frozen end
    particles as walls), and with the corrected continuity and pressure (1D inverse)."""
    ov = ["scene=shock_tube", "scene.resolution=100", "scene.alpha_u=0"]
    base = build_scene(compose(ov))
    scene = base
    if kgc:
        scene = dataclasses.replace(base, terms=(Continuity(kernel_correction=True),
                                                 PressureGradient(kernel_correction=True)) + base.terms[2:])
    pa, fu = _solver(ov, "pairs", scene=scene), _solver(ov, "auto", scene=scene)
    assert fu.interactions == "fused" and fu.fused.flags & ENERGY_AV and fu.fused.beta > 0
    _compare(pa, fu, torch.float64)


def test_short_pressure_wave_run_matches_pair_path():
    a = Runner(_solver(PW, "pairs"), max_steps=2).start().advance_to(1e9)
    b = Runner(_solver(PW, "auto"), max_steps=2).start().advance_to(1e9)
    sa, sb = a.frame_state(), b.frame_state()
    assert b.solver.interactions == "fused" and a.step_count == b.step_count == 2
    torch.testing.assert_close(sb.pos, sa.pos, rtol=0, atol=1e-15)
    torch.testing.assert_close(sb.e, sa.e, rtol=1e-11, atol=0)
    torch.testing.assert_close(sb.p, sa.p, rtol=0, atol=1e-9 * float(sa.p.abs().max()))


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


SPRAY_SCENES = {"dam_break_kgc": ["scene.H_over_dx=10"],
                "dam_break_plain": ["scene.H_over_dx=10", "scene.kernel_correction=false"],
                "dam_break_3d": ["scene=dam_break_3d", "scene.resolution=3"],
                "pressure_wave": PW + ["scene.kernel_correction=true"],
                "periodic": ["scene=taylor_green", "scene.resolution=12"]}


@pytest.mark.parametrize("name", list(SPRAY_SCENES))
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=["f64", "f32"])
def test_spray_terms_match_pair_path(name, dtype):
    """AmbientSpray's parts of the interaction pass (its extra viscosity from the sound speeds of
    a set of marked particles, and the support moment) in every compiled variant of the row code
    (plain, corrected pressure, energy with corrected continuity; 2D, 3D, a periodic box) against
    the pair path; the extra viscosity changes dv/dt and nothing else."""
    ov = SPRAY_SCENES[name]
    base = build_scene(compose(ov))
    terms, boundary = base.terms, base.boundary
    if name == "periodic":  # fused terms, no boundary (Taylor-Green's viscosity and shifting are not fused)
        terms, boundary = (Continuity(kernel_correction=False), PressureGradient(kernel_correction=False),
                           ArtificialViscosity(alpha=0.1)), None
    scene = dataclasses.replace(base, terms=tuple(t for t in terms if not isinstance(t, AmbientSpray))
                                + (AmbientSpray(rho_ambient=base.rho0, alpha=0.3),), boundary=boundary)
    pa, fu = _solver(ov, "pairs", dtype, scene=scene), _solver(ov, "fused", dtype, scene=scene)
    s, nb = _pw_state(pa) if name == "pressure_wave" else _perturbed(pa)
    fl = s.ptype == 0
    marked = fl & (torch.rand(s.n, generator=torch.Generator().manual_seed(5)) < 0.2).to(fl.device)
    s = fu.spray.reset(s, marked, scene.eos)
    cs = fu.spray.sound_speed_of_pairs(s, marked)
    t = torch.zeros((), dtype=torch.float64)
    sa, ra, ma = pa.rhs(s, t, nb, cs, True)
    sb, rb, mb = fu.rhs(s, t, nb, cs, True)
    for a, b in ((ra.drho_dt, rb.drho_dt), (ra.dv_dt, rb.dv_dt), (ma, mb)):
        assert _rel(b[fl], a[fl]) <= TOL[dtype]
    assert not mb[~fl].any() and float(mb[fl].min()) > 0.2  # a moment of every fluid row, none on walls
    if ra.de_dt is not None:
        assert _rel(rb.de_dt[fl], ra.de_dt[fl]) <= TOL[dtype]
    plain = fu.rhs(s, t, nb)[1]
    assert _rel(plain.dv_dt, rb.dv_dt) > 1e-4
    assert torch.equal(plain.drho_dt, rb.drho_dt)
    assert torch.equal(fu.rhs(s, t, nb, None, True)[1].dv_dt, plain.dv_dt)  # the moment alone changes nothing
    assert torch.allclose(fu.support_moment(sb, nb)[fl], mb[fl], rtol=0, atol=10 * TOL[dtype])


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
    pw = _solver(PW, "fused")
    s, nb = _pw_state(pw)
    f = pw.fused
    torch.library.opcheck(ops.wcsph_rates.default,
                          (s.pos, s.vel, s.rho, s.p, s.cs, s.m, s.ptype, nb.idx, list(f.box), list(f.periodic), f.kernel,
                           f.h, f.flags | 2048, f.alpha, f.beta, 0.01, f.delta, f.c0, f.rho0, list(f.dd_gravity),
                           f.tc_epsilon, f.tc_n, f.tc_w_dp), test_utils=("test_schema", "test_faketensor"))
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
    args = (s.pos, s.vel, s.rho, s.p, s.cs, s.m, s.ptype, nb.idx, list(f.box), list(f.periodic), f.kernel, f.h)
    rest = (0.0, 0.0, 0.01, 0.0, 0.0, 0.0, [0.0, 0.0])
    with pytest.raises(RuntimeError, match="flag bits"):
        ops.wcsph_rates(*args, f.flags | 2 * MOMENT, *rest)
    with pytest.raises(RuntimeError, match="cs_spray"):  # the spray viscosity without its sound speeds
        ops.wcsph_rates(*args, f.flags | SPRAY_AV, *rest)
    with pytest.raises(RuntimeError, match="cs_spray"):
        ops.wcsph_rates(*args, f.flags | SPRAY_AV, *rest, cs_spray=s.cs[:-1], alpha_spray=0.3)
    with pytest.raises(RuntimeError, match="tc_w_dp"):
        ops.wcsph_rates(*args, TENSILE, *rest, 0.2, 4, 0.0)
    with pytest.raises(RuntimeError, match="tc_n"):
        ops.wcsph_rates(*args, TENSILE, *rest, 0.2, 0, 1.0)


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
                        f.kernel, f.h, f.flags, 0.0, 0.0, 0.01, 0.0, 0.0, 0.0, [0.0, 0.0], threads_per_row=3)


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


DROP = [f"scene={Path(__file__).resolve().parent.parent / 'examples' / 'elliptical_drop.py'}", "scene.R_over_dx=8"]


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=["f64", "f32"])
def test_default_correction_on_a_strained_free_surface_matches_pair_path(dtype):
    """The terms' defaults (corrected continuity and pressure, "eigenvalue" guard) on the elliptical
    drop (no walls) stretched 2:1, with a splash of three particles beside it: the guard keeps the
    correction on at the free surface and in the strained interior and turns it off on the splash
    (smallest eigenvalue < 0.25), in both paths alike."""
    from torchsph.terms import kernel_gradient_correction, make_pairs

    base = build_scene(compose(DROP))
    assert all(t.kernel_correction and t.correction_guard == "eigenvalue"
               for t in base.terms if isinstance(t, (Continuity, PressureGradient)))
    st = base.state
    pos = st.pos * torch.tensor([0.7, 1 / 0.7], dtype=st.pos.dtype)
    dx = base.dx
    splash = torch.tensor([[0.0, 2.0], [dx, 2.0], [0.0, 2.0 + dx]], dtype=st.pos.dtype)
    n = st.n
    st = st.replace(pos=torch.cat([pos, splash]), vel=torch.cat([st.vel, st.vel[:3]]), rho=torch.cat([st.rho, st.rho[:3]]),
                    p=torch.cat([st.p, st.p[:3]]), cs=torch.cat([st.cs, st.cs[:3]]), m=torch.cat([st.m, st.m[:3]]),
                    ptype=torch.cat([st.ptype, st.ptype[:3]]), pid=torch.arange(n + 3))
    scene = dataclasses.replace(base, state=st)
    pa, fu = _solver(DROP, "pairs", dtype, scene=scene), _solver(DROP, "fused", dtype, scene=scene)
    assert fu.fused.flags & KGC_EIG and fu.fused.flags & KGC_CONT and fu.fused.flags & 64
    s, nb = _perturbed(pa)
    L = kernel_gradient_correction(s, make_pairs(s.pos, nb, base.kernel, base.h, base.domain))
    eye = torch.eye(2, dtype=L.dtype)
    off = (L == eye).all(-1).all(-1)
    assert 1 <= int(off.sum()) <= 10  # the splash (and at most a few others) uncorrected
    trace = kernel_gradient_correction(s, make_pairs(s.pos, nb, base.kernel, base.h, base.domain), "trace")
    assert int((trace == eye).all(-1).all(-1).sum()) > 10 * int(off.sum())  # the trace guard turns off far more
    _compare(pa, fu, dtype, state=(s, nb))


def test_different_guards_in_the_two_terms_take_the_pair_path():
    base = build_scene(compose(DROP))
    rest = tuple(t for t in base.terms if not isinstance(t, (Continuity, PressureGradient)))
    odd = dataclasses.replace(base, terms=(Continuity(), PressureGradient(correction_guard="trace")) + rest)
    with pytest.raises(UnsupportedScene, match="different guards"):
        _solver(DROP, "fused", scene=odd)
    assert _solver(DROP, "auto", scene=odd).interactions == "pairs"
    with pytest.raises(ValueError, match="correction_guard"):
        Continuity(correction_guard="none")
