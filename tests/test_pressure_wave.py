"""Issue 3, the mercury pressure wave: polynomial EOS, internal-energy equation, energy deposition,
tensile correction, the pressure_wave scene against exact linear acoustics (CPU, ~1 minute)."""
import math

import numpy as np
import pytest
import torch

from torchsph.config import ConfigError, SolverConfig
from torchsph.domain import Domain
from torchsph.eos import Polynomial
from torchsph.geometry import lattice
from torchsph.kernels import make_kernel
from torchsph.runner import Runner
from torchsph.solver import Solver
from torchsph.scenes import Scene, make_state
from torchsph.sources import BeamDeposition, GaussianDeposition, e0_for_peak_pressure
from torchsph.state import FLUID
from torchsph.terms import (ArtificialViscosity, Continuity, InternalEnergy, PressureGradient, TensileCorrection,
                            make_pairs)

HG = dict(rho0=13546.0, C1=13546.0 * 1450.0**2, C4=2.73476, C5=2.73476)


# ------------------------------------------------------------------------------ polynomial EOS
def test_polynomial_hand_values():
    eos = Polynomial(rho0=1000.0, C0=1e5, C1=2e9, C2=1e9, C3=5e8, C4=0.5, C5=0.3, C6=0.1)
    rho = torch.tensor([1010.0], dtype=torch.float64)
    e = torch.tensor([100.0], dtype=torch.float64)  # E = rho0 e = 1e5 J/m^3, mu = 0.01
    # 1e5 + 2e9*0.01 + 1e9*1e-4 + 5e8*1e-6 + (0.5 + 0.003 + 1e-5) * 1e5
    assert float(eos.pressure(rho, e)) == pytest.approx(20_250_801.0, rel=1e-12)
    # c^2 = (dp/drho)_s = (dp/drho)_e + p/rho^2 (dp/de)_rho, checked by central differences
    d = 1e-4
    dp_drho = (eos.pressure(rho + d, e) - eos.pressure(rho - d, e)) / (2 * d)
    dp_de = (eos.pressure(rho, e + d) - eos.pressure(rho, e - d)) / (2 * d)
    c2 = dp_drho + eos.pressure(rho, e) / rho**2 * dp_de
    assert float(eos.sound_speed(rho, e)) ** 2 == pytest.approx(float(c2), rel=1e-7)
    assert float(eos.density(torch.tensor([3e7], dtype=torch.float64)).sub(1000).abs()) > 0
    p_back = eos.pressure(eos.density(torch.tensor([3e7], dtype=torch.float64)), torch.zeros(1, dtype=torch.float64))
    assert float(p_back) == pytest.approx(3e7, rel=1e-10)


def test_polynomial_mercury_and_cutoff():
    eos = Polynomial(**HG)
    rho = torch.tensor([13546.0, 13546.0 * 1.001], dtype=torch.float64)
    assert float(eos.sound_speed(rho[:1], torch.zeros(1, dtype=torch.float64))) == pytest.approx(1450.0, rel=1e-12)
    e0 = e0_for_peak_pressure(eos, 20e6)
    assert e0 == pytest.approx(20e6 / (2.73476 * 13546.0), rel=1e-12)  # p0 = Gamma rho0 e0
    assert float(eos.pressure(rho[:1], torch.tensor([e0], dtype=torch.float64))) == pytest.approx(20e6, rel=1e-12)
    cut = Polynomial(**HG, p_min=-1e6)
    low = torch.tensor([13546.0 * 0.999], dtype=torch.float64)  # p = -2.85e7 Pa without the cut-off
    assert float(cut.pressure(low)) == -1e6
    assert float(eos.pressure(low)) == pytest.approx(-0.001 * HG["C1"])
    assert float(cut.sound_speed(low)) > 0


