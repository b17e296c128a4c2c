"""Physics terms: agreement with a brute-force pair sum, conservation (antisymmetry), lattice values."""
import pytest
import torch

from torchsph.domain import Domain
from torchsph.eos import Tait
from torchsph.geometry import lattice
from torchsph.kernels import make_kernel
from torchsph.neighbors import NeighborSearch
from torchsph.state import ParticleState
from torchsph.terms import (ArtificialViscosity, Continuity, DensityDiffusion, InternalEnergy, PressureGradient,
                            kernel_gradient_correction, make_pairs)

DX = 0.1
H = 1.3 * DX


def _blob(seed=0, n_side=10):
    gen = torch.Generator().manual_seed(seed)
    pos = lattice((0.0, 0.0), (n_side * DX, n_side * DX), DX)
    pos = pos + 0.2 * DX * (torch.rand(pos.shape, generator=gen, dtype=torch.float64) - 0.5)
    n = pos.shape[0]
    rho = 1000.0 * (1 + 0.01 * torch.rand(n, generator=gen, dtype=torch.float64))
    eos = Tait(1000.0, 20.0)
    s = ParticleState(pos=pos, vel=torch.randn(n, 2, generator=gen, dtype=torch.float64), rho=rho,
                      p=eos.pressure(rho), cs=eos.sound_speed(rho), m=rho * DX**2,
                      ptype=torch.zeros(n, dtype=torch.int8), pid=torch.arange(n),
                      e=torch.rand(n, generator=gen, dtype=torch.float64))
    kernel = make_kernel("cubic_spline", 2)
    dom = Domain((-1.0, -1.0), (2.0, 2.0))
    nbrs = NeighborSearch(dom, 2 * H).allocate(pos)
    s = s.permute(nbrs.order)
    return s, make_pairs(s.pos, nbrs, kernel, H, dom), kernel


def _brute_continuity(s, kernel):
    n = s.n
    out = torch.zeros(n, dtype=torch.float64)
    for i in range(n):
        r_ij = s.pos[i] - s.pos
        r = r_ij.norm(dim=1)
        near = (r < 2 * H) & (r > 0)
        F = kernel.grad_factor(r[near], H)
        out[i] = (s.m[near] * F * ((s.vel[i] - s.vel[near]) * r_ij[near]).sum(1)).sum()
    return out


def test_continuity_equals_brute_force_pair_sum():
    s, pr, kernel = _blob()
    got = Continuity(kernel_correction=False)(s, pr, 0.0).drho_dt
    assert torch.allclose(got, _brute_continuity(s, kernel), rtol=1e-10, atol=1e-8)


@pytest.mark.parametrize("term", [PressureGradient(kernel_correction=False), ArtificialViscosity(alpha=0.5, beta=1.0, walls=True)])
def test_momentum_terms_conserve_linear_momentum(term):
    s, pr, _ = _blob(1)
    dv = term(s, pr, 0.0).dv_dt
    total = (s.m[:, None] * dv).sum(0)
    scale = (s.m[:, None] * dv).abs().sum()
    assert float(total.norm() / scale) < 1e-12


def test_density_diffusion_conserves_volume_weighted_sum_and_smooths():
    s, pr, _ = _blob(2)
    dd = DensityDiffusion(delta=0.1, c0=20.0, rho0=1000.0)
    drho = dd(s, pr, 0.0).drho_dt
    vol = s.m / s.rho
    assert abs(float((vol * drho).sum())) < 1e-9 * float((vol * drho).abs().sum())
    # it diffuses: the density variance decreases along the rate
    dev = s.rho - s.rho.mean()
    assert float((dev * drho * vol).sum()) < 0


def test_energy_equation_balances_pressure_and_viscous_work():
    """d/dt (KE + IE) = sum m v.dv + sum m de = 0 for pressure + AV with matching InternalEnergy."""
    s, pr, _ = _blob(3)
    av = dict(alpha=0.3, beta=0.6)
    dv = PressureGradient(kernel_correction=False)(s, pr, 0.0).dv_dt + ArtificialViscosity(walls=True, **av)(s, pr, 0.0).dv_dt
    de = InternalEnergy(**av)(s, pr, 0.0).de_dt
    power = (s.m[:, None] * s.vel * dv).sum() + (s.m * de).sum()
    assert abs(float(power)) < 1e-10 * float((s.m * de).abs().sum())


