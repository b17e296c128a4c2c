"""Particle state and rates: plain dataclasses of tensors (SI units).

ParticleState fields (N particles, dim d):
  pos (N, d) m, vel (N, d) m/s, rho (N,) kg/m^3, p (N,) Pa, cs (N,) m/s sound speed,
  m (N,) kg, e (N,) J/kg specific internal energy or None when the scene has no energy equation,
  ptype (N,) int8 (FLUID 0, SOLID_WALL 1, LagrangeBench numbering), pid (N,) int64 original index.
  Two solver-side types never written to a dataset: RETIRED (a fluid particle that left through a
  side whose exit policy is "retire": parked outside the domain, it interacts with nothing) and
  FROZEN - flags (every particle of a batch member that failed, with the failure's flag bits
  0 < flags < 64 of torchsph.errors; torchsph.outflow).
Rates: drho_dt (N,), dv_dt (N, d), de_dt (N,) or None.
Carry: what the time-step loop carries from step to step, kept on the device: the scalars t, dt,
step, flags, amax, bad_step, and with torchsph.spray.AmbientSpray the support moment (N,) of every
particle (in the state's order: permuted with it).
"""
from __future__ import annotations

from dataclasses import dataclass, fields, replace

import torch

FLUID = 0
SOLID_WALL = 1
MOVING_WALL = 2
RIGID_BODY = 3
PAD = -1
RETIRED = -2
FROZEN = -16  # a frozen member's particles hold FROZEN - flags, flags in 1..63

EVOLVED = ("pos", "vel", "rho", "e")  # the fields a time integrator advances


@dataclass(frozen=True)
class ParticleState:
    pos: torch.Tensor
    vel: torch.Tensor
    rho: torch.Tensor
    p: torch.Tensor
    cs: torch.Tensor
    m: torch.Tensor
    ptype: torch.Tensor
    pid: torch.Tensor
    e: torch.Tensor | None = None

    @property
    def n(self) -> int:
        return self.pos.shape[0]

    @property
    def dim(self) -> int:
        return self.pos.shape[1]

    def replace(self, **changes) -> "ParticleState":
        return replace(self, **changes)

    def permute(self, order: torch.Tensor) -> "ParticleState":
        """Every per-particle field reordered: new[i] = old[order[i]]."""
        return ParticleState(**{f.name: (None if getattr(self, f.name) is None else getattr(self, f.name)[order])
                                for f in fields(self)})

    def to(self, device=None, dtype=None) -> "ParticleState":
        out = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if v is None:
                out[f.name] = None
            elif v.is_floating_point():
                out[f.name] = v.to(device=device, dtype=dtype)
            else:
                out[f.name] = v.to(device=device)
        return ParticleState(**out)

    def in_original_order(self) -> "ParticleState":
        """The state with particles back in their original numbering (for output)."""
        return self.permute(torch.argsort(self.pid))


@dataclass(frozen=True)
class Rates:
    drho_dt: torch.Tensor
    dv_dt: torch.Tensor
    de_dt: torch.Tensor | None = None

    def __add__(self, other: "Rates") -> "Rates":
        def add(a, b):
            if a is None:
                return b
            if b is None:
                return a
            return a + b

        return Rates(add(self.drho_dt, other.drho_dt), add(self.dv_dt, other.dv_dt), add(self.de_dt, other.de_dt))


@dataclass
class Carry:
    """What the loop carries, all device tensors: t, dt (float64, s), step (int64), flags (int64,
    the bits of ``torchsph.errors``), amax (max |dv/dt| of the last step, m/s^2), bad_step (first
    step that raised a flag, -1 while none did); moment (N,): with AmbientSpray the support moment
    tr(M_i)/d of every particle from the first stage of the last step (torchsph.spray), which marks
    the spray of the next step, else None."""

    t: torch.Tensor
    dt: torch.Tensor
    step: torch.Tensor
    flags: torch.Tensor
    amax: torch.Tensor
    bad_step: torch.Tensor
    moment: torch.Tensor | None = None

    def clone(self) -> "Carry":
        return Carry(*(x.clone() for x in (self.t, self.dt, self.step, self.flags, self.amax, self.bad_step)),
                     moment=None if self.moment is None else self.moment.clone())

    def permute(self, order: torch.Tensor) -> "Carry":
        """The carry of a state reordered by ``order`` (ParticleState.permute): the moment follows."""
        return self if self.moment is None else replace(self, moment=self.moment[order])
