"""Physics terms: each a pure function of explicit state and neighbours that returns rates.

Every term has the signature ``term(s: ParticleState, pr: Pairs, t) -> Rates`` and does not
mutate its inputs. A pair sum  A_i = sum_j a_ij  is computed on the dense neighbour layout
(N, K): the receiving particle i is the row, so the scatter-add over pairs into i is a row
reduction ``a_ij.sum(1)`` (the same sum as ``index_add_`` over an edge list, without atomics;
empty slots carry zero kernel weight and contribute nothing).

Notation (i receiving, j sending): r_ij = x_i - x_j, v_ij = v_i - v_j, grad_i W_ij = F_ij r_ij
with F_ij = (1/r) dW/dr, V_j = m_j / rho_j. Units SI.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import torch

from .domain import Domain
from .neighbors import NeighborList
from .state import FLUID, ParticleState, Rates


@dataclass(frozen=True)
class Pairs:
    """Pair geometry of one stage, on the (N, K) neighbour layout.

    j (N, K) int64: neighbour index (i itself in empty slots, so gathers are always valid)
    r_ij (N, K, d) m; r (N, K) m; w (N, K) W_ij; F (N, K) (1/r) dW/dr, both zero in empty slots;
    h (m): smoothing length.
    """

    j: torch.Tensor
    r_ij: torch.Tensor
    r: torch.Tensor
    w: torch.Tensor
    F: torch.Tensor
    h: float
    _cache: dict = field(default_factory=dict, repr=False, compare=False)

    def gather(self, x: torch.Tensor) -> torch.Tensor:
        """x_j for every pair: (N,) -> (N, K), (N, d) -> (N, K, d). Each tensor is gathered once
        per stage, however many terms ask for it."""
        key = id(x)
        hit = self._cache.get(key)
        if hit is None or hit[0] is not x:
            hit = (x, x[self.j])
            self._cache[key] = hit
        return hit[1]

    def grad_w(self) -> torch.Tensor:
        """grad_i W_ij (N, K, d)."""
        return self.F[..., None] * self.r_ij

    def pair_sum(self, a_ij: torch.Tensor) -> torch.Tensor:
        """sum_j a_ij for every i: (N, K) -> (N,), (N, K, d) -> (N, d)."""
        return a_ij.sum(1)


def make_pairs(pos: torch.Tensor, nbrs: NeighborList, kernel, h: float, domain: Domain) -> Pairs:
    """Pair geometry from positions (sorted as the neighbour list) and a kernel."""
    N = pos.shape[0]
    mask = nbrs.idx < N
    rows = torch.arange(N, device=pos.device)[:, None]
    j = torch.where(mask, nbrs.idx, rows)
    r_ij = domain.displacement(pos[:, None, :] - pos[j])
    r = torch.sqrt((r_ij * r_ij).sum(-1))
    zero = torch.zeros((), dtype=pos.dtype, device=pos.device)
    w = torch.where(mask, kernel.w(r, h), zero)
    F = torch.where(mask, kernel.grad_factor(r, h), zero)
    return Pairs(j, r_ij, r, w, F, h)


def _zeros(s: ParticleState) -> tuple[torch.Tensor, torch.Tensor]:
    return torch.zeros_like(s.rho), torch.zeros_like(s.vel)


def _dot(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return (a * b).sum(-1)


@dataclass(frozen=True)
class Continuity:
    """Continuity equation (report eq. 4; Monaghan 1992):
    d rho_i/dt = sum_j m_j v_ij . grad_i W_ij."""

    def __call__(self, s: ParticleState, pr: Pairs, t) -> Rates:
        v_ij = s.vel[:, None, :] - pr.gather(s.vel)
        drho = pr.pair_sum(pr.gather(s.m) * pr.F * _dot(v_ij, pr.r_ij))
        return Rates(drho, None)


@dataclass(frozen=True)
class PressureGradient:
    """Momentum equation, symmetric pressure term (report eq. 5; Monaghan 1992):
    dv_i/dt = - sum_j m_j (p_i/rho_i^2 + p_j/rho_j^2) grad_i W_ij.
    Conserves linear momentum exactly (antisymmetric in i, j)."""

    def __call__(self, s: ParticleState, pr: Pairs, t) -> Rates:
        pi = s.p / s.rho**2
        coef = pr.gather(s.m) * (pi[:, None] + pr.gather(pi)) * pr.F
        return Rates(None, -pr.pair_sum(coef[..., None] * pr.r_ij))


def monaghan_pi(s: ParticleState, pr: Pairs, alpha: float, beta: float, eps: float = 0.01) -> torch.Tensor:
    """Monaghan (1992) artificial viscosity Pi_ij (N, K), units m^5/(kg s^2) (i.e. Pa m^3/kg^2 * kg):
    Pi_ij = (-alpha c_ij mu_ij + beta mu_ij^2) / rho_ij   for v_ij . r_ij < 0, else 0,
    mu_ij = h v_ij . r_ij / (r_ij^2 + eps h^2),  c_ij, rho_ij arithmetic means."""
    v_ij = s.vel[:, None, :] - pr.gather(s.vel)
    vr = _dot(v_ij, pr.r_ij)
    mu = pr.h * vr / (pr.r * pr.r + eps * pr.h * pr.h)
    mu = torch.clamp(mu, max=0.0)  # only approaching pairs
    c_ij = 0.5 * (s.cs[:, None] + pr.gather(s.cs))
    rho_ij = 0.5 * (s.rho[:, None] + pr.gather(s.rho))
    return (-alpha * c_ij * mu + beta * mu * mu) / rho_ij


@dataclass(frozen=True)
class ArtificialViscosity:
    """Monaghan artificial viscosity in the momentum equation:
    dv_i/dt = - sum_j m_j Pi_ij grad_i W_ij   (Pi_ij from ``monaghan_pi``).
    ``walls=False`` (default) applies it between fluid particles only, so that walls are free-slip
    (an inviscid fluid has no wall friction); ``walls=True`` also between fluid and wall."""

    alpha: float = 0.02
    beta: float = 0.0
    walls: bool = False

    def __call__(self, s: ParticleState, pr: Pairs, t) -> Rates:
        pi_ij = monaghan_pi(s, pr, self.alpha, self.beta)
        if not self.walls:
            pi_ij = torch.where(pr.gather(s.ptype) == FLUID, pi_ij, 0.0)
        coef = pr.gather(s.m) * pi_ij * pr.F
        return Rates(None, -pr.pair_sum(coef[..., None] * pr.r_ij))


@dataclass(frozen=True)
class DensityDiffusion:
    """Density diffusion ("damping on mass conservation"), Molteni & Colagrossi (2009), with the
    hydrostatic correction of Fourtakas et al. (2019) in its linearised form when gravity is given:
    d rho_i/dt += 2 delta h c0 sum_j (rho_j - rho_i - drho^H_ji) (-r_ij . grad_i W_ij)/(r_ij^2 + 0.01 h^2) V_j,
    drho^H_ji = rho0 g . (x_j - x_i) / c0^2 (hydrostatic density difference; zero without gravity).
    Fluid-fluid pairs only; conserves mass (antisymmetric for equal volumes)."""

    delta: float
    c0: float
    rho0: float
    gravity: tuple[float, ...] | None = None

    def __call__(self, s: ParticleState, pr: Pairs, t) -> Rates:
        rho_j = pr.gather(s.rho)
        drho = rho_j - s.rho[:, None]
        if self.gravity is not None:
            g = torch.tensor(self.gravity, dtype=s.pos.dtype, device=s.pos.device)
            drho = drho + self.rho0 * _dot(pr.r_ij, g) / self.c0**2
        fluid_pair = (s.ptype == FLUID)[:, None] & (pr.gather(s.ptype) == FLUID)
        r2 = pr.r * pr.r
        psi = torch.where(fluid_pair, drho * (-pr.F * r2) / (r2 + 0.01 * pr.h * pr.h), 0.0)
        rate = 2.0 * self.delta * pr.h * self.c0 * pr.pair_sum(psi * pr.gather(s.m) / rho_j)
        return Rates(rate, None)


@dataclass(frozen=True)
class Gravity:
    """Uniform body force: dv_i/dt += g (m/s^2)."""

    g: tuple[float, ...]

    def __call__(self, s: ParticleState, pr: Pairs, t) -> Rates:
        g = torch.tensor(self.g, dtype=s.vel.dtype, device=s.vel.device)
        return Rates(None, g.expand_as(s.vel))


@dataclass(frozen=True)
class InternalEnergy:
    """Internal-energy equation (report eq. 6) with artificial-viscosity heating:
    de_i/dt = 1/2 sum_j m_j (p_i/rho_i^2 + p_j/rho_j^2 + Pi_ij) v_ij . grad_i W_ij.
    With PressureGradient and ArtificialViscosity (same alpha, beta) it conserves
    kinetic + internal energy exactly in the semi-discrete sense."""

    alpha: float = 0.0
    beta: float = 0.0

    def __call__(self, s: ParticleState, pr: Pairs, t) -> Rates:
        pi = s.p / s.rho**2
        coef = pi[:, None] + pr.gather(pi)
        if self.alpha or self.beta:
            coef = coef + monaghan_pi(s, pr, self.alpha, self.beta)
        v_ij = s.vel[:, None, :] - pr.gather(s.vel)
        de = 0.5 * pr.pair_sum(pr.gather(s.m) * coef * pr.F * _dot(v_ij, pr.r_ij))
        return Rates(None, None, de)
