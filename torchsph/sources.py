"""Energy sources: deposition of internal energy by a beam (SI units: m, s, J/kg, Pa, K).

A Gaussian beam spot of width sigma (m) centred at x_c deposits the specific internal energy

    e(x) = e0 exp(-|x - x_c|^2 / (2 sigma^2))        (J/kg),

either instantaneously at t = 0 (``GaussianDeposition``: the initial field of e, zero velocity,
rho = rho0; with a Grueneisen-type EOS the initial pressure is p0(x) = Gamma rho0 e(x), the
stress-confined limit) or over a finite pulse of length tau (``BeamDeposition``: the rate term
de/dt = e0/tau exp(-|x - x_c|^2/(2 sigma^2)) for 0 <= t < tau, a term with the uniform signature).

The amplitude e0 is given either as a peak pressure (``e0_for_peak_pressure``: e0 with
p(rho0, e0) - p(rho0, 0) = p_peak) or as a peak temperature rise (``e0_for_temperature_rise``:
e0 = cv dT, cv the isochoric specific heat in J/(kg K)).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from .state import FLUID, ParticleState, Rates


def gaussian_profile(pos: torch.Tensor, centre, sigma: float) -> torch.Tensor:
    """exp(-|x - x_c|^2 / (2 sigma^2)) at positions pos (N, d) m: (N,)."""
    c = torch.as_tensor(centre, dtype=pos.dtype, device=pos.device)
    d2 = ((pos - c) ** 2).sum(-1)
    return torch.exp(-d2 / (2.0 * sigma * sigma))


def e0_for_peak_pressure(eos, p_peak: float) -> float:
    """Peak specific energy e0 (J/kg) whose deposition at rho = rho0 raises p by p_peak (Pa).

    Uses two EOS evaluations at rho0 (e = 0 and e = 1 J/kg): exact for an EOS linear in e (the
    polynomial EOS); for Polynomial it is e0 = p_peak / (C4 rho0)."""
    rho = torch.tensor([eos.rho0], dtype=torch.float64)
    p_0 = float(eos.pressure(rho, torch.zeros(1, dtype=torch.float64)))
    dp_de = float(eos.pressure(rho, torch.ones(1, dtype=torch.float64))) - p_0
    if not dp_de > 0:
        raise ValueError("the EOS pressure does not increase with internal energy (dp/de <= 0 at rho0): "
                         "a peak pressure cannot be converted into a deposited energy")
    return p_peak / dp_de


def e0_for_temperature_rise(cv: float, dT: float) -> float:
    """Peak specific energy e0 = cv dT (J/kg) for a peak temperature rise dT (K) at constant volume."""
    return cv * dT


@dataclass(frozen=True)
class GaussianDeposition:
    """Instantaneous Gaussian deposition: the initial specific internal energy field (J/kg)."""

    centre: tuple[float, ...]
    sigma: float  # m
    e0: float  # J/kg

    def energy(self, pos: torch.Tensor) -> torch.Tensor:
        return self.e0 * gaussian_profile(pos, self.centre, self.sigma)


@dataclass(frozen=True)
class BeamDeposition:
    """Finite beam pulse as a rate term (uniform term signature ``term(s, pr, t) -> Rates``):

        de_i/dt = e0/tau exp(-|x_i - x_c|^2 / (2 sigma^2))   for 0 <= t < tau,  else 0,

    t the stage time of the integrator (TVD-RK3 nodes t, t + dt, t + dt/2), x_i the current
    particle positions; fluid particles only. Integrated over the pulse it deposits e0 at the
    beam centre (up to O(dt) at the switch-off inside a step). Units: e0 J/kg, tau s, sigma m."""

    centre: tuple[float, ...]
    sigma: float
    e0: float
    tau: float

    def __call__(self, s: ParticleState, pr, t) -> Rates:
        t = torch.as_tensor(t, device=s.pos.device)
        on = ((t >= 0) & (t < self.tau)).to(s.rho.dtype)
        fluid = (s.ptype == FLUID).to(s.rho.dtype)
        de = (on * (self.e0 / self.tau)) * fluid * gaussian_profile(s.pos, self.centre, self.sigma)
        return Rates(None, None, de)
