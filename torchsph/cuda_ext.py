"""The "cuda" neighbour backend: a thin typed wrapper over the ``torchsph::cell_list`` op.

The op (``csrc/neighbors.cpp`` declares it, ``csrc/neighbors_cuda.cu`` implements it) is built
with ``torch.utils.cpp_extension.load`` on first use, for sm_90 (H100/H200) and the arch of every
visible device, into ``$TORCHSPH_BUILD_DIR`` (default ``~/.cache/torchsph/<torch>-<cuda>``).
It hashes with one kernel, sorts with CUB's stable radix sort over the needed key bits only,
marks cell start/end where sorted keys change, and builds one neighbour row per thread; the
result equals the torch backend's (same order, same rows). Nothing falls back silently: without
CUDA, or when the build fails, ``register()`` raises a RuntimeError.

``load(cpu_only=True)`` builds the same source as plain C++ (namespace ``torchsph_cpu``, CPU
kernel only) so the kernel logic can be tested on a machine without a GPU.
"""
from __future__ import annotations

import contextlib
import os
import pathlib
import re
import sys
import threading
import time
import warnings

import torch

from .neighbors import register_backend

_CSRC = pathlib.Path(__file__).resolve().parent / "csrc"
_LOCK = threading.Lock()
_OPS: dict[bool, object] = {}
_FAKE_DONE: set[str] = set()


def build_directory(cpu_only: bool = False, name: str | None = None) -> pathlib.Path:
    """Where extension ``name`` (default: this module's neighbour extension for ``cpu_only``) is built
    and cached: ``$TORCHSPH_BUILD_DIR`` (or ``~/.cache/torchsph``) / torch version and CUDA-or-CPU /
    ``name``. One directory per extension: torch keeps one
    ``build.ninja`` and one ``lock`` per directory, so extensions in separate directories build in
    parallel (two processes) and never wait on each other."""
    base = os.environ.get("TORCHSPH_BUILD_DIR") or os.path.join(os.path.expanduser("~"), ".cache", "torchsph")
    tag = f"torch{torch.__version__}-" + ("cpu" if cpu_only else f"cu{torch.version.cuda}")
    name = _name(cpu_only) if name is None else name
    path = pathlib.Path(base) / re.sub(r"[^A-Za-z0-9_.-]", "_", tag) / re.sub(r"[^A-Za-z0-9_.-]", "_", name)
    path.mkdir(parents=True, exist_ok=True)
    return path


@contextlib.contextmanager
def build_lock(bdir: pathlib.Path, timeout_s: float | None = None):
    """Hold an OS file lock on ``bdir`` (``fcntl.flock``, which the kernel releases when its holder
    dies, however it dies) around a JIT build or load there.

    torch.utils.cpp_extension guards a build directory with a plain ``bdir/lock`` file (up to at
    least torch 2.13): a build that is killed (a time limit, the OOM killer, Ctrl-C) leaves the file
    behind, and from then on every load in that directory, even of a finished build, waits on it
    forever without a word (pytorch/pytorch#189245). Once this lock is held no torchsph process is
    building in ``bdir``, so a leftover ``lock`` is stale: it is removed, with a warning. Waiting for
    another process's build says so on stderr and gives up with a RuntimeError after ``timeout_s``
    (``$TORCHSPH_BUILD_LOCK_TIMEOUT``, default 3600 s). Without fcntl (Windows) it only yields."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX
        yield
        return
    if timeout_s is None:
        timeout_s = float(os.environ.get("TORCHSPH_BUILD_LOCK_TIMEOUT", "3600"))
    with open(bdir / "torchsph_build.lock", "a+") as f:
        t0, told = time.monotonic(), False
        while True:
            try:
                fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                waited = time.monotonic() - t0
                if waited > timeout_s:
                    raise RuntimeError(f"Waited {waited:.0f} s for another process building the torchsph "
                                       f"extensions in {bdir}; giving up (TORCHSPH_BUILD_LOCK_TIMEOUT).") from None
                if not told:
                    print(f"torchsph: another process is building in {bdir}; waiting for it", file=sys.stderr,
                          flush=True)
                    told = True
                time.sleep(0.2)
        try:
            stale = bdir / "lock"
            if stale.exists():
                warnings.warn(f"Removed the stale build lock {stale}, left by a torchsph build that was killed.",
                              RuntimeWarning, stacklevel=3)
                stale.unlink(missing_ok=True)
            yield
        finally:
            fcntl.flock(f.fileno(), fcntl.LOCK_UN)


@contextlib.contextmanager
def announced_build(bdir: pathlib.Path, name: str, what: str):
    """``build_lock`` plus a line on stderr when ``name`` has not been built in ``bdir`` yet (a CUDA
    build takes minutes) and another with the time it took."""
    fresh = not any(bdir.glob(f"{name}*.so")) and not any(bdir.glob(f"{name}*.pyd"))
    t0 = time.perf_counter()
    if fresh:
        print(f"torchsph: building the {what} in {bdir} (first use; minutes for CUDA)", file=sys.stderr, flush=True)
    with build_lock(bdir):
        yield
    if fresh:
        print(f"torchsph: built the {what} in {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)


def _arch_list() -> str:
    archs = {(9, 0)}
    for d in range(torch.cuda.device_count()):
        archs.add(tuple(torch.cuda.get_device_capability(d)))
    return ";".join(f"{a}.{b}" for a, b in sorted(archs))


@contextlib.contextmanager
def cuda_arch_env():
    """TORCH_CUDA_ARCH_LIST = sm_90 + the visible devices' archs while building (unless the user set it)."""
    saved = os.environ.get("TORCH_CUDA_ARCH_LIST")
    if not saved:
        os.environ["TORCH_CUDA_ARCH_LIST"] = _arch_list()
    try:
        yield
    finally:
        if not saved:
            os.environ.pop("TORCH_CUDA_ARCH_LIST", None)


