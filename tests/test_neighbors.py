"""Neighbour search against all pairs: random, clustered, lattice, 2D and 3D, periodic; overflow."""
import pytest
import torch

from torchsph.domain import Domain
from torchsph.neighbors import CellGrid, NeighborList, NeighborSearch, as_sets, brute_force


def _points(kind, n, dim, gen):
    if kind == "random":
        return torch.rand(n, dim, generator=gen, dtype=torch.float64)
    if kind == "clustered":  # a few dense blobs, some particles outside the box
        centres = torch.rand(5, dim, generator=gen, dtype=torch.float64)
        pick = torch.randint(0, 5, (n,), generator=gen)
        return centres[pick] + 0.03 * torch.randn(n, dim, generator=gen, dtype=torch.float64)
    side = round(n ** (1 / dim))  # lattice: many exact ties in distance
    g = (torch.arange(side, dtype=torch.float64) + 0.5) / side
    return torch.stack([x.reshape(-1) for x in torch.meshgrid(*[g] * dim, indexing="ij")], 1)


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("kind", ["random", "clustered", "lattice"])
@pytest.mark.parametrize("hash", ["linear", "morton"])
def test_matches_brute_force(dim, kind, hash):
    gen = torch.Generator().manual_seed(dim * 100 + len(kind))
    pos = _points(kind, 600 if dim == 2 else 700, dim, gen)
    dom = Domain((0.0,) * dim, (1.0,) * dim)
    cutoff = 0.09 if dim == 2 else 0.16
    search = NeighborSearch(dom, cutoff, hash=hash)
    nbrs = search.allocate(pos)
    assert not bool(nbrs.overflow)
    assert as_sets(nbrs) == brute_force(pos, cutoff)
    assert (nbrs.count == (nbrs.idx < pos.shape[0]).sum(1)).all()


@pytest.mark.parametrize("dim", [2, 3])
def test_periodic_matches_minimum_image(dim):
    gen = torch.Generator().manual_seed(7)
    pos = torch.rand(500, dim, generator=gen, dtype=torch.float64)
    dom = Domain((0.0,) * dim, (1.0,) * dim, (True,) * dim)
    nbrs = NeighborSearch(dom, 0.2).allocate(pos)
    assert as_sets(nbrs) == brute_force(pos, 0.2, dom)


def test_sorted_by_cell_and_permutation():
    gen = torch.Generator().manual_seed(3)
    pos = torch.rand(300, 2, generator=gen, dtype=torch.float64)
    search = NeighborSearch(Domain((0.0, 0.0), (1.0, 1.0)), 0.1)
    nbrs = search.allocate(pos)
    assert sorted(nbrs.order.tolist()) == list(range(300))
    h = search.grid.cell_hash(search.grid.cell_coords(pos[nbrs.order]))
    assert (h[1:] >= h[:-1]).all()


def test_overflow_is_flagged_not_silent():
    gen = torch.Generator().manual_seed(1)
    pos = torch.rand(400, 2, generator=gen, dtype=torch.float64)
    search = NeighborSearch(Domain((0.0, 0.0), (1.0, 1.0)), 0.15)
    good = search.allocate(pos)
    assert not bool(good.overflow)
    small_k = search.update(pos, NeighborList(None, None, None, None, 4, good.cell_capacity))
    assert bool(small_k.overflow)
    assert int(small_k.count.max()) > 4  # the true count survives truncation
    small_cell = search.update(pos, NeighborList(None, None, None, None, good.max_neighbors, 2))
    assert bool(small_cell.overflow)
    grown = search.grow(small_k, pos)
    assert not bool(grown.overflow) and as_sets(grown) == brute_force(pos, 0.15)


def test_particles_outside_grid_are_still_found():
    """Clamping into border cells keeps the search exact for escaped particles."""
    gen = torch.Generator().manual_seed(5)
    pos = torch.rand(300, 2, generator=gen, dtype=torch.float64) * 1.6 - 0.3
    nbrs = NeighborSearch(Domain((0.0, 0.0), (1.0, 1.0)), 0.12).allocate(pos)
    assert as_sets(nbrs) == brute_force(pos, 0.12)


def test_bad_input():
    with pytest.raises(ValueError):
        CellGrid.for_domain(Domain((0.0, 0.0), (1.0, 1.0)), 0.0)
    with pytest.raises(ValueError, match="periodic"):
        NeighborSearch(Domain((0.0, 0.0), (1.0, 1.0), (True, True)), 0.6)
    with pytest.raises(ValueError, match="unknown neighbour backend"):
        NeighborSearch(Domain((0.0, 0.0), (1.0, 1.0)), 0.1, backend="octree")
    with pytest.raises(ValueError, match="no particles"):
        NeighborSearch(Domain((0.0, 0.0), (1.0, 1.0)), 0.1).allocate(torch.zeros(0, 2))


DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_cell_coords_round_like_a_true_division_at_cell_faces(device, dtype):
    """Particles on a cell face and one ulp either side get floor((x - lo) / size) correctly
    rounded, on every device: that is what the cuda and cpp kernels compute, so the backends sort
    such particles into the same cell. (On CUDA, dividing by a Python number multiplies by its
    reciprocal instead, which moves about one face point in five to the other cell.)"""
    import numpy as np

    grid = CellGrid.for_domain(Domain((0.0, 0.0), (1.0, 1.0)), 1.0 / 384)
    npdt = np.float32 if dtype == torch.float32 else np.float64
    size = npdt(grid.cell_size[0])
    faces = (np.arange(1, grid.shape[0]) * float(size)).astype(npdt)
    x = np.concatenate([np.nextafter(faces, npdt(0)), faces, np.nextafter(faces, npdt(2))]).astype(npdt)
    expect = np.floor((x - npdt(grid.lo[0])) / size).astype(np.int64)
    pos = torch.tensor(np.stack([x, x[::-1]], 1), dtype=dtype, device=device)
    c = grid.cell_coords(pos).cpu().numpy()
    assert (c[:, 0] == expect.clip(0, grid.shape[0] - 1)).all()
    assert (c[:, 1] == expect[::-1].clip(0, grid.shape[1] - 1)).all()


def test_neighbors_and_the_op_wrapper_import_one_way():
    """torchsph.cuda_ext (the compiled op's wrapper) imports nothing from torchsph.neighbors, and
    neighbors imports cuda_ext only when a compiled backend is asked for (one-way, no cycle)."""
    import subprocess
    import sys

    code = ("import sys, torchsph.cuda_ext\n"
            "assert 'torchsph.neighbors' not in sys.modules, 'cuda_ext imported neighbors'\n"
            "import torchsph.neighbors\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    code = "import sys, torchsph.neighbors\nassert 'torchsph.cuda_ext' not in sys.modules\n"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
