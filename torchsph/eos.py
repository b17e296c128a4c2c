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
    c = c0 (rho/rho0)^((gamma-1)/2)."""

    rho0: float
    c0: float
    gamma: float = 7.0
    p_background: float = 0.0

    @property
    def B(self) -> float:
        return self.rho0 * self.c0**2 / self.gamma

    uses_energy = False

    def pressure(self, rho: torch.Tensor, e: torch.Tensor | None = None) -> torch.Tensor:
        return self.B * ((rho / self.rho0) ** self.gamma - 1.0) + self.p_background

    def sound_speed(self, rho: torch.Tensor, e: torch.Tensor | None = None) -> torch.Tensor:
        return self.c0 * (rho / self.rho0) ** (0.5 * (self.gamma - 1.0))

    def density(self, p: torch.Tensor) -> torch.Tensor:
        """Inverse: rho = rho0 (1 + (p - p_b)/B)^(1/gamma), the argument floored at a small positive value."""
        return self.rho0 * ((p - self.p_background) / self.B + 1.0).clamp(min=1e-3) ** (1.0 / self.gamma)
