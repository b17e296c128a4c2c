"""Under-resolved spray: a fluid particle whose kernel support is nearly empty holds the ambient state.

A splash breaks into single particles with 0-2 neighbours. Their density comes from the continuity
equation, which for two such particles that approach each other acts as a stiff spring: in the
H/dx = 50 dam break a pair meeting at 3.6 m/s went from rho = 1008 to 1078 kg/m^3 in 0.01 s, the
Tait pressure (gamma = 7, c0 = 50 m/s) reached 0.25 MPa and pushed the two apart again, with
momentum kept exactly and kinetic energy to 1.5 %. Such an elastic collision exchanges the normal
components of the velocities, so in a dilute spray a particle can reach sqrt(v1^2 + v2^2) from two
speeds v1, v2: one went 5.8 -> 9.4 -> 12.1 m/s (3.9 sqrt(g H)) in two collisions and flew out of
the tank. A lone particle also keeps the pressure of its last compression (1008 kg/m^3 is 20 kPa)
and releases it into the first particle it meets. A real droplet is at ambient pressure, and
two droplets that meet coalesce or splash; they do not bounce off a pressure spring that the
resolution does not have.

``AmbientSpray`` (a scene term, listed with the others in ``Scene.terms``): in every stage of
the integrator (on every execution path: the solver's step does it, around and inside the
interaction pass), a fluid particle i with

    m_i = tr(M_i) / d < min_moment,   M_i = sum_j V_j (-F_ij) r_ij (x) r_ij

(the kernel moment matrix of the kernel-gradient correction, torchsph.terms.kernel_gradient_correction,
over all neighbours, wall particles included; V_j = m_j / rho_j, F_ij = (1/r) dW/dr) gets
rho_i = rho_ambient, p_i = p(rho_ambient) and c_i = c(rho_ambient) from the scene's EOS, and
every fluid pair with such a particle gets an extra Monaghan viscosity of coefficient ``alpha``
(0.3; c_ij the mean of c_i on the spray side and 0 on a resolved one, so a spray-liquid pair
feels half of it, a liquid-liquid pair none). Pairs of spray particles then meet through
viscosity alone, which acts on approaching pairs only and takes their normal relative velocity
out within about a tenth of dx (Pi_ij ~ alpha c h v_ij.r_ij / r^2): no rebound and no overlap,
an inelastic, coalescing collision (two particles meeting at 4 m/s stop 0.96 dx apart). Without
the extra viscosity (``alpha = 0``) the dam break's own (alpha = 0.01) lets them pass through
each other, and the clumps that form explode when they rejoin the liquid (H/50: 12.4 m/s). A
droplet that comes back to the bulk or to a wall is resolved again before it touches them (their
particles fill its support) and starts from ambient pressure.

Evaluation (``Solver.step_on_list``), with no interaction pass of its own: the moments come out
of the interaction pass of the first stage of a step, which is at the step's start state (the
same neighbour loop: the fused kernel's flag MOMENT, ``support_moment`` of the pairs on the pair
path), and travel in the step loop's carry (``torchsph.state.Carry.moment``, reordered with the
particles at a list rebuild) to mark the spray of the next step. The marks of step n thus come
from the start state of step n - 1, one step old: a step moves a particle by under 0.15 h (the
acoustic CFL limit 0.75 h / (c + |v|) of the dam break, c0 = 50 m/s, |v| up to 12 m/s) against
a support of radius 2 h, so m_i changes little from one step to the next (under 0.05 over the
H/10 dam break's collapse, tests/test_spray.py) and a particle is marked or released at most
one step late. The first step of a run is marked by the moment of its own start state, from a
separate pass made once (``Solver.initial_carry``; also the step after a resume from a
checkpoint that holds no moment). The marks hold for every stage of the step: the reset to the ambient state is applied
before each stage's pass, and the extra viscosity is evaluated in each stage's pass at the stage
state (the sound speeds ``sound_speed_of_pairs`` of the reset state as an input of the pass:
the fused kernel's flag SPRAY_AV, an ArtificialViscosity sum on the pair path), as every other
term of the right-hand side is.

Values of m_i for Wendland C2 at h = 1.3 dx (2D): a full regular support 0.974, a plane free
surface 0.63 in its outer row, the right-angled corner of a free surface (the top corner of a
water column) 0.381, a straight one-row filament 0.275; one neighbour adds at most 0.114 (at
r = 1.04 dx). The default min_moment = 0.25 marks the particles with at most two neighbours'
worth of support (single droplets, pairs, a few particles strung out at the edge of each other's
support) and no particle of a resolved liquid. 0.35 (three neighbours) also marks the sparse
splash in front of the wall at the dam break's first impact, and (without the extra viscosity)
the P1 pressure of the impact window t* = 2.3-2.6 at H/40 fell from 0.045 to 0.003 rho g H
(docs/robustness.md). With the defaults a dilute periodic "spray gas" (16 particles at 3.9 m/s
in random directions, 8 % liquid) keeps its fastest particle at 3.9 m/s and loses 80 % of its
kinetic energy in 0.1 s; with elastic collisions the fastest reaches 6.1 m/s.
Particles that are not marked keep their fields bit for bit: a scene without spray runs as it
ran without the term.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from .state import FLUID, ParticleState, Rates

DEFAULT_MIN_MOMENT = 0.25  # tr(M_i)/d below which a particle is spray (at most ~2 neighbours)
DEFAULT_ALPHA = 0.3  # the extra artificial viscosity of the pairs with a spray particle


def support_moment(s: ParticleState, pr) -> torch.Tensor:
    """m_i = tr(M_i) / d = sum_j V_j (-F_ij) r_ij^2 / d (N,): the trace of the kernel moment
    matrix per dimension, 0 for an empty support, about 1 for a full one. It is also the SPH
    divergence of the position field over d, (div x)_i / d = -sum_j V_j (x_i - x_j).grad_i W_ij / d,
    the free-surface indicator of Lee et al. (2008, J. Comput. Phys. 227) and Marrone et al. (2010):
    d inside the liquid, about d/2 at a free surface. ``pr``: the stage's torchsph.terms.Pairs."""
    d = s.pos.shape[1]
    return pr.pair_sum(pr.gather(s.m / s.rho) * -pr.F * pr.r * pr.r) / d


