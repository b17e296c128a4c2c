"""Cell-list neighbour search, as in the report: uniform grid of cell size >= cutoff (2h + skin),
cell hash, sort by hash, reorder, cell start/end, bounded neighbour list from the 3^dim cells.

Contract (after JAX-MD's partition module):

  search = NeighborSearch(domain, cutoff, backend="torch", hash="linear")
  nbrs   = search.allocate(pos)        # sizes the buffers (host sync allowed, done once)
  nbrs   = search.update(pos, nbrs)    # same capacity, no host sync, no reallocation

A ``NeighborList`` holds, for positions *sorted by cell* (``pos[nbrs.order]``):
  idx      (N, K) int64   neighbours j of each i, excluding i itself, in slots 0..count-1;
                          empty slots hold the sentinel N
  count    (N,)   int64   true number of neighbours within the cutoff (may exceed K)
  overflow ()     bool    True when a neighbour count exceeded K or a cell held more than
                          ``cell_capacity`` particles: the list is then incomplete, never
                          silently; the caller grows the capacity (``search.grow``) and redoes
  order    (N,)   int64   the permutation that sorts particles by cell: new i = old order[i]
Every backend ("torch" here, "cuda" and "cpp" in torchsph.cuda_ext, "torch_cluster") returns this
same structure; the neighbour *sets* agree, the order within a row may differ between backends.

Particles outside the grid on non-periodic axes are clamped into the border cells. Clamping is
monotone and 1-Lipschitz in cell index, so two particles closer than the cutoff always land in
the same or adjacent cells and the search stays exact (border cells just get fuller).
"""
from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import torch

from .domain import Domain


@dataclass(frozen=True)
class CellGrid:
    """Uniform grid over the domain: ``shape[a]`` cells of size ``cell_size[a]`` >= cutoff on axis a."""

    lo: tuple[float, ...]
    cell_size: tuple[float, ...]
    shape: tuple[int, ...]
    periodic: tuple[bool, ...]
    hash: str = "linear"

    @staticmethod
    def for_domain(domain: Domain, cutoff: float, hash: str = "linear") -> "CellGrid":
        if not cutoff > 0:
            raise ValueError(f"neighbour cutoff must be positive, got {cutoff}")
        shape, size = [], []
        for L, per in zip(domain.length, domain.periodic):
            n = max(1, int(math.floor(L / cutoff)))
            if per and n < 3:
                raise ValueError(
                    f"periodic axis of length {L} m needs at least 3 cells of size >= cutoff {cutoff} m"
                )
            shape.append(n)
            size.append(L / n)
        if hash not in ("linear", "morton"):
            raise ValueError(f"unknown cell hash {hash!r}; choose 'linear' or 'morton'")
        return CellGrid(tuple(domain.lo), tuple(size), tuple(shape), tuple(domain.periodic), hash)

    @property
    def dim(self) -> int:
        return len(self.shape)

    @property
    def morton_bits(self) -> int:
        return max(1, max(int(math.ceil(math.log2(max(n, 2)))) for n in self.shape))

    @property
    def num_hashes(self) -> int:
        """Size of the hash range (number of cells for the linear hash)."""
        if self.hash == "linear":
            return math.prod(self.shape)
        return 1 << (self.dim * self.morton_bits)

    def cell_coords(self, pos: torch.Tensor) -> torch.Tensor:
        """Integer cell coordinates (N, dim), clamped into the grid (wrapped on periodic axes)."""
        # per axis with Python scalars: no tensor from host data (a CUDA-graph capture forbids it).
        # The divisor is a device scalar made by a fill (no copy): divided by a Python number, a CUDA
        # tensor is multiplied by its reciprocal instead, which can put a particle within an ulp of
        # a cell face into the other cell than the correctly rounded (x - lo) / size of the cuda and
        # cpp backends and of the CPU.
        cols = []
        for a in range(self.dim):
            size = torch.full((), self.cell_size[a], dtype=pos.dtype, device=pos.device)
            c = torch.floor((pos[:, a] - self.lo[a]) / size).to(torch.int64)
            if self.periodic[a]:
                c = torch.remainder(c, self.shape[a])
            cols.append(c.clamp(min=0, max=self.shape[a] - 1))
        return torch.stack(cols, 1)

    def cell_hash(self, c: torch.Tensor) -> torch.Tensor:
        """Hash (N,) of integer cell coordinates (N, dim): linear (x fastest) or Z-order (Morton)."""
        if self.hash == "linear":
            h = torch.zeros_like(c[:, 0])
            for a in reversed(range(self.dim)):
                h = h * self.shape[a] + c[:, a]
            return h
        h = torch.zeros_like(c[:, 0])
        for b in range(self.morton_bits):
            for a in range(self.dim):
                h = h | (((c[:, a] >> b) & 1) << (b * self.dim + a))
        return h