def _fake_cell_list(pos, lo, cell_size, box, shape, periodic, morton_bits, num_hashes, rc2, K, S):
    n = pos.shape[0]
    return (pos.new_empty((n,), dtype=torch.int64), pos.new_empty((n, K), dtype=torch.int64),
            pos.new_empty((n,), dtype=torch.int64), pos.new_empty((), dtype=torch.bool))


def _name(cpu_only: bool) -> str:
    return "torchsph_neighbors_cpu" if cpu_only else "torchsph_neighbors"


def _build(cpu_only: bool) -> None:
    name = _name(cpu_only)
    bdir = build_directory(cpu_only)
    verbose = os.environ.get("TORCHSPH_VERBOSE_BUILD", "") not in ("", "0")
    decl = str(_CSRC / "neighbors.cpp")
    with announced_build(bdir, name, f"{'CPU' if cpu_only else 'CUDA'} neighbour extension"):
        _build_in(bdir, cpu_only, decl, verbose)


def _build_in(bdir: pathlib.Path, cpu_only: bool, decl: str, verbose: bool) -> None:
    from torch.utils.cpp_extension import load

    if cpu_only:
        # the .cu compiled as C++: copy it under a .cpp name (rewritten only when it changed)
        src = bdir / "neighbors_cpu_only.cpp"
        text = "#define TORCHSPH_CPU_ONLY 1\n" + (_CSRC / "neighbors_cuda.cu").read_text()
        if not src.exists() or src.read_text() != text:
            src.write_text(text)
        load(name="torchsph_neighbors_cpu", sources=[decl, str(src)], build_directory=str(bdir),
             extra_cflags=["-O3", "-DTORCHSPH_CPU_ONLY=1"], with_cuda=False, is_python_module=False,
             verbose=verbose)
        return
    with cuda_arch_env():
        load(name="torchsph_neighbors", sources=[decl, str(_CSRC / "neighbors_cuda.cu")],
             build_directory=str(bdir), extra_cflags=["-O3"],
             extra_cuda_cflags=["-O3", "--fmad=false", "-lineinfo"], with_cuda=True,
             is_python_module=False, verbose=verbose)


def load(cpu_only: bool = False):
    """Build (once, cached) and load the extension; returns the ``cell_list`` op overload packet."""
    op = _OPS.get(cpu_only)  # loaded: no lock (also what torch.compile traces inside a compiled step)
    if op is not None:
        return op
    with _LOCK:
        if cpu_only in _OPS:
            return _OPS[cpu_only]
        ns = "torchsph_cpu" if cpu_only else "torchsph"
        if not cpu_only and (torch.version.cuda is None or not torch.cuda.is_available()):
            raise RuntimeError("The 'cuda' neighbour backend needs a CUDA build of PyTorch and a visible "
                               "CUDA device, and this process has neither.")
        try:
            _build(cpu_only)
        except Exception as err:  # compiler or loader failure: one clear sentence, cause chained
            raise RuntimeError(f"Building the torchsph neighbour extension ({'CPU-only' if cpu_only else 'CUDA'}) "
                               f"in {build_directory(cpu_only)} failed ({type(err).__name__}); rerun with "
                               "TORCHSPH_VERBOSE_BUILD=1 to see the compiler output.") from err
        op = getattr(getattr(torch.ops, ns), "cell_list")
        if ns not in _FAKE_DONE:
            torch.library.register_fake(f"{ns}::cell_list", _fake_cell_list)
            _FAKE_DONE.add(ns)
        _OPS[cpu_only] = op
        return op


def cell_list(pos: torch.Tensor, grid, box, cutoff: float, K: int, S: int, *, op=None):
    """Call the op for a ``CellGrid`` and domain lengths ``box``: (order, idx, count, cell_overflow)."""
    op = load() if op is None else op
    return op(pos, [float(x) for x in grid.lo], [float(x) for x in grid.cell_size], [float(x) for x in box],
              [int(n) for n in grid.shape], [int(bool(p)) for p in grid.periodic],
              int(grid.morton_bits) if grid.hash == "morton" else 0, int(grid.num_hashes),
              float(cutoff) * float(cutoff), int(K), int(S))


def _cuda_backend(search, pos: torch.Tensor, K: int, S: int):
    if not pos.is_cuda:
        raise ValueError(f"the 'cuda' neighbour backend needs positions on a CUDA device, got {pos.device}")
    return cell_list(pos, search.grid, search.domain.length, search.cutoff, K, S)


def _cpu_kernel_backend(search, pos: torch.Tensor, K: int, S: int):
    """The CUDA kernels' code compiled for the CPU: the "cpp" backend (CPU tensors)."""
    if pos.is_cuda:
        raise ValueError("the 'cpp' neighbour backend needs CPU tensors; use 'cuda' on GPUs")
    return cell_list(pos, search.grid, search.domain.length, search.cutoff, K, S, op=load(cpu_only=True))


def register() -> None:
    """Build/load the extension and register the "cuda" backend; RuntimeError when impossible."""
    load()
    register_backend("cuda", _cuda_backend)


def register_cpp() -> None:
    """Build/load the CPU build and register the "cpp" backend; RuntimeError when impossible."""
    load(cpu_only=True)
    register_backend("cpp", _cpu_kernel_backend)


__all__ = ["build_directory", "load", "cell_list", "register", "register_cpp"]
