"""Equations of state p = f(rho, e) (SI: rho kg/m^3, e J/kg, p Pa, sound speed m/s).

Each EOS is a frozen dataclass with ``pressure(rho, e)``, ``sound_speed(rho, e)`` and, where the
walls need it, ``density(p)`` (the inverse at the reference energy). Coefficients come from the
material config, never from code.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class Tait:
    """Tait (Cole) equation for weakly-compressible liquids (Monaghan 1994; Batchelor 1967):
    p = B ((rho/rho0)^gamma - 1) + p_background,  B = rho0 c0^2 / gamma;
    c = c0 (rho/rho0)^((gamma-1)/2).
    Tension cut-off (optional): with ``p_min`` set, p = max(p, p_min) (Pa), e.g. p_min = 0 for a
    liquid that cannot hold tension at a free surface; off (None) by default. Density floor
    (optional): with ``rho_min`` set (kg/m^3) the solver clamps the evolved density to it after
    every stage (Solver.apply_eos), so that separating spray particles, which feel no pressure
    under the cut-off, cannot expand without bound; off (None) by default."""

    rho0: float
    c0: float
    gamma: float = 7.0
    p_background: float = 0.0
    p_min: float | None = None
    rho_min: float | None = None

    @property
    def B(self) -> float:
        return self.rho0 * self.c0**2 / self.gamma

    uses_energy = False

    def pressure(self, rho: torch.Tensor, e: torch.Tensor | None = None) -> torch.Tensor:
        p = self.B * ((rho / self.rho0) ** self.gamma - 1.0) + self.p_background
        return p if self.p_min is None else p.clamp(min=self.p_min)

    def sound_speed(self, rho: torch.Tensor, e: torch.Tensor | None = None) -> torch.Tensor:
        return self.c0 * (rho / self.rho0) ** (0.5 * (self.gamma - 1.0))

    def density(self, p: torch.Tensor) -> torch.Tensor:
        """Inverse: rho = rho0 (1 + (p - p_b)/B)^(1/gamma), the argument floored at a small positive value."""
        return self.rho0 * ((p - self.p_background) / self.B + 1.0).clamp(min=1e-3) ** (1.0 / self.gamma)


@dataclass(frozen=True)
class Polynomial:
    """Linear-polynomial EOS of hydrocodes (LS-DYNA *EOS_LINEAR_POLYNOMIAL form), SI units:

        p = C0 + C1 mu + C2 mu^2 + C3 mu^3 + (C4 + C5 mu + C6 mu^2) E,
        mu = rho/rho0 - 1,   E = rho0 e  (internal energy per reference volume, J/m^3),

    e the specific internal energy (J/kg). C0..C3 in Pa, C4..C6 dimensionless (Grueneisen-like).
    For a liquid in the acoustic regime C1 = K_s = rho0 c0^2, C4 = C5 = Gamma (Grueneisen
    parameter), the others 0: then p = K_s mu + Gamma rho e to first order.

    Sound speed, c^2 = (dp/drho)_s. With de = (p/rho^2) drho at constant entropy,
        c^2 = (dp/drho)_e + (p/rho^2) (dp/de)_rho
            = [C1 + 2 C2 mu + 3 C3 mu^2 + (C5 + 2 C6 mu) E] / rho0
              + p rho0 (C4 + C5 mu + C6 mu^2) / rho^2,
    (the second term carries rho0 because dE = rho0 de). c^2 is floored at
    (c_floor_fraction)^2 C1/rho0 so that c stays real and positive in tension.

    Cavitation cut-off (optional): with ``p_min`` set, p = max(p, p_min) (Pa); off (None) by
    default. The sound speed is then still evaluated from the unclipped polynomial.
    """

    rho0: float
    C0: float = 0.0
    C1: float = 0.0
    C2: float = 0.0
    C3: float = 0.0
    C4: float = 0.0
    C5: float = 0.0
    C6: float = 0.0
    p_min: float | None = None
    c_floor_fraction: float = 0.01

    uses_energy = True

    @property
    def c0(self) -> float:
        """Reference sound speed sqrt(C1/rho0) (m/s), at mu = 0, E = 0."""
        return (max(self.C1, 0.0) / self.rho0) ** 0.5

    def _raw_pressure(self, rho: torch.Tensor, e: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        mu = rho / self.rho0 - 1.0
        p = self.C0 + mu * (self.C1 + mu * (self.C2 + mu * self.C3))
        if e is not None:
            p = p + (self.C4 + mu * (self.C5 + mu * self.C6)) * (self.rho0 * e)
        return p, mu

    def pressure(self, rho: torch.Tensor, e: torch.Tensor | None = None) -> torch.Tensor:
        p, _ = self._raw_pressure(rho, e)
        if self.p_min is not None:
            p = p.clamp(min=self.p_min)
        return p

    def sound_speed(self, rho: torch.Tensor, e: torch.Tensor | None = None) -> torch.Tensor:
        p, mu = self._raw_pressure(rho, e)
        dp_drho = self.C1 + mu * (2.0 * self.C2 + 3.0 * self.C3 * mu)
        if e is not None:
            E = self.rho0 * e
            dp_drho = dp_drho + (self.C5 + 2.0 * self.C6 * mu) * E
            c2 = dp_drho / self.rho0 + p * self.rho0 * (self.C4 + mu * (self.C5 + mu * self.C6)) / (rho * rho)
        else:
            c2 = dp_drho / self.rho0
        floor = self.c_floor_fraction**2 * abs(self.C1) / self.rho0 + 1e-30
        return torch.sqrt(c2.clamp(min=floor))

    def density(self, p: torch.Tensor) -> torch.Tensor:
        """Inverse at e = 0: rho with C0 + C1 mu + C2 mu^2 + C3 mu^3 = p (Newton, from the linear guess)."""
        mu = (p - self.C0) / self.C1
        for _ in range(8):
            f = self.C0 + mu * (self.C1 + mu * (self.C2 + mu * self.C3)) - p
            mu = mu - f / (self.C1 + mu * (2.0 * self.C2 + 3.0 * self.C3 * mu))
        return self.rho0 * (1.0 + mu)


@dataclass(frozen=True)
class IdealGas:
    """Ideal gas (calorically perfect): p = (gamma - 1) rho e,  c = sqrt(gamma p / rho)
    = sqrt(gamma (gamma - 1) e) (e J/kg specific internal energy, floored at 0 in c).
    ``density(p)`` inverts at the reference energy ``e_ref`` (J/kg) when one is given."""

    gamma: float = 1.4
    e_ref: float | None = None

    uses_energy = True

    def pressure(self, rho: torch.Tensor, e: torch.Tensor | None = None) -> torch.Tensor:
        if e is None:
            raise ValueError("IdealGas needs the internal energy e (the scene must carry an energy field)")
        return (self.gamma - 1.0) * rho * e

    def sound_speed(self, rho: torch.Tensor, e: torch.Tensor | None = None) -> torch.Tensor:
        if e is None:
            raise ValueError("IdealGas needs the internal energy e (the scene must carry an energy field)")
        return torch.sqrt(self.gamma * (self.gamma - 1.0) * e.clamp(min=0.0))

    def density(self, p: torch.Tensor) -> torch.Tensor:
        if self.e_ref is None:
            raise ValueError("IdealGas.density needs e_ref")
        return p / ((self.gamma - 1.0) * self.e_ref)