def stencil(dim: int) -> list[tuple[int, ...]]:
    """The 3^dim cell offsets (-1, 0, 1)^dim."""
    return list(itertools.product((-1, 0, 1), repeat=dim))


@dataclass(frozen=True)
class NeighborList:
    idx: torch.Tensor
    count: torch.Tensor
    overflow: torch.Tensor
    order: torch.Tensor
    max_neighbors: int
    cell_capacity: int

    @property
    def num_particles(self) -> int:
        return self.idx.shape[0]

    def mask(self) -> torch.Tensor:
        """(N, K) bool: True where a slot holds a neighbour."""
        return self.idx < self.num_particles


def sort_by_cell(pos: torch.Tensor, grid: CellGrid):
    """Hash every particle, argsort by hash. Returns (order, sorted hashes, sorted cell coords)."""
    c = grid.cell_coords(pos)
    h = grid.cell_hash(c)
    hs, order = torch.sort(h, stable=True)
    return order, hs, c[order]


def cell_ranges(hash_sorted: torch.Tensor, num_hashes: int):
    """Start and end (exclusive) index of every cell in the sorted order, and the cell counts."""
    counts = torch.bincount(hash_sorted, minlength=num_hashes)
    end = torch.cumsum(counts, 0)
    return end - counts, end, counts


def _gather_candidates(cells, start, end, grid: CellGrid, offset, S: int):
    """Candidate indices (N, S) from the neighbour cell at ``offset`` and their validity mask."""
    cols, inside = [], None
    for a in range(grid.dim):  # per axis with Python scalars (no host-to-device copy)
        n, per = grid.shape[a], grid.periodic[a]
        c = cells[:, a] + offset[a]
        if per:
            cols.append(torch.remainder(c, n))
        else:
            ok = (c >= 0) & (c < n)
            inside = ok if inside is None else inside & ok
            cols.append(c.clamp(min=0, max=n - 1))
    nc = torch.stack(cols, 1)
    hsh = grid.cell_hash(nc)
    s = start[hsh]
    e = end[hsh] if inside is None else torch.where(inside, end[hsh], s)
    j = s[:, None] + torch.arange(S, device=cells.device)
    return j, j < e[:, None]


def build_dense(pos_sorted, cells_sorted, start, end, grid: CellGrid, domain: Domain, cutoff: float, K: int, S: int):
    """Pure-torch bounded neighbour list on sorted particles. K = 0 counts only.

    Loops over the 3^dim stencil offsets (not over particles); each pass tests the first S
    particles of one neighbour cell for every particle and appends those within the cutoff.
    Returns (idx (N, K) with sentinel N, count (N,)).
    """
    N = pos_sorted.shape[0]
    dev = pos_sorted.device
    rows = torch.arange(N, device=dev)[:, None]
    count = torch.zeros(N, dtype=torch.int64, device=dev)
    idx = torch.full((N, K + 1), N, dtype=torch.int64, device=dev)
    rc2 = cutoff * cutoff
    for off in stencil(grid.dim):
        j, ok = _gather_candidates(cells_sorted, start, end, grid, off, S)
        j = j.clamp(max=max(N - 1, 0))
        dr = domain.displacement(pos_sorted[:, None, :] - pos_sorted[j])
        within = ok & ((dr * dr).sum(-1) < rc2) & (j != rows)
        if K > 0:
            slot = count[:, None] + torch.cumsum(within, 1) - 1
            slot = torch.where(within & (slot < K), slot, K)
            idx.scatter_(1, slot, torch.where(within, j, N))
        count = count + within.sum(1)
    return idx[:, :K], count


