"""The neighbour extension (torchsph.cuda_ext) against the pure-torch backend.

Runs on the CPU-only build of the op (the "cpp" backend, default on CPUs; the kernels'
per-particle code of csrc/neighbors.h compiled as C++) always, and on the "cuda" backend where a
CUDA device exists. TORCHSPH_TEST_CPU_EXT=0 skips the CPU build (it needs a C++ compiler and ~30 s
to build).
"""
from __future__ import annotations

import itertools
import math
import os
import shutil
import subprocess

import pytest
import torch

from torchsph.domain import Domain
from torchsph.neighbors import NeighborList, NeighborSearch

HAS_CUDA = torch.cuda.is_available() and torch.version.cuda is not None
CPU_EXT = os.environ.get("TORCHSPH_TEST_CPU_EXT", "1") != "0"

TARGETS = []
if HAS_CUDA:
    TARGETS.append(pytest.param("cuda", id="cuda"))
if CPU_EXT:
    TARGETS.append(pytest.param("cpu", id="cpu-kernel"))
if not TARGETS:
    pytest.skip("needs a CUDA device (or TORCHSPH_TEST_CPU_EXT unset / 1 for the CPU build of the kernels)",
                allow_module_level=True)


@pytest.fixture(scope="module", params=TARGETS)
def target(request):
    """(backend name, device) for the extension under test; builds it once."""
    from torchsph import cuda_ext

    if request.param == "cuda":
        cuda_ext.register()
        return "cuda", torch.device("cuda")
    cuda_ext.register_cpp()
    return "cpp", torch.device("cpu")


# --------------------------------------------------------------------------------- inputs
def make_domain(dim: int, periodic: bool) -> Domain:
    L = (1.0, 0.8, 0.6)[:dim]
    return Domain((0.0,) * dim, L, (periodic,) * dim)


def random_pos(dom: Domain, n: int, dtype, device, gen):
    L = torch.tensor(dom.length, dtype=torch.float64)
    p = (torch.rand(n, dom.dim, generator=gen, dtype=torch.float64) * 1.1 - 0.05) * L  # some outside
    return dom.wrap(p).to(dtype).to(device)


def clustered_pos(dom: Domain, n: int, dtype, device, gen):
    L = torch.tensor(dom.length, dtype=torch.float64)
    centres = torch.rand(4, dom.dim, generator=gen, dtype=torch.float64) * L
    which = torch.randint(0, 4, (n,), generator=gen)
    p = centres[which] + 0.04 * torch.randn(n, dom.dim, generator=gen, dtype=torch.float64)
    return dom.wrap(p).to(dtype).to(device)


def lattice_pos(dom: Domain, dx: float, dtype, device, gen):
    axes = [torch.arange(int(math.floor(L / dx)), dtype=torch.float64) * dx + 0.5 * dx for L in dom.length]
    p = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, dom.dim)
    p = p[torch.randperm(p.shape[0], generator=gen)]  # shuffled: the stable sort has work to do
    return p.to(dtype).to(device)


def inputs(kind: str, dim: int, periodic: bool, dtype, device, seed: int):
    gen = torch.Generator().manual_seed(seed)
    dom = make_domain(dim, periodic)
    if kind == "lattice":
        dx = 0.02 if dim == 2 else 0.04
        return dom, lattice_pos(dom, dx, dtype, device, gen), 2.6 * dx
    # clustered 3D: four clusters of 400 particles, most of each within one cutoff (rows of hundreds)
    n = 3000 if dim == 2 else (4000 if kind == "random" else 1600)
    fn = random_pos if kind == "random" else clustered_pos
    return dom, fn(dom, n, dtype, device, gen), 0.05 if dim == 2 else 0.1


# --------------------------------------------------------------------------------- checks
def _ambiguous(pos_sorted, dom, i, j, cutoff):
    """True when the pair (i, j) lies within a few ulps of the cutoff (rounding may differ)."""
    dr = dom.displacement((pos_sorted[i] - pos_sorted[j]).double()[None])[0]
    r2 = float((dr * dr).sum())
    eps = torch.finfo(pos_sorted.dtype).eps
    return abs(r2 - cutoff * cutoff) <= 16 * eps * cutoff * cutoff


