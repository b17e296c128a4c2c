"""Point probes: SPH (Shepard-normalised) interpolation of a fluid field at given points.

value(x) = sum_f A_f W(x - x_f) V_f / sum_f W(x - x_f) V_f over fluid particles f, V_f = m_f/rho_f.
Points with no fluid within the kernel support read 0. Evaluated at output frames only (it is
an all-pairs sum over probes x particles, chunked)."""
from __future__ import annotations

import torch

from .state import FLUID, ParticleState


def interpolate(s: ParticleState, field: torch.Tensor, points: torch.Tensor, kernel, h: float) -> torch.Tensor:
    """Shepard interpolation of ``field`` (N,) at ``points`` (M, d): (M,)."""
    fluid = s.ptype == FLUID
    x, a, vol = s.pos[fluid], field[fluid], (s.m / s.rho)[fluid]
    rc = kernel.support * h
    near = torch.zeros(x.shape[0], dtype=torch.bool, device=x.device)
    for pnt in points:  # few probes: keep only particles near some probe
        near |= ((x - pnt) ** 2).sum(-1) < rc * rc
    x, a, vol = x[near], a[near], vol[near]
    if x.shape[0] == 0:
        return torch.zeros(points.shape[0], dtype=field.dtype, device=field.device)
    w = kernel.w(torch.cdist(points.to(x.dtype), x), h) * vol
    den = w.sum(1)
    return torch.where(den > 0, (w * a).sum(1) / den.clamp(min=1e-300), torch.zeros_like(den))


def segment_average(s: ParticleState, field: torch.Tensor, start, end, kernel, h: float, n: int = 5) -> float:
    """Mean of the interpolated field over ``n`` points evenly spread on the segment [start, end]."""
    a = torch.tensor(start, dtype=s.pos.dtype, device=s.pos.device)
    b = torch.tensor(end, dtype=s.pos.dtype, device=s.pos.device)
    lam = torch.linspace(0.0, 1.0, n, dtype=s.pos.dtype, device=s.pos.device)[:, None]
    return float(interpolate(s, field, a + lam * (b - a), kernel, h).mean())


class ProbeRecorder:
    """Pressure at fixed points written to a CSV (columns ``time`` then the probe names, Pa),
    sampled whenever ``sample(s, t)`` is called with a time later than the last row (samples of
    a chunk that is redone after a neighbour-list regrowth are not written twice).

    ``resume_t``: continue a run restarted at that time (s): the rows of ``source`` (default
    ``path``) up to it are kept and sampling goes on after it."""

    def __init__(self, path, probes, kernel, h: float, resume_t: float | None = None, source=None):
        from .io import CSVWriter

        self.names = [name for name, _ in probes]
        self.points = torch.tensor([list(pt) for _, pt in probes], dtype=torch.float64)
        self.kernel, self.h = kernel, h
        columns = ["time"] + self.names
        if resume_t is None:
            self.writer = CSVWriter(path, columns)
            self.last_t = -float("inf")
        else:
            self.writer = CSVWriter(path, columns, resume=True, keep=lambda r: float(r["time"]) <= resume_t,
                                    source=source)
            self.last_t = resume_t

    def sample(self, s: ParticleState, t: float) -> None:
        if t <= self.last_t:
            return
        vals = interpolate(s, s.p, self.points.to(s.pos.device, s.pos.dtype), self.kernel, self.h).double().cpu().tolist()
        self.writer.append({"time": float(t), **dict(zip(self.names, vals))})
        self.last_t = t