def test_uniform_pressure_gives_no_force_inside_a_lattice():
    n_side = 12
    pos = lattice((0.0, 0.0), (n_side * DX, n_side * DX), DX)
    n = pos.shape[0]
    rho = torch.full((n,), 1000.0, dtype=torch.float64)
    s = ParticleState(pos=pos, vel=torch.zeros(n, 2, dtype=torch.float64), rho=rho,
                      p=torch.full((n,), 5e4, dtype=torch.float64), cs=torch.full((n,), 20.0, dtype=torch.float64),
                      m=rho * DX**2, ptype=torch.zeros(n, dtype=torch.int8), pid=torch.arange(n))
    dom = Domain((-1.0, -1.0), (2.0, 2.0))
    nbrs = NeighborSearch(dom, 2 * H).allocate(pos)
    s = s.permute(nbrs.order)
    pr = make_pairs(s.pos, nbrs, make_kernel("wendland_c2", 2), H, dom)
    dv = PressureGradient(kernel_correction=False)(s, pr, 0.0).dv_dt
    inner = ((s.pos > 3 * DX) & (s.pos < (n_side - 3) * DX)).all(1)
    edge = ~((s.pos > DX) & (s.pos < (n_side - 1) * DX)).all(1)
    assert float(dv[inner].norm(dim=1).max()) < 1e-9 * float(dv[edge].norm(dim=1).max())


@pytest.mark.parametrize("kernel_name", ["wendland_c2", "cubic_spline"])
def test_kernel_gradient_correction_balances_a_linear_pressure_exactly(kernel_name):
    """A linear (hydrostatic-like) pressure on a perturbed lattice of uniform density: the corrected
    symmetric pressure term gives -grad p / rho to round-off wherever the support is full (up to the
    p_i sum_j V_j grad W_ij part, zero for a uniform pressure only on a regular lattice: so the
    lattice is left regular and only p varies), while the uncorrected one misses by the kernel's
    lattice moment (2.6 % for Wendland C2 at h = 1.3 dx)."""
    n_side = 16
    pos = lattice((0.0, 0.0), (n_side * DX, n_side * DX), DX)
    n = pos.shape[0]
    rho = torch.full((n,), 1000.0, dtype=torch.float64)
    grad_p = torch.tensor([300.0, -9810.0], dtype=torch.float64)
    p = 5e4 + pos @ grad_p
    s = ParticleState(pos=pos, vel=torch.zeros(n, 2, dtype=torch.float64), rho=rho, p=p,
                      cs=torch.full((n,), 20.0, dtype=torch.float64), m=rho * DX**2,
                      ptype=torch.zeros(n, dtype=torch.int8), pid=torch.arange(n), e=torch.zeros(n, dtype=torch.float64))
    kernel = make_kernel(kernel_name, 2)
    dom = Domain((-1.0, -1.0), (3.0, 3.0))
    nbrs = NeighborSearch(dom, kernel.support * H).allocate(pos)
    s = s.permute(nbrs.order)
    pr = make_pairs(s.pos, nbrs, kernel, H, dom)
    inner = ((s.pos > 3 * DX) & (s.pos < (n_side - 3) * DX)).all(1)
    exact = -grad_p / 1000.0
    plain = PressureGradient(kernel_correction=False)(s, pr, 0.0).dv_dt[inner]
    fixed = PressureGradient(kernel_correction=True)(s, make_pairs(s.pos, nbrs, kernel, H, dom), 0.0).dv_dt[inner]
    err_plain = float(((plain - exact).norm(dim=1) / exact.norm()).max())
    err_fixed = float(((fixed - exact).norm(dim=1) / exact.norm()).max())
    assert err_fixed < 1e-10
    if kernel_name == "wendland_c2":
        assert 0.02 < err_plain < 0.03
    # at the free edge of the blob the correction switches itself off (L = I): no blow-up there
    edge = PressureGradient(kernel_correction=True)(s, make_pairs(s.pos, nbrs, kernel, H, dom), 0.0).dv_dt[~inner]
    assert torch.isfinite(edge).all()


def test_local_hydrostatic_density_diffusion_vanishes_on_the_compressible_column():
    """On the exact compressible Tait column, rho = rho0 (1 + (gamma - 1) g d / c0^2)^(1/(gamma - 1))
    (d the depth; dp/dz = -rho g), the diffusion's interior rate is (nearly) zero with the local
    hydrostatic correction and is not with the linearised one, whose slope rho0 g / c0^2 is that of
    an incompressible column. Strongly compressed column: g H / c0^2 = 0.05."""
    n_side, g, gamma = 20, 9.81, 7.0
    Hc = n_side * DX
    c0 = (g * Hc / 0.05) ** 0.5
    eos = Tait(1000.0, c0, gamma)
    pos = lattice((0.0, 0.0), (n_side * DX, Hc), DX)
    d = Hc - pos[:, 1]
    rho = 1000.0 * (1 + (gamma - 1) * g * d / c0**2) ** (1 / (gamma - 1))
    n = pos.shape[0]
    s = ParticleState(pos=pos, vel=torch.zeros(n, 2, dtype=torch.float64), rho=rho, p=eos.pressure(rho),
                      cs=eos.sound_speed(rho), m=rho * DX**2, ptype=torch.zeros(n, dtype=torch.int8), pid=torch.arange(n))
    dom = Domain((-1.0, -1.0), (3.0, 3.0))
    nbrs = NeighborSearch(dom, 2 * H).allocate(pos)
    s = s.permute(nbrs.order)
    pr = make_pairs(s.pos, nbrs, make_kernel("wendland_c2", 2), H, dom)
    inner = ((s.pos > 3 * DX) & (s.pos < (n_side - 3) * DX)).all(1)
    rates = {}
    for form in ("linear", "local"):
        dd = DensityDiffusion(delta=0.1, c0=c0, rho0=1000.0, gravity=(0.0, -g), hydrostatic=form)
        rates[form] = float(dd(s, pr, 0.0).drho_dt[inner].abs().max())
    assert rates["local"] < 0.05 * rates["linear"], rates
    with pytest.raises(ValueError, match="linear or local"):
        DensityDiffusion(delta=0.1, c0=c0, rho0=1000.0, gravity=(0.0, -g), hydrostatic="exact")