def assert_same(ref: NeighborList, got: NeighborList, pos, dom, cutoff):
    N = ref.num_particles
    assert got.idx.shape == ref.idx.shape and got.idx.dtype == torch.int64
    assert got.count.dtype == torch.int64 and got.order.dtype == torch.int64
    assert got.overflow.dtype == torch.bool and got.overflow.shape == ()
    assert torch.equal(got.order, ref.order), "order permutation differs"
    assert bool(got.overflow) == bool(ref.overflow), "overflow flag differs"
    K = ref.max_neighbors
    # sentinel exactly in the unfilled slots
    filled = torch.arange(K, device=got.idx.device)[None, :] < got.count.clamp(max=K)[:, None]
    assert torch.equal(got.idx < N, filled), "filled slots do not match min(count, K)"
    same_rows = torch.equal(got.count, ref.count) and torch.equal(
        torch.sort(got.idx, 1).values, torch.sort(ref.idx, 1).values)
    if same_rows:
        return
    # allow only pairs within rounding of the cutoff to differ
    ps = pos[ref.order]
    bad = torch.nonzero((got.count != ref.count) | (torch.sort(got.idx, 1).values != torch.sort(ref.idx, 1).values).any(1))
    for i in bad.flatten().tolist():
        a = set(ref.idx[i].tolist()) - {N}
        b = set(got.idx[i].tolist()) - {N}
        if ref.count[i] <= K and got.count[i] <= K:
            diff = a ^ b
            assert diff and all(_ambiguous(ps, dom, i, j, cutoff) for j in diff), f"row {i}: {sorted(a)} vs {sorted(b)}"
            assert abs(int(ref.count[i]) - int(got.count[i])) == abs(len(a) - len(b))
        else:
            assert bool(ref.overflow) and bool(got.overflow)


CASES = list(itertools.product(("random", "clustered", "lattice"), (2, 3), (False, True),
                               (torch.float32, torch.float64)))


@pytest.mark.parametrize("hash_kind", ["linear", "morton"])
@pytest.mark.parametrize("kind,dim,periodic,dtype", CASES,
                         ids=[f"{k}-{d}d-{'per' if p else 'wall'}-{str(t)[6:]}" for k, d, p, t in CASES])
def test_matches_torch_backend(target, kind, dim, periodic, dtype, hash_kind):
    name, device = target
    seed = hash((kind, dim, periodic, str(dtype), hash_kind)) % 10_000 + int(torch.randint(0, 10_000, ()).item())
    dom, pos, cutoff = inputs(kind, dim, periodic, dtype, device, seed)
    ref_s = NeighborSearch(dom, cutoff, backend="torch", hash=hash_kind)
    got_s = NeighborSearch(dom, cutoff, backend=name, hash=hash_kind)
    ref = ref_s.allocate(pos)
    got = got_s.update(pos, ref)
    assert not bool(ref.overflow)
    assert_same(ref, got, pos, dom, cutoff)
    # allocate through the extension's search as well (same capacities: sized by the torch code)
    got2 = got_s.allocate(pos)
    assert (got2.max_neighbors, got2.cell_capacity) == (ref.max_neighbors, ref.cell_capacity)
    assert_same(ref, got2, pos, dom, cutoff)


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("small", ["K", "S", "both"])
def test_overflow_flags(target, dim, small):
    name, device = target
    dom, pos, cutoff = inputs("clustered", dim, False, torch.float32, device, 7 + dim)
    ref_s = NeighborSearch(dom, cutoff, backend="torch")
    got_s = NeighborSearch(dom, cutoff, backend=name)
    full = ref_s.allocate(pos)
    K = 2 if small in ("K", "both") else full.max_neighbors
    S = 1 if small in ("S", "both") else full.cell_capacity
    caps = NeighborList(None, None, None, None, K, S)
    ref, got = ref_s.update(pos, caps), got_s.update(pos, caps)
    assert bool(ref.overflow) and bool(got.overflow)
    # cell overflow alone: the kernel scans the first S of each cell, exactly as the reference
    assert_same(ref, got, pos, dom, cutoff)
    _, _, _, cell_over = got_s._impl(got_s, pos, K, S)
    assert bool(cell_over) == (small in ("S", "both"))


