"""Time integrators over the evolved fields (pos, vel, rho, e); the stage schedule lives here,
the per-particle formulas in ``terms``.

An integrator is ``step(rhs, advance, s, t, dt, eos) -> (s, rates of the first stage)`` where
  rhs(s, t) -> (s_with_boundary, Rates)   the right-hand side L(u, t) at stage time t,
  advance(s, rates, dt) -> s + dt L        (fluid particles only, EOS evaluated after),
  eos(s) -> s                              p and c from rho (and e), applied after every blend,
so that every stage (and the step's result) has a pressure consistent with its density.

tvd_rk3: third-order TVD Runge-Kutta of Shu & Osher (1988):
  u1 = u0 + dt L(u0, t)
  u2 = 3/4 u0 + 1/4 (u1 + dt L(u1, t + dt))
  u3 = 1/3 u0 + 2/3 (u2 + dt L(u2, t + dt/2))
Stage nodes are t, t + dt and t + dt/2 (not t + dt/3, 2dt/3): what matters for time-dependent
sources such as a beam pulse; the test suite checks third order on a non-autonomous ODE.
euler: forward Euler, u1 = u0 + dt L(u0, t) (first order, for convergence studies).

``advance`` and ``apply_eos`` are the stage update and the EOS closure that the solver passes
to an integrator (bound to the scene's equation of state).
"""
from __future__ import annotations

from .state import EVOLVED, FLUID, ParticleState


def advance(s: ParticleState, r, dt, eos) -> ParticleState:
    """s + dt * L(s) on the evolved fields of fluid particles (walls keep theirs), then the EOS:
    pos += dt vel, vel += dt dv_dt, rho += dt drho_dt, e += dt de_dt; p = eos.pressure(rho, e),
    cs = eos.sound_speed(rho, e). ``r``: the Rates of s; ``dt`` a device scalar (s)."""
    fluid = (s.ptype == FLUID).to(s.rho.dtype)
    dtf = dt.to(s.rho.dtype) * fluid
    ch = {"pos": s.pos + dtf[:, None] * s.vel}
    ch["vel"] = s.vel + dtf[:, None] * r.dv_dt if r.dv_dt is not None else s.vel
    ch["rho"] = s.rho + dtf * r.drho_dt if r.drho_dt is not None else s.rho
    e = s.e
    if e is not None and r.de_dt is not None:
        e = e + dtf * r.de_dt
    ch["e"] = e
    ch["p"] = eos.pressure(ch["rho"], e)
    ch["cs"] = eos.sound_speed(ch["rho"], e)
    return s.replace(**ch)


def apply_eos(s: ParticleState, eos) -> ParticleState:
    """p and c from rho (and e): the EOS after an integrator's blend of stages (the density
    clamped first to the EOS's ``rho_min`` where it has one)."""
    rho_min = getattr(eos, "rho_min", None)
    if rho_min is not None:
        s = s.replace(rho=s.rho.clamp(min=rho_min))
    return s.replace(p=eos.pressure(s.rho, s.e), cs=eos.sound_speed(s.rho, s.e))


def blend(a: ParticleState, b: ParticleState, wa: float, wb: float) -> ParticleState:
    """wa * a + wb * b (wa + wb = 1) on the evolved fields; other fields taken from b.

    Evaluated as a + wb * (b - a): where b = a (wall particles, fields a stage leaves alone) the
    result is a exactly, and elsewhere only the small increment is rounded. The textbook form
    rounds both products of the large values: in float32, 1/3 rho + 2/3 rho != rho for half of
    all densities near 1000 kg/m^3, by +3e-5 kg/m^3 on average (biased, not random), and a long
    run drifted: the hydrostatic tank at H/40 in float32 to t* = 100 (127,000 steps) had a median
    probe error of 1.9 % (max 4.8 %, growing) with the textbook form and has 1.1 % (max 1.9 %)
    with this one, as in float64 (1.1 %, max 2.4 %)."""
    if abs(wa + wb - 1.0) > 1e-12:
        raise ValueError(f"blend weights must sum to 1, got {wa} + {wb}")
    ch = {}
    for name in EVOLVED:
        x, y = getattr(a, name), getattr(b, name)
        if x is not None:
            ch[name] = x + wb * (y - x)
    return b.replace(**ch)


def _identity(s):
    return s


def tvd_rk3(rhs, advance, s0: ParticleState, t, dt, eos=_identity):
    s0, r0 = rhs(s0, t)
    s1 = advance(s0, r0, dt)
    s1, r1 = rhs(s1, t + dt)
    s2 = eos(blend(s0, advance(s1, r1, dt), 0.75, 0.25))
    s2, r2 = rhs(s2, t + 0.5 * dt)
    s3 = eos(blend(s0, advance(s2, r2, dt), 1.0 / 3.0, 2.0 / 3.0))
    return s3, r0


def euler(rhs, advance, s0: ParticleState, t, dt, eos=_identity):
    s0, r0 = rhs(s0, t)
    return advance(s0, r0, dt), r0


INTEGRATORS = {"tvd_rk3": (tvd_rk3, 3), "euler": (euler, 1)}


def make_integrator(name: str):
    """(step function, number of right-hand-side evaluations per step)."""
    if name not in INTEGRATORS:
        raise ValueError(f"unknown integrator {name!r}; choose one of {sorted(INTEGRATORS)}")
    return INTEGRATORS[name]