def _round_up(x: float, multiple: int = 8) -> int:
    return int(multiple * math.ceil(max(x, 1) / multiple))


class NeighborSearch:
    """Builds neighbour lists of one backend; see the module docstring for the contract.

    backend: "torch" (pure torch, any device), "cuda" (custom extension, CUDA tensors), "cpp"
    (the same op's CPU build, CPU tensors), "torch_cluster" (torch_cluster.radius_graph, for
    comparison). Nothing falls back silently: an unavailable backend raises at construction.
    method: the implementation path of the cuda/cpp op (same results; for tests and benchmarks):
    "auto"; "cuda": "direct" or "staged" row writes; "cpp": "sort" (no counting sort) or
    "mirror" (a serial mirror of the CUDA pipeline). Other backends take "auto" only.
    """

    def __init__(self, domain: Domain, cutoff: float, backend: str = "torch", hash: str = "linear",
                 safety: float = 1.5, method: str = "auto"):
        allowed = _METHODS.get(backend, ("auto",))
        if method not in allowed:
            raise ValueError(f"neighbour backend {backend!r} has the methods {', '.join(allowed)}, not {method!r}")
        self.domain = domain
        self.cutoff = float(cutoff)
        self.grid = CellGrid.for_domain(domain, cutoff, hash)
        self.safety = float(safety)
        self.backend = backend
        self.method = method
        self._impl = get_backend(backend)

    # -- allocate / update -------------------------------------------------------------------
    def allocate(self, pos: torch.Tensor, max_neighbors: int | None = None, cell_capacity: int | None = None) -> NeighborList:
        """Size the buffers from ``pos`` (with the safety factor) and build. Syncs with the host once."""
        if pos.ndim != 2 or pos.shape[1] != self.grid.dim:
            raise ValueError(f"positions must be (N, {self.grid.dim}), got {tuple(pos.shape)}")
        if pos.shape[0] == 0:
            raise ValueError("no particles to search")
        order, hs, cells = sort_by_cell(pos, self.grid)
        _, _, counts = cell_ranges(hs, self.grid.num_hashes)
        if cell_capacity is None:
            cell_capacity = _round_up(self.safety * int(counts.max()), 4)
        if max_neighbors is None:
            start, end, _ = cell_ranges(hs, self.grid.num_hashes)
            _, cnt = build_dense(pos[order], cells, start, end, self.grid, self.domain, self.cutoff, 0, cell_capacity)
            max_neighbors = _round_up(self.safety * int(cnt.max()), 8)
        return self.update(pos, NeighborList(None, None, None, None, int(max_neighbors), int(cell_capacity)))

    def update(self, pos: torch.Tensor, nbrs: NeighborList) -> NeighborList:
        """Rebuild with the capacities of ``nbrs``; no host synchronisation."""
        order, idx, count, cell_overflow = self._impl(self, pos, nbrs.max_neighbors, nbrs.cell_capacity)
        overflow = (count.max() > nbrs.max_neighbors) | cell_overflow
        return NeighborList(idx, count, overflow, order, nbrs.max_neighbors, nbrs.cell_capacity)

    def grow(self, nbrs: NeighborList, pos: torch.Tensor) -> NeighborList:
        """Capacities enlarged to fit ``pos`` (after an overflow), then rebuilt."""
        fresh = self.allocate(pos)
        return self.allocate(pos, max(fresh.max_neighbors, nbrs.max_neighbors),
                             max(fresh.cell_capacity, nbrs.cell_capacity))