def test_single_particle_and_empty_neighbourhoods(target):
    name, device = target
    dom = make_domain(2, False)
    pos = torch.tensor([[0.5, 0.4]], device=device)
    s = NeighborSearch(dom, 0.05, backend=name)
    nb = s.update(pos, NeighborList(None, None, None, None, 8, 4))
    assert nb.count.tolist() == [0] and nb.idx.tolist() == [[1] * 8] and not bool(nb.overflow)


def _op_args(target, dtype=torch.float32, hash_kind="linear"):
    from torchsph import cuda_ext

    name, device = target
    dom, pos, cutoff = inputs("random", 2, True, dtype, device, 3)
    s = NeighborSearch(dom, cutoff, backend=name, hash=hash_kind)
    g = s.grid
    op = cuda_ext.load(cpu_only=device.type == "cpu")
    args = (pos, list(g.lo), list(g.cell_size), list(dom.length), list(g.shape), [int(p) for p in g.periodic],
            g.morton_bits if hash_kind == "morton" else 0, g.num_hashes, cutoff * cutoff, 24, 16)
    return op, args


@pytest.mark.parametrize("hash_kind", ["linear", "morton"])
def test_opcheck(target, hash_kind):
    op, args = _op_args(target, hash_kind=hash_kind)
    torch.library.opcheck(op, args)


def test_torch_compile_traces_the_op(target):
    op, args = _op_args(target)
    fn = torch.compile(lambda p: op(p, *args[1:]), fullgraph=True)
    got, ref = fn(args[0]), op(*args)
    for a, b in zip(got, ref):
        assert torch.equal(a, b)


def test_wrapper_profiler_label_and_compiled_call(target):
    """cuda_ext.cell_list labels the op call for the profiler in eager code, and traces under
    torch.compile(fullgraph=True) (the label is left out there) with the eager results."""
    from torchsph import cuda_ext

    name, device = target
    dom, pos, cutoff = inputs("random", 2, True, torch.float32, device, 5)
    s = NeighborSearch(dom, cutoff, backend=name)
    nb = s.allocate(pos)
    op = cuda_ext.load(cpu_only=device.type == "cpu")

    def call(p):
        return cuda_ext.cell_list(p, s.grid, dom.length, cutoff, nb.max_neighbors, nb.cell_capacity, op=op)

    with torch.profiler.profile() as prof:
        ref = call(pos)
    assert any(e.key == "torchsph.neighbors.cell_list" for e in prof.key_averages())
    got = torch.compile(call, fullgraph=True)(pos)
    for a, b in zip(got, ref):
        assert torch.equal(a, b)


def test_rejects_cpu_positions_on_cuda_backend():
    if not HAS_CUDA:
        pytest.skip("needs CUDA")
    from torchsph import cuda_ext

    cuda_ext.register()
    s = NeighborSearch(make_domain(2, False), 0.05, backend="cuda")
    with pytest.raises(ValueError, match="CUDA device"):
        s.update(torch.rand(10, 2), NeighborList(None, None, None, None, 8, 4))


PATH_CASES = list(itertools.product(("random", "clustered", "lattice"), (2, 3), (False, True), ("linear", "morton")))


@pytest.mark.skipif(not CPU_EXT, reason="CPU build of the kernels disabled")
@pytest.mark.parametrize("kind,dim,periodic,hash_kind", PATH_CASES,
                         ids=[f"{k}-{d}d-{'per' if p else 'wall'}-{h}" for k, d, p, h in PATH_CASES])