def support_moment_on_list(s: ParticleState, nbrs, kernel, h: float, domain) -> torch.Tensor:
    """``support_moment`` straight from a neighbour list (N,): the same sum, without the rest of
    the pair geometry (no W_ij). Empty slots point at i itself, r = 0, and add nothing."""
    N, d = s.pos.shape
    rows = torch.arange(N, device=s.pos.device)[:, None]
    j = torch.where(nbrs.idx < N, nbrs.idx, rows)
    r_ij = domain.displacement(s.pos[:, None, :] - s.pos[j])
    r2 = (r_ij * r_ij).sum(-1)
    F = kernel.grad_factor(torch.sqrt(r2), h)  # zero beyond the support
    return ((s.m / s.rho)[j] * -F * r2).sum(1) / d


@dataclass(frozen=True)
class AmbientSpray:
    """Spray particles (``support_moment`` < ``min_moment``) at the ambient density ``rho_ambient``
    (kg/m^3) and the EOS's pressure and sound speed there, with an extra Monaghan viscosity
    ``alpha`` on the fluid pairs with a spray particle. ``Solver.step_on_list`` marks them
    (``marked``) once per step from the moment in the carry (the first stage's of the step before,
    see the module docstring), resets them (``reset``) before every right-hand-side evaluation of
    the step, and passes ``sound_speed_of_pairs`` to each evaluation (``Solver.rhs``), whose
    interaction pass adds the extra viscosity and, in the first stage, returns the moment: the
    fused kernel in its one pass (``torchsph.fused.FusedWCSPH.__call__``), the pair path from the
    stage's pairs. As a term its rates are zero (the solver adds the viscosity)."""

    rho_ambient: float
    min_moment: float = DEFAULT_MIN_MOMENT
    alpha: float = DEFAULT_ALPHA  # extra Monaghan alpha on the fluid pairs with a spray particle

    def __post_init__(self):
        if not self.rho_ambient > 0:
            raise ValueError(f"AmbientSpray.rho_ambient must be positive (kg/m^3), got {self.rho_ambient}")
        if not 0.0 < self.min_moment < 1.0:
            raise ValueError(f"AmbientSpray.min_moment must lie in (0, 1), got {self.min_moment}")
        if not 0.0 <= self.alpha <= 1.0:
            raise ValueError(f"AmbientSpray.alpha must lie in [0, 1], got {self.alpha}")

    def sound_speed_of_pairs(self, s: ParticleState, spray: torch.Tensor) -> torch.Tensor:
        """c_i where i is spray, 0 elsewhere (N,): in the Monaghan Pi_ij, whose c_ij is the mean of
        c_i and c_j, it gives the extra viscosity on the pairs with a spray particle only (c/2 on
        a spray-liquid pair, c on a spray-spray pair) and nothing on liquid-liquid pairs."""
        return torch.where(spray, s.cs, torch.zeros_like(s.cs))

    def marked(self, s: ParticleState, moment: torch.Tensor) -> torch.Tensor:
        """(N,) bool: the fluid particles that are spray, from their ``support_moment`` (N,)."""
        return (s.ptype == FLUID) & (moment < self.min_moment)

    def reset(self, s: ParticleState, spray: torch.Tensor, eos) -> ParticleState:
        """``s`` with rho, p and c of the particles of ``spray`` (N,) bool set to the ambient state of ``eos``."""
        rho_a = torch.full_like(s.rho, self.rho_ambient)
        e = s.e
        return s.replace(rho=torch.where(spray, rho_a, s.rho), p=torch.where(spray, eos.pressure(rho_a, e), s.p),
                         cs=torch.where(spray, eos.sound_speed(rho_a, e), s.cs))

    def __call__(self, s: ParticleState, pr, t) -> Rates:
        return Rates(None, None)


def ambient_spray(terms) -> AmbientSpray | None:
    """The AmbientSpray of a term list, or None (more than one raises)."""
    found = [t for t in terms if isinstance(t, AmbientSpray)]
    if len(found) > 1:
        raise ValueError("a scene declares AmbientSpray twice")
    return found[0] if found else None
