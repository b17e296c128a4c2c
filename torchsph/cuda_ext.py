"""The "cuda" and "cpp" neighbour backends: a thin typed wrapper over the ``cell_list`` op.

The op (``csrc/neighbors.cpp`` declares it; ``neighbors_cpu.cpp`` and ``neighbors_cuda.cu``
implement it over the shared per-particle code of ``neighbors.h``) is built with
``torchsph.extensions`` on first use. On CUDA devices it hashes with one kernel, sorts with CUB's
stable radix sort over the needed key bits only, marks cell start/end where sorted keys change,
and builds one neighbour row per thread; on the CPU a counting sort and per-cell stencils give the
same result. Both equal the torch backend's (same order, same rows). Nothing falls back silently:
without CUDA, or when the build fails, ``load`` raises a RuntimeError.

``load(cpu_only=True)`` is the CPU-only build (``torch.ops.torchsph_cpu``), which the "cpp"
backend uses on CPU tensors; ``load()`` the CPU + CUDA build (``torch.ops.torchsph``).
torchsph.neighbors picks the backends up from here (``backend(name)``); this module imports
nothing from it.
"""
from __future__ import annotations

import pathlib

import torch

from . import extensions
from .extensions import NEIGHBORS

_FAKE_DONE: set[str] = set()


def _fake_cell_list(pos, lo, cell_size, box, shape, periodic, morton_bits, num_hashes, rc2, K, S, method="auto"):
    n = pos.shape[0]
    return (pos.new_empty((n,), dtype=torch.int64), pos.new_empty((n, K), dtype=torch.int64),
            pos.new_empty((n,), dtype=torch.int64), pos.new_empty((), dtype=torch.bool))


def build_directory(cpu_only: bool = False) -> pathlib.Path:
    """Where the CPU-only (``cpu_only``) or CPU + CUDA build of the op is built and cached."""
    return extensions.build_directory(NEIGHBORS, cuda=not cpu_only)


def load(cpu_only: bool = False):
    """Build (once, cached) and load the extension; returns the ``cell_list`` op overload packet."""
    ns = NEIGHBORS.namespace(not cpu_only)
    try:
        ops = extensions.load(NEIGHBORS, cuda=not cpu_only)
    except RuntimeError as err:
        raise RuntimeError(f"The torchsph neighbour extension ({'CPU-only' if cpu_only else 'CUDA'}) cannot be "
                           f"used: {err}") from err
    if ns not in _FAKE_DONE:
        torch.library.register_fake(f"{ns}::cell_list", _fake_cell_list)
        _FAKE_DONE.add(ns)
    return ops.cell_list


def cell_list(pos: torch.Tensor, grid, box, cutoff: float, K: int, S: int, *, op=None, method: str = "auto"):
    """Call the op for a ``CellGrid`` and domain lengths ``box``: (order, idx, count, cell_overflow).
    ``method``: the op's implementation path (same results; see ``NeighborSearch``)."""
    op = load() if op is None else op
    with extensions.profile_label("torchsph.neighbors.cell_list"):
        return op(pos, [float(x) for x in grid.lo], [float(x) for x in grid.cell_size], [float(x) for x in box],
                  [int(n) for n in grid.shape], [int(bool(p)) for p in grid.periodic],
                  int(grid.morton_bits) if grid.hash == "morton" else 0, int(grid.num_hashes),
                  float(cutoff) * float(cutoff), int(K), int(S), method)


def cuda_backend(search, pos: torch.Tensor, K: int, S: int):
    """The "cuda" backend (NeighborSearch contract): the op's CUDA kernels, CUDA tensors."""
    if not pos.is_cuda:
        raise ValueError(f"the 'cuda' neighbour backend needs positions on a CUDA device, got {pos.device}")
    return cell_list(pos, search.grid, search.domain.length, search.cutoff, K, S, method=search.method)


def cpp_backend(search, pos: torch.Tensor, K: int, S: int):
    """The "cpp" backend: the op's CPU-only build (the kernels' per-particle code, CPU tensors)."""
    if pos.is_cuda:
        raise ValueError("the 'cpp' neighbour backend needs CPU tensors; use 'cuda' on GPUs")
    return cell_list(pos, search.grid, search.domain.length, search.cutoff, K, S, op=load(cpu_only=True),
                     method=search.method)


_cpu_kernel_backend = cpp_backend  # the name tests/gpu/gpu_check_neighbors.py registers


def backend(name: str):
    """The backend function for ``name`` ("cuda" or "cpp"), its op built and loaded; RuntimeError
    when impossible."""
    if name == "cuda":
        load()
        return cuda_backend
    if name == "cpp":
        load(cpu_only=True)
        return cpp_backend
    raise ValueError(f"torchsph.cuda_ext has the backends 'cuda' and 'cpp', not {name!r}")


def register() -> None:
    """Build and load the CUDA op, so that ``NeighborSearch(backend="cuda")`` runs; RuntimeError
    when impossible."""
    load()


def register_cpp() -> None:
    """Build and load the CPU-only op, so that ``NeighborSearch(backend="cpp")`` runs."""
    load(cpu_only=True)


__all__ = ["build_directory", "load", "cell_list", "cuda_backend", "cpp_backend", "backend", "register",
           "register_cpp"]