# ------------------------------------------------------------------------------ energy conservation
def _block_scene(tensile: bool):
    torch.manual_seed(0)
    dx = 1e-3
    pos = lattice((0.0, 0.0), (0.016, 0.016), dx)
    pos = pos + 0.1 * dx * (torch.rand_like(pos) - 0.5)
    vel = 2.0 * (torch.rand_like(pos) - 0.5)  # m/s
    eos = Polynomial(**HG)
    rho = 13546.0 * (1.0 + 2e-4 * (torch.rand(pos.shape[0], dtype=torch.float64) - 0.5))  # tension and compression
    state = make_state(pos, rho, eos, dx, fluid_vel=vel, energy=torch.full((pos.shape[0],), 10.0, dtype=torch.float64))
    kernel = make_kernel("wendland_c2", 2)
    terms = [Continuity(), PressureGradient(), ArtificialViscosity(alpha=0.5, beta=1.0), InternalEnergy(alpha=0.5, beta=1.0)]
    if tensile:
        terms.append(TensileCorrection(w_dp=float(kernel.w(torch.tensor(dx), 1.3 * dx))))
    return Scene(name="block", dim=2, dx=dx, h=1.3 * dx, kernel=kernel, domain=Domain((-0.01, -0.01), (0.026, 0.026)),
                 state=state, eos=eos, terms=tuple(terms), t_end=1.0, frame_dt=1.0, rho0=13546.0)


def _total_energy(s):
    f = s.ptype == FLUID
    return float((s.m[f] * (0.5 * (s.vel[f] ** 2).sum(1) + s.e[f])).sum()), float((0.5 * s.m[f] * (s.vel[f] ** 2).sum(1)).sum())


@pytest.mark.parametrize("tensile", [False, True])
def test_energy_conserved_without_deposition(tensile):
    scene = _block_scene(tensile)
    sol = Solver(scene, SolverConfig(), "cpu", torch.float64)
    r = Runner(sol).start()
    E0, K0 = _total_energy(r.frame_state())
    r.advance_to(20 * r.dt)  # ~20 steps, CFL 0.25
    E1, K1 = _total_energy(r.frame_state())
    assert r.step_count >= 15
    exchanged = abs(K1 - K0)
    assert exchanged > 0.1 * K0  # energy really is exchanged between kinetic and internal
    # total drift is time-integration error only (third order with the EOS applied after every
    # RK blend; 0.75 % of the exchanged energy before that fix, 0.06 % after)
    assert abs(E1 - E0) < 0.005 * exchanged


def test_pressure_consistent_with_density_after_a_step():
    scene = _block_scene(False)
    r = Runner(Solver(scene, SolverConfig(), "cpu", torch.float64)).start()
    r.advance_to(3 * r.dt)
    s = r.s
    assert torch.allclose(s.p, scene.eos.pressure(s.rho, s.e), rtol=0, atol=1e-6 * float(s.p.abs().max()))


def test_internal_energy_semi_discrete_balance():
    """sum_i m_i (v_i . dv_i/dt + de_i/dt) = 0 for the pressure + AV + tensile terms (exact, round-off)."""
    scene = _block_scene(True)
    s = scene.state
    kernel = make_kernel("wendland_c2", 2)
    sol = Solver(scene, SolverConfig(), "cpu", torch.float64)
    nbrs = sol.allocate(s)
    s = s.permute(nbrs.order)
    pr = make_pairs(s.pos, nbrs, kernel, 1.3 * scene.dx, scene.domain)
    rates = None
    for term in scene.terms:
        rt = term(s, pr, 0.0)
        rates = rt if rates is None else rates + rt
    power = (s.m * ((s.vel * rates.dv_dt).sum(1) + rates.de_dt)).sum()
    scale = (s.m * (s.vel * rates.dv_dt).sum(1)).abs().sum()
    assert abs(float(power)) < 1e-10 * float(scale)


