"""Particles that leave the domain, and batch members that fail: retired and frozen particles.

A fluid particle that crosses a side whose exit policy is "retire" (``Domain.exits``) is retired
at the end of the step in which it crossed, on the device with no host sync (``retire``):

  ptype <- RETIRED, vel <- 0, and along the side's axis the particle is parked PARK beyond the
  (batch's) domain box: x_a <- hi_a + PARK (or lo_a - PARK), PARK = the box's largest side plus
  two cutoffs. The other coordinates are kept.

A parked particle is no neighbour of any live one (the search is exact outside the grid: it sits
in a border cell, farther than the cutoff from everything that moves), and as a non-fluid particle
it is neither advanced nor counted in the time-step choice: it stops interacting and costs one
slot in a border cell. This is what DualSPHysics does with its excluded particles. More than
``max_retired_fraction`` of the fluid retired is a failure (TOO_MANY_RETIRED): spray is a few
particles, a leak is many.

A batch of B members (torchsph.dataset.batch) runs with ``Groups``: the health check (NaN,
density, a fluid particle past a "stop" side, too many retired) is reduced per member, and every
particle of a member that fails is frozen at the end of that step (``Groups.freeze``): it takes
back its values from the start of the step (finite), ptype <- FROZEN - flags (the failure's bits
of torchsph.errors), vel <- 0. A frozen member interacts with nothing (members never do) and
leaves the time-step choice; its batch mates go on from where they are.

On the host (``ExitRecord``), once per output frame: which particles retired at which frame and
through which side, and the position a retired particle is written at: the point where it crossed
the side (the side's coordinate on its axis, its own on the others), frozen there with zero
velocity from the frame of its retirement on. A trajectory file thus keeps N finite particles of
unchanged type in every frame (LagrangeBench's loader needs both) and records ``retired_frame``
beside them.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from .domain import Domain, side_names
from .errors import DENSITY, LOST, NAN, TOO_MANY_RETIRED
from .state import FLUID, FROZEN, RETIRED, ParticleState


def park_distance(domain: Domain, cutoff: float) -> float:
    """PARK (m): how far beyond the box a retired particle is parked."""
    return float(max(domain.length)) + 2.0 * float(cutoff)


def retire(s: ParticleState, lo: torch.Tensor, hi: torch.Tensor, retire_lo: torch.Tensor, retire_hi: torch.Tensor,
           park_lo: torch.Tensor, park_hi: torch.Tensor) -> ParticleState:
    """Fluid particles past a "retire" side retired and parked (module docstring). lo, hi: (d,) or
    (N, d) the box of each particle (its batch member's); retire_lo/hi (d,) bool; park_lo/hi (d,)
    the parking coordinates. No host sync."""
    fluid = (s.ptype == FLUID)[:, None]
    below = (s.pos < lo) & retire_lo & fluid
    above = (s.pos > hi) & retire_hi & fluid
    out = (below | above).any(1)
    pos = torch.where(below, park_lo, torch.where(above, park_hi, s.pos))
    return s.replace(pos=pos, vel=torch.where(out[:, None], torch.zeros_like(s.vel), s.vel),
                     ptype=torch.where(out, torch.full_like(s.ptype, RETIRED), s.ptype))


def failure_code(s: ParticleState, rho0: float, density_bounds, lo, hi, stop_lo, stop_hi) -> torch.Tensor:
    """(N,) int64: the failure bits of each particle: NAN (any non-finite field), DENSITY (fluid
    rho/rho0 outside ``density_bounds``), LOST (fluid past a "stop" side of its box)."""
    fluid = s.ptype == FLUID
    finite = torch.isfinite(s.pos).all(1) & torch.isfinite(s.vel).all(1) & torch.isfinite(s.rho) & torch.isfinite(s.p)
    rr = s.rho / rho0
    dens = fluid & ((rr < density_bounds[0]) | (rr > density_bounds[1]))
    lost = (((s.pos < lo) & stop_lo) | ((s.pos > hi) & stop_hi)).any(1) & fluid
    z = torch.zeros((), dtype=torch.int64, device=s.pos.device)
    return torch.where(~finite, NAN, z) | torch.where(dens, DENSITY, z) | torch.where(lost, LOST, z)


@dataclass
class Groups:
    """The members of a batch on the device: ``of_pid`` (N,) int64 member of each particle by its
    original index, ``lo``/``hi`` (B, d) each member's box, ``n_fluid`` (B,) its fluid count."""

    of_pid: torch.Tensor
    lo: torch.Tensor
    hi: torch.Tensor
    n_fluid: torch.Tensor
    size: int = 0  # > 0: every member holds ``size`` particles, member k the pids [k size, (k + 1) size)

    @property
    def B(self) -> int:
        return int(self.lo.shape[0])

    @staticmethod
    def make(member_of: np.ndarray, boxes, ptype: np.ndarray, device, dtype) -> "Groups":
        """From the member index of each particle (original order) and the members' (lo, hi) boxes."""
        B = len(boxes)
        of = torch.as_tensor(np.asarray(member_of), dtype=torch.int64)
        nf = torch.bincount(of[torch.as_tensor(np.asarray(ptype) == FLUID)], minlength=B)
        lo = torch.tensor(np.array([b[0] for b in boxes], dtype=np.float64))
        hi = torch.tensor(np.array([b[1] for b in boxes], dtype=np.float64))
        counts = torch.bincount(of, minlength=B)
        contiguous = bool((of[1:] >= of[:-1]).all()) and bool((counts == counts[0]).all())
        return Groups(of.to(device), lo.to(device=device, dtype=dtype), hi.to(device=device, dtype=dtype),
                      nf.to(device), int(counts[0]) if contiguous else 0)

    def member(self, s: ParticleState) -> torch.Tensor:
        return self.of_pid[s.pid]

    def freeze(self, s_in: ParticleState, s_new: ParticleState, code: torch.Tensor, max_retired_fraction: float):
        """s_new with every particle of a member that failed in this step frozen (module docstring).
        ``code``: the per-particle failure bits of s_new (``failure_code``)."""
        g = self.member(s_new)
        B = self.lo.shape[0]
        bits = torch.stack([(code & b) != 0 for b in (NAN, DENSITY, LOST)], 1).to(torch.int32)
        bits = torch.cat([bits, (s_new.ptype == RETIRED).to(torch.int32)[:, None]], 1)
        if self.size:  # members of equal size, contiguous by pid: a permutation, then plain row sums
            per = torch.empty_like(bits).index_copy_(0, s_new.pid, bits).view(B, self.size, 4).sum(1)
        else:  # any layout: atomic adds into (B, 4), slower where many particles share a member
            per = torch.zeros((B, 4), dtype=torch.int32, device=code.device).index_add_(0, g, bits)
        z = torch.zeros((), dtype=torch.int64, device=code.device)
        gcode = (torch.where(per[:, 0] > 0, NAN, z) | torch.where(per[:, 1] > 0, DENSITY, z)
                 | torch.where(per[:, 2] > 0, LOST, z)
                 | torch.where(per[:, 3] > max_retired_fraction * self.n_fluid, TOO_MANY_RETIRED, z))
        pc = gcode[g]
        fr = pc != 0
        f1 = fr[:, None]

        def keep(new, old):
            return None if new is None else torch.where(f1 if new.ndim == 2 else fr, old, new)

        return s_new.replace(pos=keep(s_new.pos, s_in.pos), vel=torch.where(f1, torch.zeros_like(s_new.vel), s_new.vel),
                             rho=keep(s_new.rho, s_in.rho), p=keep(s_new.p, s_in.p), cs=keep(s_new.cs, s_in.cs),
                             e=keep(s_new.e, s_in.e),
                             ptype=torch.where(fr, (FROZEN - pc).to(s_new.ptype.dtype), s_new.ptype))


def frozen_flags(ptype: np.ndarray) -> int:
    """The failure bits of a frozen member from its particles' types (0: not frozen)."""
    fz = ptype[ptype <= FROZEN - 1]
    return int(FROZEN - fz.max()) if fz.size else 0


@dataclass
class ExitRecord:
    """Host-side record of one system's retired particles (original order), updated per frame.

    ``frame`` (N,) int: the frame at which each particle was first seen retired (-1: never);
    ``side`` (N,) int: the index into ``side_names(dim)`` it left through (-1: never);
    ``pos`` (N, d): the crossing point written for it (module docstring). ``lo``/``hi``: (d,) or
    (N, d) each particle's box; ``edge_lo``/``edge_hi`` (d,): the parking thresholds (the box of
    the whole system widened by PARK / 2: a coordinate beyond one is a parked axis)."""

    lo: np.ndarray
    hi: np.ndarray
    edge_lo: np.ndarray
    edge_hi: np.ndarray
    frame: np.ndarray
    side: np.ndarray
    pos: np.ndarray
    first_time: float | None = None

    @staticmethod
    def for_system(n: int, lo, hi, system: Domain, park: float) -> "ExitRecord":
        dim = system.dim
        return ExitRecord(np.asarray(lo, float), np.asarray(hi, float), np.asarray(system.lo) - 0.5 * park,
                          np.asarray(system.hi) + 0.5 * park, np.full(n, -1), np.full(n, -1), np.zeros((n, dim)))

    def newly_retired(self, ptype: np.ndarray) -> np.ndarray:
        """(N,) bool: the particles retired in ``ptype`` that are not recorded yet."""
        return (ptype == RETIRED) & (self.frame < 0)

    def record(self, k: int, t: float, new: np.ndarray, pos_new: np.ndarray) -> None:
        """Record the particles ``new`` (N,) bool, first seen retired at frame ``k`` (time t, s),
        from their (parked) positions ``pos_new`` (n_new, d)."""
        if not new.any():
            return
        lo = np.broadcast_to(self.lo, (len(new), self.lo.shape[-1]))[new]
        hi = np.broadcast_to(self.hi, (len(new), self.hi.shape[-1]))[new]
        p = np.asarray(pos_new, float)
        below, above = p < self.edge_lo, p > self.edge_hi
        axis = np.argmax(below | above, axis=1)
        self.side[new] = 2 * axis + above[np.arange(len(p)), axis]
        self.pos[new] = np.where(below, lo, np.where(above, hi, p))
        self.frame[new] = k
        if self.first_time is None:
            self.first_time = float(t)

    def update(self, k: int, t: float, pos: np.ndarray, ptype: np.ndarray) -> np.ndarray:
        """Record the particles retired by frame ``k`` (time t, s); returns ``pos`` with every
        retired particle at its crossing point (a copy where any is retired)."""
        new = self.newly_retired(ptype)
        self.record(k, t, new, pos[new])
        done = self.frame >= 0
        if not done.any():
            return pos
        out = pos.copy()
        out[done] = self.pos[done]
        return out

    def apply(self, pos: np.ndarray, vel: np.ndarray, rows=slice(None), first: int = 0) -> None:
        """Frames (T, n, d) of the particles ``rows`` (an index of this record), frames ``first`` ..
        ``first`` + T - 1, patched in place: from its retirement frame on a retired particle sits at
        its crossing point, at rest."""
        frame, where = self.frame[rows], self.pos[rows]
        for j in np.nonzero(frame >= 0)[0]:
            k = max(int(frame[j]) - first, 0)
            pos[k:, j] = where[j]
            vel[k:, j] = 0.0

    @property
    def count(self) -> int:
        return int((self.frame >= 0).sum())

    def summary(self, dim: int) -> dict:
        """{"count", "first_time", "first_frame", "sides": {side name: count}}."""
        names = side_names(dim)
        sides = {names[i]: int((self.side == i).sum()) for i in range(len(names)) if (self.side == i).any()}
        first = int(self.frame[self.frame >= 0].min()) if self.count else None
        return {"count": self.count, "first_time": self.first_time, "first_frame": first, "sides": sides}

    def describe(self, dim: int) -> str:
        """One line: how many retired, the first one's time, through which sides."""
        s = self.summary(dim)
        if not s["count"]:
            return "no particle retired"
        sides = ", ".join(f"{v} through {k}" for k, v in s["sides"].items())
        return f"{s['count']} particle(s) retired ({sides}), the first by t = {s['first_time']:.4g} s"
