"""Dummy-particle walls with pressure extrapolation (Adami, Hu & Adams 2012, J. Comput. Phys. 231:7057).

Wall particles (ptype SOLID_WALL, several layers thick so that every fluid particle near a wall
has a full kernel support) do not move. Before every force evaluation their pressure is
extrapolated from the fluid around them (Adami et al. eq. 27):

    p_w = [ sum_f p_f W_wf + (g - a_w) . sum_f rho_f r_wf W_wf ] / sum_f W_wf,   r_wf = x_w - x_f,

and their density follows from the inverse EOS, rho_w = EOS^-1(p_w). The wall then pushes on
the fluid through the ordinary symmetric pressure term, which keeps the fluid out of the wall.
Walls here are fixed (a_w = 0); wall velocity is zero in the continuity and viscosity terms.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from .state import FLUID, SOLID_WALL, ParticleState


@dataclass(frozen=True)
class AdamiWalls:
    eos: object
    gravity: tuple[float, ...]
    clamp_negative: bool = True  # no suction from walls at a free surface touching them

    def __call__(self, s: ParticleState, pr) -> ParticleState:
        fluid_j = (pr.gather(s.ptype) == FLUID).to(s.p.dtype)
        wf = pr.w * fluid_j
        g = torch.tensor(self.gravity, dtype=s.pos.dtype, device=s.pos.device)
        rho_j = pr.gather(s.rho)
        num = pr.pair_sum(wf * (pr.gather(s.p) + rho_j * (pr.r_ij * g).sum(-1)))
        den = pr.pair_sum(wf)
        p_w = torch.where(den > 0, num / den.clamp(min=torch.finfo(den.dtype).tiny), 0.0)
        return self.finish(s, p_w)

    def finish(self, s: ParticleState, p_w: torch.Tensor) -> ParticleState:
        """Set the wall rows of ``s`` from the extrapolated pressure ``p_w`` (N,): p (clamped at 0
        with ``clamp_negative``), rho = EOS^-1(p), c = EOS c(rho). Fluid rows are kept."""
        if self.clamp_negative:
            p_w = p_w.clamp(min=0.0)
        wall = s.ptype == SOLID_WALL
        p = torch.where(wall, p_w, s.p)
        rho = torch.where(wall, self.eos.density(p_w), s.rho)
        return s.replace(p=p, rho=rho, cs=torch.where(wall, self.eos.sound_speed(rho), s.cs))