def _torch_backend(search: NeighborSearch, pos: torch.Tensor, K: int, S: int):
    order, hs, cells = sort_by_cell(pos, search.grid)
    start, end, counts = cell_ranges(hs, search.grid.num_hashes)
    idx, count = build_dense(pos[order], cells, start, end, search.grid, search.domain, search.cutoff, K, S)
    return order, idx, count, counts.max() > S


def _torch_cluster_backend(search: NeighborSearch, pos: torch.Tensor, K: int, S: int):
    """torch_cluster.radius_graph, converted to the dense layout (for comparison and benchmarks)."""
    import torch_cluster  # noqa: F401  (ImportError propagates: chosen explicitly in config)

    order, _, _ = sort_by_cell(pos, search.grid)
    ps = pos[order]
    if search.domain.any_periodic:
        raise ValueError("the torch_cluster backend does not support periodic domains")
    N = ps.shape[0]
    # radius_graph truncates silently at max_num_neighbors: ask for K + 1 and flag when reached
    edge = torch_cluster.radius_graph(ps, r=search.cutoff, loop=False, max_num_neighbors=K + 1, flow="target_to_source")
    i, j = edge[0], edge[1]
    count = torch.bincount(i, minlength=N)
    first = torch.cumsum(count, 0) - count
    slot = torch.arange(i.numel(), device=pos.device) - first[i]
    idx = torch.full((N, K + 1), N, dtype=torch.int64, device=pos.device)
    idx[i, slot.clamp(max=K)] = j
    return order, idx[:, :K], count, torch.zeros((), dtype=torch.bool, device=pos.device)


_BACKENDS = {"torch": _torch_backend, "torch_cluster": _torch_cluster_backend}
_COMPILED = ("cuda", "cpp")  # the backends of torchsph.cuda_ext, built and loaded on first use
_METHODS = {"cuda": ("auto", "direct", "staged"), "cpp": ("auto", "sort", "mirror")}


def register_backend(name: str, fn) -> None:
    """Add a backend: fn(search, pos, K, S) -> (order, idx (N,K) sorted-order indices, count, cell_overflow)."""
    _BACKENDS[name] = fn


def get_backend(name: str):
    if name in _COMPILED and name not in _BACKENDS:
        from . import cuda_ext  # builds/loads the op; a clear RuntimeError when it cannot

        _BACKENDS[name] = cuda_ext.backend(name)
    if name == "torch_cluster":
        try:
            import torch_cluster  # noqa: F401
        except ImportError as err:
            raise RuntimeError("solver.neighbors=torch_cluster needs the torch-cluster package "
                               "(pip install torch-cluster; it builds from source)") from err
    if name not in _BACKENDS:
        raise ValueError(f"unknown neighbour backend {name!r}; choose one of {sorted(set(_BACKENDS) | set(_COMPILED))}")
    return _BACKENDS[name]


def brute_force(pos: torch.Tensor, cutoff: float, domain: Domain | None = None) -> list[set[int]]:
    """All-pairs reference: for every particle the set of others within the cutoff (tests only)."""
    dr = pos[:, None, :] - pos[None, :, :]
    if domain is not None:
        dr = domain.displacement(dr)
    near = (dr * dr).sum(-1) < cutoff * cutoff
    near.fill_diagonal_(False)
    return [set(torch.nonzero(row).flatten().tolist()) for row in near]


def as_sets(nbrs: NeighborList) -> list[set[int]]:
    """Neighbour sets in the *original* particle numbering (tests only)."""
    N = nbrs.num_particles
    order = nbrs.order.tolist()
    out: list[set[int]] = [set() for _ in range(N)]
    for i, row in enumerate(nbrs.idx.tolist()):
        out[order[i]] = {order[j] for j in row if j < N}
    return out


__all__ = ["CellGrid", "NeighborList", "NeighborSearch", "brute_force", "as_sets", "register_backend",
           "stencil", "sort_by_cell", "cell_ranges", "build_dense"]