def test_cpu_methods_bit_identical(kind, dim, periodic, hash_kind):
    """The CPU op's default path (counting sort, per-cell stencils) and method="sort" (at::sort in
    place of the counting sort) give exactly the outputs of method="mirror", the serial mirror of
    the CUDA pipeline (the kernels' finish_sort_one and neighbor_row): same order, same rows in the
    same slot order, same counts and flags."""
    from torchsph import cuda_ext

    op = cuda_ext.load(cpu_only=True)
    dom, pos, cutoff = inputs(kind, dim, periodic, torch.float32, torch.device("cpu"), 11 + dim)
    s = NeighborSearch(dom, cutoff, backend="torch", hash=hash_kind)
    full = s.allocate(pos)
    for K, S in ((full.max_neighbors, full.cell_capacity), (3, full.cell_capacity), (full.max_neighbors, 1)):
        ref = cuda_ext.cell_list(pos, s.grid, dom.length, cutoff, K, S, op=op, method="mirror")
        for method in ("auto", "sort"):
            got = cuda_ext.cell_list(pos, s.grid, dom.length, cutoff, K, S, op=op, method=method)
            for a, b in zip(ref, got):
                assert a.dtype == b.dtype and torch.equal(a, b), method


@pytest.mark.skipif(not CPU_EXT, reason="CPU build of the kernels disabled")
def test_method_is_checked():
    """A search's method must be one its backend has (before any work), and the op itself rejects
    an unknown one with a message naming the choices."""
    from torchsph import cuda_ext

    dom = make_domain(2, False)
    with pytest.raises(ValueError, match="methods auto, sort, mirror"):
        NeighborSearch(dom, 0.05, backend="cpp", method="staged")
    with pytest.raises(ValueError, match="methods auto"):
        NeighborSearch(dom, 0.05, backend="torch", method="sort")
    s = NeighborSearch(dom, 0.05, backend="cpp", method="mirror")
    assert s.update(torch.rand(50, 2), NeighborList(None, None, None, None, 8, 4)).idx.shape == (50, 8)
    with pytest.raises(RuntimeError, match="auto, sort or mirror"):
        cuda_ext.cell_list(torch.rand(50, 2), s.grid, dom.length, 0.05, 8, 4, op=cuda_ext.load(cpu_only=True),
                           method="staged")


KEY_WIDTH = r"""
#include <cstdio>
#include "neighbors.h"
using namespace torchsph_nbr;
int main() {
  // a linear 2D grid of 2^16 x 2^15 cells: 2^31 hashes, the last one 2^31 - 1 = INT32_MAX
  Grid<double> g{};
  g.shape[0] = int64_t(1) << 16;
  g.shape[1] = int64_t(1) << 15;
  const int64_t last[2] = {g.shape[0] - 1, g.shape[1] - 1};
  const uint64_t h = cell_hash<double, 2>(last, g);
  const int64_t n = g.shape[0] * g.shape[1];
  std::printf("%llu %d %d %d\n", (unsigned long long)h, (int)wide_keys(n), (int)wide_keys(n + 1),
              (int)(static_cast<int32_t>(static_cast<uint32_t>(h)) >= 0));
  return 0;
}
"""


@pytest.mark.skipif(shutil.which("c++") is None, reason="needs a C++ compiler")
def test_key_width_threshold(tmp_path):
    """The one key-width threshold of both builds (csrc/neighbors.h): 32-bit keys while every key
    fits a non-negative int32 (the dtype of the key tensors), i.e. up to 2^31 hashes; 64-bit keys
    beyond. Checked on the shared header itself, compiled alone: the last cell of a 2^31-cell grid
    hashes to 2^31 - 1, which an int32 holds as a non-negative number."""
    from torchsph.extensions import CSRC

    (tmp_path / "t.cpp").write_text(KEY_WIDTH)
    subprocess.run(["c++", "-std=c++17", "-O0", f"-I{CSRC}", str(tmp_path / "t.cpp"), "-o", str(tmp_path / "t")],
                   check=True, capture_output=True, timeout=120)
    out = subprocess.run([str(tmp_path / "t")], check=True, capture_output=True, text=True).stdout.split()
    assert out == [str(2**31 - 1), "0", "1", "1"]
