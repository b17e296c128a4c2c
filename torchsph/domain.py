"""The computational domain: an axis-aligned box [lo, hi) (m) with optional periodic axes.

Non-periodic axes only bound the cell grid (particles outside it are clamped into the border
cells, which keeps the neighbour search exact, see ``neighbors``); periodic axes wrap positions
and use minimum-image pair displacements. A fluid particle outside the box along a non-periodic
axis is lost (the solver's LOST check), except past the upper side of an axis marked ``open_hi``:
the open top of a tank, where spray from a run-up jet may fly above the walls and fall back.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class Domain:
    lo: tuple[float, ...]
    hi: tuple[float, ...]
    periodic: tuple[bool, ...] = ()
    open_hi: tuple[bool, ...] = ()  # per axis: the upper side is open (no LOST past hi there)

    def __post_init__(self):
        if len(self.lo) != len(self.hi):
            raise ValueError("domain lo and hi must have the same length")
        for name in ("periodic", "open_hi"):  # per-axis flags, all False when not given
            flags = getattr(self, name) or (False,) * len(self.lo)
            if len(flags) != len(self.lo):
                raise ValueError(f"domain {name} flags must match its dimension")
            object.__setattr__(self, name, tuple(flags))
        if any(o and per for o, per in zip(self.open_hi, self.periodic)):
            raise ValueError("a periodic axis has no open side (open_hi and periodic on the same axis)")
        if any(h <= l for l, h in zip(self.lo, self.hi)):
            raise ValueError(f"empty domain: lo={self.lo}, hi={self.hi}")

    @property
    def dim(self) -> int:
        return len(self.lo)

    @property
    def any_periodic(self) -> bool:
        return any(self.periodic)

    @property
    def length(self) -> tuple[float, ...]:
        return tuple(h - l for l, h in zip(self.lo, self.hi))

    # Per-axis arithmetic with Python floats, no tensor made from host data: inside a CUDA-graph
    # capture such a tensor is a pageable host-to-device copy, which the capture forbids.
    def displacement(self, dr: torch.Tensor) -> torch.Tensor:
        """Minimum-image displacement x_i - x_j on periodic axes; unchanged otherwise. dr: (..., dim)."""
        if not self.any_periodic:
            return dr
        cols = [dr[..., a] - L * torch.round(dr[..., a] / L) if per else dr[..., a]
                for a, (L, per) in enumerate(zip(self.length, self.periodic))]
        return torch.stack(cols, -1)

    def wrap(self, pos: torch.Tensor) -> torch.Tensor:
        """Positions wrapped into [lo, hi) on periodic axes. pos: (N, dim)."""
        if not self.any_periodic:
            return pos
        cols = [lo + torch.remainder(pos[:, a] - lo, L) if per else pos[:, a]
                for a, (lo, L, per) in enumerate(zip(self.lo, self.length, self.periodic))]
        return torch.stack(cols, 1)
