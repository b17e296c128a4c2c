"""Radius graphs for the GNS from torchsph's own cell-list neighbour search.

A ``Graph`` over M = B x N particles (B graphs of N particles each, graph b holding particles
b N .. (b + 1) N - 1) is dense, one row per receiver i:
  senders (M, K + 1) int64   slot 0 is i itself (the self-edge), slots 1..K its neighbours j with
                             |x_j - x_i| < R (minimum image on periodic axes), in any order
  mask    (M, K + 1) bool    which slots are edges; empty slots point at i and are masked
  overflow ()        bool    a neighbour count exceeded K or a cell its capacity: the graph is
                             incomplete, never silently; ``RadiusGraph.grow`` and build again
Aggregating messages to receivers is then a masked sum over a row (no scatter, no atomics), and
every shape is fixed by the capacity, so building and using a graph needs no host synchronisation
(only ``allocate``, which sizes the capacity, syncs once).

``layout="compact"`` adds the same edges as a flat list at a fixed edge capacity E (``EdgeList``):
a dense row holds K + 1 slots for the largest neighbour count, so in a liquid at rest more than
half of them are empty (5,570 particles: 17 slots a row, 7.9 edges a row), and an edge MLP over
the dense rows spends that share on nothing. The list keeps the dense rows' order (receivers
ascending), E = ``edge_safety`` x the count at allocation; a count above E is an overflow like
the others (the edges past E are dropped and the graph reports it).

B graphs are searched at once: graph b is shifted by b W along the first non-periodic axis, with
W = 2 L + 2 R (L the box length there), far beyond the cut-off, and any pair from different graphs
is masked in addition, so particles that drift out of the box never connect graphs. Where every
axis is periodic the graphs are searched one by one. Padding particles (``valid`` False) have no
edges, not even the self-edge.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import torch

from ..domain import Domain
from ..neighbors import NeighborList, NeighborSearch
from .profiling import stage


@dataclass(frozen=True)
class EdgeList:
    """The edges of a Graph as a flat list of fixed capacity E: edge k goes from ``senders[k]`` to
    ``receivers[k]`` where ``mask[k]``; an unused entry k (mask False) points from k mod M to itself."""
    senders: torch.Tensor  # (E,) int64
    receivers: torch.Tensor  # (E,) int64, ascending over the used entries
    mask: torch.Tensor  # (E,) bool


@dataclass(frozen=True)
class Graph:
    senders: torch.Tensor
    mask: torch.Tensor
    overflow: torch.Tensor
    edges: EdgeList | None = None  # the compact layout (RadiusGraph layout="compact"), else None

    @property
    def num_nodes(self) -> int:
        return self.senders.shape[0]

    def edge_sets(self) -> list[set[int]]:
        """For every receiver the set of its senders, self included (tests only)."""
        out = []
        for row, m in zip(self.senders.tolist(), self.mask.tolist()):
            out.append({j for j, ok in zip(row, m) if ok})
        return out


def default_backend(device: torch.device) -> str:
    """'cuda' for CUDA tensors, 'cpp' (the same kernels compiled for the CPU) otherwise."""
    return "cuda" if torch.device(device).type == "cuda" else "cpp"


class RadiusGraph:
    """Builds ``Graph``s of radius ``radius`` over ``domain`` with one neighbour backend
    ("torch", "cpp", "cuda"; see torchsph.neighbors), keeping the capacities between calls."""

    def __init__(self, domain: Domain, radius: float, backend: str = "torch", safety: float = 1.5,
                 layout: str = "dense", edge_safety: float = 1.25):
        if layout not in LAYOUTS:
            raise ValueError(f"graph.layout={layout!r}; choose {' or '.join(LAYOUTS)}")
        if not edge_safety >= 1.0:
            raise ValueError(f"graph.edge_safety must be at least 1, got {edge_safety}")
        self.domain, self.radius, self.backend, self.safety = domain, float(radius), backend, float(safety)
        self.layout, self.edge_safety = layout, float(edge_safety)
        self._edge_capacity: dict[int, int] = {}  # per key (as the searches): the compact list's E
        self._searches: dict[int, NeighborSearch] = {}
        self._nbrs: dict[int, NeighborList] = {}
        self.axis = next((a for a, p in enumerate(domain.periodic) if not p), None)
        L = domain.length[self.axis] if self.axis is not None else 0.0
        self.slot = 2.0 * L + 2.0 * self.radius

    # -- searches ---------------------------------------------------------------------------
    def _search(self, B: int) -> NeighborSearch:
        key = B if self.axis is not None else 1
        if key not in self._searches:
            d = self.domain
            if key > 1:
                hi = list(d.hi)
                hi[self.axis] = d.lo[self.axis] + (key - 1) * self.slot + d.length[self.axis]
                d = Domain(d.lo, tuple(hi), d.periodic)
            self._searches[key] = NeighborSearch(d, self.radius, backend=self.backend, safety=self.safety)
        return self._searches[key]

    def _shifted(self, pos: torch.Tensor) -> torch.Tensor:
        """(B, N, dim) -> (B N, dim) with graph b shifted by b W along the search axis."""
        B, N, dim = pos.shape
        if B == 1 or self.axis is None:
            return pos.reshape(B * N, dim)
        shift = torch.zeros(B, 1, dim, dtype=pos.dtype, device=pos.device)
        shift[:, 0, self.axis] = torch.arange(B, dtype=pos.dtype, device=pos.device) * self.slot
        return (pos + shift).reshape(B * N, dim)

    def allocate(self, pos: torch.Tensor) -> None:
        """Size the capacities for positions (B, N, dim) (one host sync)."""
        B = pos.shape[0]
        s = self._search(B)
        if self.axis is not None:
            self._nbrs[B] = s.allocate(self._shifted(pos))
        else:  # one search per graph: the capacity that fits every graph
            lists = [s.allocate(p) for p in pos]
            self._nbrs[1] = s.allocate(pos[0], max(n.max_neighbors for n in lists), max(n.cell_capacity for n in lists))

    def grow(self, pos: torch.Tensor) -> None:
        """Enlarge the capacities to fit ``pos`` (after an overflow)."""
        B = pos.shape[0]
        key = B if self.axis is not None else 1
        old = self._nbrs.get(key)
        self.allocate(pos)
        if old is not None:
            new = self._nbrs[key]
            self._nbrs[key] = replace(new, max_neighbors=max(new.max_neighbors, 2 * old.max_neighbors),
                                      cell_capacity=max(new.cell_capacity, old.cell_capacity))
        if key in self._edge_capacity:  # the edge count moves little: 1.5x, not the rows' doubling
            self._edge_capacity[key] = -(-int(1.5 * self._edge_capacity[key]) // 256) * 256

    def enlarge(self, factor: int = 2) -> None:
        """Multiply every kept capacity by ``factor`` (after an overflow at unknown positions)."""
        for k, n in self._nbrs.items():
            self._nbrs[k] = replace(n, max_neighbors=factor * n.max_neighbors, cell_capacity=factor * n.cell_capacity)
        for k in self._edge_capacity:
            self._edge_capacity[k] *= factor

    def edge_capacity(self, B: int) -> int | None:
        """E of the compact list for B graphs (None before the first build or in the dense layout)."""
        return self._edge_capacity.get(B if self.axis is not None else 1)

    # -- building ---------------------------------------------------------------------------
    def __call__(self, pos: torch.Tensor, valid: torch.Tensor | None = None) -> Graph:
        """The graph of positions (B, N, dim) (or (N, dim): one graph); ``valid`` (B, N) or (N,)."""
        with stage("graph"):
            return self._build(pos, valid)

    def _build(self, pos: torch.Tensor, valid: torch.Tensor | None) -> Graph:
        if pos.ndim == 2:
            pos = pos[None]
            valid = None if valid is None else valid[None]
        B, N, dim = pos.shape
        key = B if self.axis is not None else 1
        if key not in self._nbrs:
            self.allocate(pos)
        s, cap = self._search(B), self._nbrs[key]
        if self.axis is not None:
            senders, overflow = self._rows(s, self._shifted(pos), cap)
        else:
            parts = [self._rows(s, p, cap) for p in pos]
            senders = torch.cat([p[0] + b * N for b, p in enumerate(parts)], 0)
            overflow = torch.stack([p[1] for p in parts]).any()
        M = B * N
        rows = torch.arange(M, device=pos.device)
        mask = senders < M
        j = torch.where(mask, senders, rows[:, None])
        if B > 1:
            mask = mask & ((j // N) == (rows // N)[:, None])
        if valid is not None:
            v = valid.reshape(M)
            mask = mask & v[:, None] & v[j]
        senders = torch.where(mask, j, rows[:, None])
        if self.layout == "dense":
            return Graph(senders, mask, overflow)
        if key not in self._edge_capacity:  # sized once, from the first graph (one host sync)
            count = int(mask.sum())
            self._edge_capacity[key] = max(256, -(-int(self.edge_safety * count) // 256) * 256)
        edges, too_many = compact_edges(senders, mask, self._edge_capacity[key])
        return Graph(senders, mask, overflow | too_many, edges)

    def _rows(self, search: NeighborSearch, flat: torch.Tensor, cap: NeighborList):
        """Rows (M, K + 1) in the original numbering, self first; sentinel M in empty slots."""
        nl = search.update(flat, cap)
        M = flat.shape[0]
        order = nl.order
        ext = torch.cat([order, order.new_full((1,), M)])
        rows_sorted = torch.cat([order[:, None], ext[nl.idx]], 1)
        rows = torch.empty_like(rows_sorted)
        rows[order] = rows_sorted
        return rows, nl.overflow


def compact_edges(senders: torch.Tensor, mask: torch.Tensor, capacity: int) -> tuple[EdgeList, torch.Tensor]:
    """The edges of dense rows ``senders``/``mask`` (M, S) as an EdgeList of ``capacity`` entries in
    row order, and whether they did not fit (a bool device tensor); no host synchronisation."""
    M, S = senders.shape
    flat = mask.reshape(-1)
    place = torch.cumsum(flat, 0) - 1  # the list entry of every used slot
    keep = flat & (place < capacity)
    slot = torch.full((capacity + 1,), M * S, dtype=torch.int64, device=senders.device)
    # every kept slot to its entry; the others all to the spare entry ``capacity``, dropped after
    slot.scatter_(0, torch.where(keep, place, capacity), torch.arange(M * S, device=senders.device))
    slot = slot[:capacity]
    used = slot < M * S
    # unused entries point from k mod M to k mod M, spread over the particles: a gather's backward
    # (an accumulating index_put) that met thousands of copies of one index would serialise on it
    spread = torch.arange(capacity, device=senders.device) % M
    slot = torch.where(used, slot, 0)
    receivers = torch.where(used, slot // S, spread)
    send = torch.where(used, senders.reshape(-1)[slot], spread)
    return EdgeList(send, receivers, used), place[-1] >= capacity


def brute_force_edges(pos: torch.Tensor, radius: float, domain: Domain, valid: torch.Tensor | None = None) -> list[set[int]]:
    """All-pairs reference for positions (B, N, dim): the senders of every receiver, self included
    (tests only)."""
    B, N, _ = pos.shape
    out: list[set[int]] = []
    for b in range(B):
        dr = domain.displacement(pos[b][:, None, :] - pos[b][None, :, :])
        near = (dr * dr).sum(-1) < radius * radius
        near.fill_diagonal_(True)
        if valid is not None:
            v = valid[b]
            near = near & v[:, None] & v[None, :]
        out += [{b * N + j for j in torch.nonzero(row).flatten().tolist()} for row in near]
    return out


LAYOUTS = ("dense", "compact")

__all__ = ["Graph", "EdgeList", "LAYOUTS", "compact_edges", "RadiusGraph", "default_backend", "brute_force_edges"]
