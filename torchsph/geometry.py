"""Particle generators: lattices filling boxes, and wall layers around a tank (SI, metres)."""
from __future__ import annotations

import math

import torch


def lattice(lo, hi, dx: float, dtype=torch.float64) -> torch.Tensor:
    """Cell-centred square/cubic lattice of spacing dx filling the box [lo, hi]: (N, dim).

    Each axis holds round((hi - lo)/dx) points at lo + (k + 1/2) dx, so the particle volumes dx^dim
    tile the box exactly (the box length is rounded to a multiple of dx)."""
    if not dx > 0 or not math.isfinite(dx):
        raise ValueError(f"particle spacing must be a positive number, got {dx}")
    axes = []
    for a, b in zip(lo, hi):
        n = int(round((b - a) / dx))
        if n < 1:
            raise ValueError(f"spacing dx={dx} m yields no particles across [{a}, {b}] m")
        axes.append(a + (torch.arange(n, dtype=dtype) + 0.5) * dx)
    grids = torch.meshgrid(*axes, indexing="ij")
    return torch.stack([g.reshape(-1) for g in grids], dim=1)


def tank_walls(lo, hi, dx: float, layers: int = 3, open_top: bool = True, dtype=torch.float64) -> torch.Tensor:
    """Wall particles: ``layers`` layers of spacing dx outside the box [lo, hi] on every side (the
    top, last axis, left open when ``open_top``). The first layer sits dx/2 outside each face;
    along a face the spacing is L/round(L/dx), so the faces are exactly at lo and hi. (M, dim)."""
    if not dx > 0 or not math.isfinite(dx):
        raise ValueError(f"particle spacing must be a positive number, got {dx}")
    dim = len(lo)
    axes, interior = [], []
    for a in range(dim):
        L = hi[a] - lo[a]
        n = max(1, int(round(L / dx)))
        inner = lo[a] + (torch.arange(n, dtype=dtype) + 0.5) * (L / n)
        below = lo[a] - (torch.arange(layers, dtype=dtype) + 0.5) * dx
        above = hi[a] + (torch.arange(layers, dtype=dtype) + 0.5) * dx
        if open_top and a == dim - 1:
            above = above[:0]
        axes.append(torch.cat([below.flip(0), inner, above]))
        interior.append((lo[a], hi[a]))
    grids = torch.meshgrid(*axes, indexing="ij")
    pts = torch.stack([g.reshape(-1) for g in grids], dim=1)
    inside = torch.ones(pts.shape[0], dtype=torch.bool)
    for a, (l, h) in enumerate(interior):
        inside &= (pts[:, a] > l) & (pts[:, a] < h)
    return pts[~inside]


def wall_layers(h: float, dx: float, minimum: int = 3) -> int:
    """Number of wall layers that gives every fluid particle next to a wall a full kernel support
    (support 2h), at least ``minimum``."""
    return max(int(minimum), int(math.ceil(2.0 * h / dx - 1e-9)))
