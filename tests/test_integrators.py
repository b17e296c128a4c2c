"""TVD-RK3: third order on a non-autonomous ODE (stage nodes t, t + dt, t + dt/2); Euler first order."""
import math

import pytest
import torch

from torchsph.integrators import make_integrator
from torchsph.state import ParticleState, Rates


def _state(y):
    one = torch.ones(1, dtype=torch.float64)
    return ParticleState(pos=torch.zeros(1, 1, dtype=torch.float64), vel=torch.zeros(1, 1, dtype=torch.float64),
                         rho=y * one, p=0 * one, cs=one, m=one, ptype=torch.zeros(1, dtype=torch.int8),
                         pid=torch.zeros(1, dtype=torch.int64))


def _solve(name, n):
    """dy/dt = cos(t) y + t^2 (time-dependent source), y(0) = 1, to t = 1."""
    step, _ = make_integrator(name)

    def rhs(s, t):
        return s, Rates(torch.cos(t) * s.rho + t**2, None)

    def advance(s, r, dt):
        return s.replace(rho=s.rho + dt * r.drho_dt)

    s = _state(1.0)
    dt = 1.0 / n
    t = torch.zeros((), dtype=torch.float64)
    for _ in range(n):
        s, _ = step(rhs, advance, s, t, torch.tensor(dt, dtype=torch.float64))
        t = t + dt
    return float(s.rho[0])


def _reference():
    from scipy.integrate import solve_ivp

    sol = solve_ivp(lambda t, y: math.cos(t) * y + t**2, (0, 1), [1.0], rtol=1e-13, atol=1e-13)
    return sol.y[0, -1]


@pytest.mark.parametrize("name,order", [("tvd_rk3", 3), ("euler", 1)])
def test_order_on_non_autonomous_ode(name, order):
    ref = _reference()
    e1 = abs(_solve(name, 20) - ref)
    e2 = abs(_solve(name, 40) - ref)
    observed = math.log2(e1 / e2)
    assert abs(observed - order) < 0.25, observed


def test_wrong_stage_nodes_would_fail():
    """Stage nodes t + dt/3, 2dt/3 (as some codes use) lose third order on this ODE: the test can fail."""
    def bad_rk3(rhs, advance, s0, t, dt):
        from torchsph.integrators import blend
        s0, r0 = rhs(s0, t)
        s1 = advance(s0, r0, dt)
        s1, r1 = rhs(s1, t + dt / 3)
        s2 = blend(s0, advance(s1, r1, dt), 0.75, 0.25)
        s2, r2 = rhs(s2, t + 2 * dt / 3)
        return blend(s0, advance(s2, r2, dt), 1 / 3, 2 / 3), r0

    import torchsph.integrators as I
    I.INTEGRATORS["bad"] = (bad_rk3, 3)
    try:
        ref = _reference()
        e1, e2 = abs(_solve("bad", 20) - ref), abs(_solve("bad", 40) - ref)
        assert math.log2(e1 / e2) < 2.5
    finally:
        del I.INTEGRATORS["bad"]


def test_unknown_integrator():
    with pytest.raises(ValueError, match="unknown integrator"):
        make_integrator("leapfrog9")


def test_blend_keeps_unchanged_fields_exactly_in_float32():
    """A stage that leaves a field alone (walls; a fluid at rest) must not move it: 1/3 x + 2/3 x
    rounds to x + 3e-5 for half of all float32 densities near 1000 kg/m^3 (a bias, not noise)."""
    from torchsph.integrators import blend

    g = torch.Generator().manual_seed(0)
    rho = 1000.0 + 5.0 * torch.rand(20000, generator=g)
    pos = torch.rand(20000, 2, generator=g) * 3.0
    s = ParticleState(pos=pos, vel=torch.zeros_like(pos), rho=rho, p=torch.zeros_like(rho),
                      cs=torch.ones_like(rho), m=torch.ones_like(rho), ptype=torch.zeros(20000, dtype=torch.int8),
                      pid=torch.arange(20000))
    naive = rho / 3.0 + rho * (2.0 / 3.0)
    assert float((naive != rho).float().mean()) > 0.3  # what the textbook form does
    for wa, wb in ((0.75, 0.25), (1.0 / 3.0, 2.0 / 3.0)):
        out = blend(s, s, wa, wb)
        assert torch.equal(out.rho, rho) and torch.equal(out.pos, pos)
    b = s.replace(rho=rho + 0.01)
    out = blend(s, b, 1.0 / 3.0, 2.0 / 3.0)
    assert torch.allclose(out.rho.double(), rho.double() + 2.0 / 3.0 * 0.01, atol=1.3e-4)  # one ulp of 1000
    with pytest.raises(ValueError):
        blend(s, b, 0.5, 0.6)


def test_stage_update_moves_fluid_only_and_applies_the_eos():
    """advance: s + dt L on fluid particles (a wall keeps its fields), then p and c from the EOS;
    apply_eos clamps the density to the EOS's floor first."""
    from torchsph.eos import Tait
    from torchsph.integrators import advance, apply_eos
    from torchsph.state import FLUID, SOLID_WALL

    f64 = dict(dtype=torch.float64)
    eos = Tait(rho0=1000.0, c0=10.0, rho_min=990.0)
    s = ParticleState(pos=torch.tensor([[0.0, 0.0], [1.0, 0.0]], **f64), vel=torch.tensor([[1.0, 2.0], [3.0, 4.0]], **f64),
                      rho=torch.full((2,), 1000.0, **f64), p=torch.zeros(2, **f64), cs=torch.full((2,), 10.0, **f64),
                      m=torch.ones(2, **f64), ptype=torch.tensor([FLUID, SOLID_WALL], dtype=torch.int8),
                      pid=torch.arange(2))
    r = Rates(drho_dt=torch.tensor([5.0, 5.0], **f64), dv_dt=torch.tensor([[0.0, -10.0], [1.0, 1.0]], **f64))
    dt = torch.tensor(0.1, **f64)
    n = advance(s, r, dt, eos)
    assert n.pos.tolist() == [[0.1, 0.2], [1.0, 0.0]] and n.vel.tolist() == [[1.0, 1.0], [3.0, 4.0]]
    assert n.rho.tolist() == [1000.5, 1000.0]
    torch.testing.assert_close(n.p, eos.pressure(n.rho))
    torch.testing.assert_close(n.cs, eos.sound_speed(n.rho))
    low = apply_eos(s.replace(rho=torch.tensor([900.0, 1001.0], **f64)), eos)
    assert low.rho.tolist() == [990.0, 1001.0] and float(low.p[0]) == pytest.approx(float(eos.pressure(low.rho)[0]))