def _water_at_rest(pos, p, lo, hi, kernel_name="wendland_c2"):
    """Fluid at rest on ``pos`` (rho0 = 1000 kg/m^3, pressure ``p``) in the box lo-hi, in cell order,
    with its pairs: (state, pairs)."""
    n = pos.shape[0]
    rho = torch.full((n,), 1000.0, dtype=torch.float64)
    s = ParticleState(pos=pos, vel=torch.zeros(n, 2, dtype=torch.float64), rho=rho, p=p,
                      cs=torch.full((n,), 20.0, dtype=torch.float64), m=rho * DX**2,
                      ptype=torch.zeros(n, dtype=torch.int8), pid=torch.arange(n))
    kernel = make_kernel(kernel_name, 2)
    dom = Domain(lo, hi)
    nbrs = NeighborSearch(dom, kernel.support * H).allocate(pos)
    s = s.permute(nbrs.order)
    return s, make_pairs(s.pos, nbrs, kernel, H, dom)


def _half_plane():
    """A lattice filling y <= 0 (its top row at y = -dx/2) with the linear pressure p = -G (y + dx/2),
    zero on the top row, and its pairs: (state, pairs, top row mask, grad p)."""
    n_side = 16
    pos = lattice((0.0, -n_side * DX), (n_side * DX, 0.0), DX)
    grad_p = torch.tensor([0.0, -9810.0], dtype=torch.float64)
    s, pr = _water_at_rest(pos, (pos[:, 1] + 0.5 * DX) * grad_p[1], (-1.0, -3.0), (3.0, 1.0))
    mid = (s.pos[:, 0] > 4 * DX) & (s.pos[:, 0] < (n_side - 4) * DX)
    return s, pr, mid & (s.pos[:, 1] > -DX), grad_p


def test_eigenvalue_guard_corrects_the_free_surface_row_and_the_trace_guard_does_not():
    """Under a plane free surface (half a support) the moment matrix has eigenvalues ~0.49 and
    ~0.76: the "eigenvalue" guard (lambda_min >= 0.25) corrects the surface row, the "trace" guard
    (tr M / d >= 0.9) leaves L = I there. With p_i = 0 on the surface row the symmetric pressure
    term is -(1/rho) sum_j V_j (p_j - p_i) grad W_ij, so the corrected one gives -grad p / rho
    there to round-off; the plain one (the trace guard's) misses by the truncated moment."""
    s, pr, top, grad_p = _half_plane()
    eye = torch.eye(2, dtype=torch.float64)
    L_eig = kernel_gradient_correction(s, pr, "eigenvalue")[top]
    L_tr = kernel_gradient_correction(s, pr, "trace")[top]
    assert not torch.allclose(L_eig, eye.expand_as(L_eig)) and torch.equal(L_tr, eye.expand_as(L_tr))
    exact = float(-grad_p[1] / 1000.0)
    a_eig = PressureGradient()(s, pr, 0.0).dv_dt[top, 1]
    a_tr = PressureGradient(correction_guard="trace")(s, pr, 0.0).dv_dt[top, 1]
    assert float((a_eig / exact - 1).abs().max()) < 1e-9
    assert float((a_tr / exact - 1).abs().min()) > 0.3


def test_eigenvalue_guard_leaves_a_one_row_chain_uncorrected():
    """A single row of particles: M is singular across the row (lambda_min = 0), so L = I."""
    pos = lattice((0.0, 0.0), (12 * DX, DX), DX)
    s, pr = _water_at_rest(pos, torch.zeros(pos.shape[0], dtype=torch.float64), (-1.0, -1.0), (3.0, 1.0))
    L = kernel_gradient_correction(s, pr)
    assert torch.equal(L, torch.eye(2, dtype=torch.float64).expand_as(L))
