"""Smoothing kernels W(r, h) with compact support, normalised in 1, 2 and 3 dimensions.

Contract: a kernel is a frozen object with
  ``w(r, h)``           W(r, h)                                   [1/m^dim]
  ``dw_dr(r, h)``       dW/dr                                     [1/m^(dim+1)]
  ``grad_factor(r, h)`` (1/r) dW/dr, finite at r -> 0, so that
                        grad_i W_ij = grad_factor(r_ij) * r_ij     [1/m^(dim+2)]
  ``support``           support radius in units of h (2 for the cubic spline and Wendland C2,
                        3 for the quintic spline);
  ``name``              its name in ``KERNELS`` (``solver.kernel``).
All functions take tensors ``r >= 0`` of any shape and a float ``h``; they are pure torch
elementwise code (fusable by torch.compile) and vanish for r >= support * h.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

import torch

SUPPORT = 2.0  # support radius in units of h of the cubic spline and Wendland C2
# Distances within TAIL * h of the support edge count as outside: the kernel there is below
# 1e-18 of its peak, and keeping it would create subnormal floats, which cost ~100x per operation
# on x86 CPUs (torch.set_flush_denormal covers only the calling thread, not torch's workers).
TAIL = 1e-6


def _edge(x: torch.Tensor) -> torch.Tensor:
    """max(x, 0), with values below TAIL set to 0."""
    return torch.where(x > TAIL, x, torch.zeros_like(x))


@dataclass(frozen=True)
class CubicSpline:
    """M4 cubic B-spline (Monaghan & Lattanzio 1985), q = r/h:

    W = sigma_d / h^d * { 1 - 3/2 q^2 + 3/4 q^3   (0 <= q < 1)
                        { 1/4 (2 - q)^3           (1 <= q < 2)
                        { 0                       (q >= 2)
    sigma_1 = 2/3, sigma_2 = 10/(7 pi), sigma_3 = 1/pi.
    """

    name: ClassVar[str] = "cubic_spline"
    dim: int
    support: float = SUPPORT

    @property
    def sigma(self) -> float:
        return {1: 2.0 / 3.0, 2: 10.0 / (7.0 * math.pi), 3: 1.0 / math.pi}[self.dim]

    def w(self, r: torch.Tensor, h: float) -> torch.Tensor:
        q = r / h
        a = _edge(2.0 - q)
        b = _edge(1.0 - q)
        # 1/4 (2-q)^3 - (1-q)^3 reproduces the inner branch for q < 1
        return (self.sigma / h**self.dim) * (0.25 * a**3 - b**3)

    def dw_dr(self, r: torch.Tensor, h: float) -> torch.Tensor:
        q = r / h
        a = _edge(2.0 - q)
        b = _edge(1.0 - q)
        return (self.sigma / h ** (self.dim + 1)) * (-0.75 * a**2 + 3.0 * b**2)

    def grad_factor(self, r: torch.Tensor, h: float) -> torch.Tensor:
        q = r / h
        # f'(q)/q: -3 + 9/4 q on [0,1); -3/4 (2-q)^2 / q on [1,2)
        inner = -3.0 + 2.25 * q
        outer = -0.75 * _edge(2.0 - q) ** 2 / q.clamp(min=1.0)
        return (self.sigma / h ** (self.dim + 2)) * torch.where(q < 1.0, inner, outer)


@dataclass(frozen=True)
class WendlandC2:
    """Wendland C2 kernel (Wendland 1995; Dehnen & Aly 2012 normalisation), q = r/h, support 2h:

    d = 2, 3:  W = alpha_d / h^d (1 - q/2)^4 (2 q + 1),     alpha_2 = 7/(4 pi), alpha_3 = 21/(16 pi)
    d = 1:     W = alpha_1 / h   (1 - q/2)^3 (3/2 q + 1),   alpha_1 = 5/8
    """

    name: ClassVar[str] = "wendland_c2"
    dim: int
    support: float = SUPPORT

    @property
    def alpha(self) -> float:
        return {1: 5.0 / 8.0, 2: 7.0 / (4.0 * math.pi), 3: 21.0 / (16.0 * math.pi)}[self.dim]

    def w(self, r: torch.Tensor, h: float) -> torch.Tensor:
        q = r / h
        t = _edge(1.0 - 0.5 * q)
        if self.dim == 1:
            return (self.alpha / h) * t**3 * (1.5 * q + 1.0)
        return (self.alpha / h**self.dim) * t**4 * (2.0 * q + 1.0)

    def dw_dr(self, r: torch.Tensor, h: float) -> torch.Tensor:
        return self.grad_factor(r, h) * r

    def grad_factor(self, r: torch.Tensor, h: float) -> torch.Tensor:
        q = r / h
        t = _edge(1.0 - 0.5 * q)
        if self.dim == 1:
            return (self.alpha / h**3) * (-3.0) * t**2  # f'(q)/q = -3 (1-q/2)^2
        return (self.alpha / h ** (self.dim + 2)) * (-5.0) * t**3  # f'(q)/q = -5 (1-q/2)^3


@dataclass(frozen=True)
class QuinticSpline:
    """M6 quintic B-spline (Schoenberg 1946; Morris, Fox & Zhu 1997), q = r/h, support 3h:

    W = sigma_d / h^d * [ (3 - q)_+^5 - 6 (2 - q)_+^5 + 15 (1 - q)_+^5 ]
    sigma_1 = 1/120, sigma_2 = 7/(478 pi), sigma_3 = 1/(120 pi).
    Its usual smoothing length is h = dx (support 3 dx, about 28 neighbours in 2D).
    """

    name: ClassVar[str] = "quintic_spline"
    dim: int
    support: float = 3.0

    @property
    def sigma(self) -> float:
        return {1: 1.0 / 120.0, 2: 7.0 / (478.0 * math.pi), 3: 1.0 / (120.0 * math.pi)}[self.dim]

    def w(self, r: torch.Tensor, h: float) -> torch.Tensor:
        q = r / h
        a, b, c = _edge(3.0 - q), _edge(2.0 - q), _edge(1.0 - q)
        return (self.sigma / h**self.dim) * (a**5 - 6.0 * b**5 + 15.0 * c**5)

    def dw_dr(self, r: torch.Tensor, h: float) -> torch.Tensor:
        q = r / h
        a, b, c = _edge(3.0 - q), _edge(2.0 - q), _edge(1.0 - q)
        return (self.sigma / h ** (self.dim + 1)) * (-5.0 * a**4 + 30.0 * b**4 - 75.0 * c**4)

    def grad_factor(self, r: torch.Tensor, h: float) -> torch.Tensor:
        q = r / h
        # f'(q)/q: -50 q^3 + 120 q^2 - 120 on [0, 1) (expanded, exact at q -> 0);
        # (-5 (3-q)^4 + 30 (2-q)^4) / q on [1, 3)
        inner = (-50.0 * q + 120.0) * q * q - 120.0
        outer = (-5.0 * _edge(3.0 - q) ** 4 + 30.0 * _edge(2.0 - q) ** 4) / q.clamp(min=1.0)
        return (self.sigma / h ** (self.dim + 2)) * torch.where(q < 1.0, inner, outer)


KERNELS = {"cubic_spline": CubicSpline, "wendland_c2": WendlandC2, "quintic_spline": QuinticSpline}


def make_kernel(name: str, dim: int):
    """Kernel by name ('cubic_spline', 'wendland_c2' or 'quintic_spline') for dimension ``dim``."""
    if name not in KERNELS:
        raise ValueError(f"unknown kernel {name!r}; choose one of {sorted(KERNELS)}")
    if dim not in (1, 2, 3):
        raise ValueError(f"dimension must be 1, 2 or 3, got {dim}")
    return KERNELS[name](dim)