# ------------------------------------------------------------------------------ deposition
def test_beam_deposition_rate_and_window():
    pos = torch.tensor([[0.0, 0.0], [0.004, 0.0]], dtype=torch.float64)
    s = make_state(pos, torch.full((2,), 13546.0, dtype=torch.float64), Polynomial(**HG), 1e-3,
                   energy=torch.zeros(2, dtype=torch.float64))
    beam = BeamDeposition((0.0, 0.0), 0.004, e0=540.0, tau=1e-6)
    on = beam(s, None, torch.tensor(0.5e-6, dtype=torch.float64)).de_dt
    assert torch.allclose(on, torch.tensor([540.0 / 1e-6, 540.0 / 1e-6 * math.exp(-0.5)], dtype=torch.float64))
    assert float(beam(s, None, torch.tensor(1e-6, dtype=torch.float64)).de_dt.abs().sum()) == 0.0
    assert float(beam(s, None, torch.tensor(-1e-9, dtype=torch.float64)).de_dt.abs().sum()) == 0.0
    e = GaussianDeposition((0.0, 0.0), 0.004, 540.0).energy(pos)
    assert torch.allclose(e, torch.tensor([540.0, 540.0 * math.exp(-0.5)], dtype=torch.float64))


# ------------------------------------------------------------------------------ config
def _compose(over):
    from torchsph.app import compose

    return compose(["scene=pressure_wave"] + over)


@pytest.mark.parametrize("over, msg", [
    (["scene.material.C1=null"], "scene.material.C1 is missing"),
    (["scene.material.C4=???"], "scene.material.C4 is missing"),
    (["scene.material.rho0=-1"], "must be positive"),
    (["scene.dx=0.1"], "fewer than 10"),
    (["scene.p_min=1e6"], "p_min"),
])
def test_bad_material_config_raises(over, msg):
    from torchsph.app import build_scene

    with pytest.raises(ConfigError, match=msg):
        build_scene(_compose(over))


def test_material_defaults_from_csv():
    cfg = _compose([])
    m = cfg.scene.material
    assert m.rho0 == 13546.0 and m.C1 == pytest.approx(13546.0 * 1450.0**2)
    assert m.C4 == m.C5 == pytest.approx(2.73476) and m.C0 == m.C2 == m.C3 == m.C6 == 0.0
    assert _compose(["scene.material.C1=2.85198e10"]).scene.material.C1 == 2.85198e10


# ------------------------------------------------------------------------------ the scene vs exact
def test_pressure_wave_coarse_follows_exact(tmp_path):
    """dx = 1 mm (sigma/dx = 4), to 18 us: the direct wave has passed the 2.5 cm probe, no
    reflection yet. Tolerance: 15 % of the peak initial pressure A at the centre and at 2.5 cm
    (measured ~11 % and ~4 %, dominated by kernel smoothing at this coarse resolution), and the
    2.5 cm peak within 35 % (measured ~28 % low)."""
    from torchsph.app import run
    from torchsph.io import read_table
    from torchsph.scenes.pressure_wave import probe_reference

    run(_compose(["scene.dx=0.001", "scene.t_end=1.8e-5", "output.progress=false"]), tmp_path, progress=False)
    d = read_table(tmp_path / "probes.csv")
    assert list(d) == ["time", "p_centre", "p_x25", "p_x45", "p_diag35"]
    assert len(d["time"]) > 30 and np.all(np.diff(d["time"]) > 0) and d["time"][-1] == pytest.approx(1.8e-5)
    A = 20e6
    ref = probe_reference(d["time"], A, 0.004, 1450.0, 0.1)
    assert np.abs(d["p_centre"] - ref["p_centre"]).max() < 0.15 * A
    assert np.abs(d["p_x25"] - ref["p_x25"]).max() < 0.15 * A
    assert abs(d["p_x25"].max() / ref["p_x25"].max() - 1) < 0.35
    assert np.abs(d["p_x45"]).max() < 0.01 * A  # the wave has not reached 4.5 cm
    for f in ("probes.png", "pressure_field.png", "diagnostics.csv", "trajectory.h5"):
        assert (tmp_path / f).exists()
