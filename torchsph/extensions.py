"""Building and loading torchsph's C++/CUDA extensions (``torchsph/csrc``), for every op alike.

An op is laid out as in pytorch/extension-cpp: ``<op>.cpp`` declares its schema
(``TORCH_LIBRARY_FRAGMENT``), ``<op>_cpu.cpp`` and ``<op>_cuda.cu`` implement it per device, and
``<op>.h`` holds the per-particle code both compile (``__host__ __device__`` under nvcc, plain
``inline`` under the C++ compiler), so that the CPU build runs the code the GPU runs.
``Extension`` names these files; ``load(ext, cuda)`` builds and loads one of two builds:

  cuda=False  schema + CPU file, ``-DTORCHSPH_CPU_ONLY``: ops in ``torch.ops.torchsph_cpu``;
  cuda=True   schema + CPU file + CUDA file, for sm_90 (H100/H200) and the arch of every visible
              device: ops in ``torch.ops.torchsph`` (CPU and CUDA kernels).

The two namespaces let both builds live in one process. Each build goes into its own folder
``$TORCHSPH_BUILD_DIR`` (default ``~/.cache/torchsph``) / ``<name>-<key>``, where the key is a
hash of everything the build depends on: the torch version, CPU or CUDA (version and arch list),
the compiler flags, and the name and bytes of every source and of every header they include
(``#include "..."``, followed recursively). Identical sources (in any checkout) reuse one build;
different sources never share or fight over a folder. The sources are copied into the folder
(``src/``) and compiled from there, so the build command does not depend on where the checkout
lies. Building and loading hold an OS file lock on the folder (``build_lock``).
"""
from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import os
import pathlib
import re
import sys
import threading
import time
import warnings

import torch

CSRC = pathlib.Path(__file__).resolve().parent / "csrc"
_LOCK = threading.Lock()
_LOADED: dict[tuple[str, bool], object] = {}
_INCLUDE = re.compile(r'^\s*#\s*include\s*"([^"]+)"', re.MULTILINE)


@dataclasses.dataclass(frozen=True)
class Extension:
    """One op's sources in ``folder`` (default ``torchsph/csrc``) and its compiler flags.

    name: library name of the CUDA build (the CPU build appends ``_cpu``); schema, cpu, cuda: the
    file names; cflags: C++ flags of both builds, cpu_only_cflags: added in the CPU-only build;
    cuda_cflags: nvcc flags."""

    name: str
    schema: str
    cpu: str
    cuda: str
    cflags: tuple[str, ...] = ("-O3",)
    cpu_only_cflags: tuple[str, ...] = ()
    cuda_cflags: tuple[str, ...] = ("-O3", "-lineinfo")
    folder: pathlib.Path = CSRC

    def library(self, cuda: bool) -> str:
        return self.name if cuda else f"{self.name}_cpu"

    def namespace(self, cuda: bool) -> str:
        """The ``torch.ops`` namespace the build registers its ops in."""
        return "torchsph" if cuda else "torchsph_cpu"

    def sources(self, cuda: bool) -> list[str]:
        return [self.schema, self.cpu] + ([self.cuda] if cuda else [])

    def files(self, cuda: bool) -> list[str]:
        """The sources and every local header they include (recursively), sorted by name."""
        todo, seen = list(self.sources(cuda)), set()
        while todo:
            name = todo.pop()
            if name in seen:
                continue
            seen.add(name)
            path = self.folder / name
            if not path.is_file():
                raise FileNotFoundError(f"extension {self.name}: {path} (a source or an included header) is missing")
            todo.extend(_INCLUDE.findall(path.read_text()))
        return sorted(seen)

    def flags(self, cuda: bool) -> dict:
        """The compiler flags of one build (keyword arguments of torch.utils.cpp_extension.load)."""
        cflags = list(self.cflags) + ([] if cuda else list(self.cpu_only_cflags) + ["-DTORCHSPH_CPU_ONLY=1"])
        return {"extra_cflags": cflags, "extra_cuda_cflags": list(self.cuda_cflags) if cuda else None,
                "with_cuda": cuda}


def build_key(ext: Extension, cuda: bool) -> str:
    """Hash (16 hex digits) of what the build of ``ext`` depends on: torch version, CPU or CUDA
    (CUDA version and arch list), flags, and the names and bytes of its sources and headers.
    Compiles nothing."""
    h = hashlib.sha256()
    target = f"cuda{torch.version.cuda}:{_arch_list()}" if cuda else "cpu"
    for part in (f"torch {torch.__version__}", target, repr(sorted(ext.flags(cuda).items()))):
        h.update(part.encode() + b"\0")
    for name in ext.files(cuda):
        data = (ext.folder / name).read_bytes()
        h.update(f"{name}\0{len(data)}\0".encode() + data)
    return h.hexdigest()[:16]


def build_root() -> pathlib.Path:
    """``$TORCHSPH_BUILD_DIR``, or ``~/.cache/torchsph``."""
    return pathlib.Path(os.environ.get("TORCHSPH_BUILD_DIR") or pathlib.Path.home() / ".cache" / "torchsph")


def build_directory(ext: Extension, cuda: bool) -> pathlib.Path:
    """The folder (created) where the ``cuda`` build of ``ext`` is built and cached:
    ``build_root() / <library>-<build_key>``. One folder per build: torch keeps one
    ``build.ninja`` and one ``lock`` per folder, so builds in separate folders run in parallel
    and never wait on each other."""
    path = build_root() / f"{ext.library(cuda)}-{build_key(ext, cuda)}"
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


def _arch_list() -> str:
    """TORCH_CUDA_ARCH_LIST of a CUDA build: the user's, else sm_90 and every visible device's arch."""
    if os.environ.get("TORCH_CUDA_ARCH_LIST"):
        return os.environ["TORCH_CUDA_ARCH_LIST"]
    archs = {(9, 0)}
    if torch.version.cuda is not None:
        for d in range(torch.cuda.device_count()):
            archs.add(tuple(torch.cuda.get_device_capability(d)))
    return ";".join(f"{a}.{b}" for a, b in sorted(archs))


@contextlib.contextmanager
def _cuda_arch_env():
    saved = os.environ.get("TORCH_CUDA_ARCH_LIST")
    os.environ["TORCH_CUDA_ARCH_LIST"] = _arch_list()
    try:
        yield
    finally:
        if saved is None:
            os.environ.pop("TORCH_CUDA_ARCH_LIST", None)


def _copy_sources(ext: Extension, cuda: bool, bdir: pathlib.Path) -> pathlib.Path:
    """The sources and headers in ``bdir/src`` (each rewritten only when it differs, atomically)."""
    src = bdir / "src"
    src.mkdir(exist_ok=True)
    for name in ext.files(cuda):
        data = (ext.folder / name).read_bytes()
        dst = src / name
        if not dst.is_file() or dst.read_bytes() != data:
            tmp = dst.with_name(dst.name + ".tmp")
            tmp.write_bytes(data)
            os.replace(tmp, dst)
    return src


def _build(ext: Extension, cuda: bool, bdir: pathlib.Path) -> None:
    from torch.utils.cpp_extension import load as cpp_load

    lib = ext.library(cuda)
    what = f"{'CUDA' if cuda else 'CPU'} extension {lib}"
    fresh = not any(bdir.glob(f"{lib}*.so")) and not any(bdir.glob(f"{lib}*.pyd"))
    verbose = os.environ.get("TORCHSPH_VERBOSE_BUILD", "") not in ("", "0")
    t0 = time.perf_counter()
    if fresh:
        print(f"torchsph: building the {what} in {bdir} (first use; minutes for CUDA)", file=sys.stderr, flush=True)
    with build_lock(bdir), (_cuda_arch_env() if cuda else contextlib.nullcontext()):
        src = _copy_sources(ext, cuda, bdir)
        flags = {k: v for k, v in ext.flags(cuda).items() if v is not None}
        cpp_load(name=lib, sources=[str(src / s) for s in ext.sources(cuda)], build_directory=str(bdir),
                 is_python_module=False, verbose=verbose, **flags)
    if fresh:
        print(f"torchsph: built the {what} in {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)


def load(ext: Extension, cuda: bool):
    """Build (once per folder, cached) and load one build of ``ext``; returns its ``torch.ops``
    namespace. RuntimeError (one sentence, the cause chained) when it cannot: ``cuda`` without a
    CUDA build of torch and a visible device, or a compiler/loader failure."""
    key = (ext.name, bool(cuda))
    ops = _LOADED.get(key)  # loaded: no lock (also what torch.compile traces inside a compiled step)
    if ops is not None:
        return ops
    with _LOCK:
        if key in _LOADED:
            return _LOADED[key]
        if cuda and (torch.version.cuda is None or not torch.cuda.is_available()):
            raise RuntimeError(f"The CUDA build of {ext.name} needs a CUDA build of PyTorch and a visible CUDA "
                               "device, and this process has neither.")
        bdir = build_directory(ext, cuda)
        try:
            _build(ext, cuda, bdir)
        except Exception as err:
            raise RuntimeError(f"Building the torchsph extension {ext.library(cuda)} in {bdir} failed "
                               f"({type(err).__name__}); rerun with TORCHSPH_VERBOSE_BUILD=1 to see the compiler "
                               "output.") from err
        ops = getattr(torch.ops, ext.namespace(cuda))
        _LOADED[key] = ops
        return ops


def profile_label(name: str):
    """``torch.profiler.record_function(name)`` around an op call in eager code; a no-op context
    inside a compiled region (dynamo would drop the label with a warning at every compile) or a
    CUDA-graph capture."""
    if torch.compiler.is_compiling() or (torch.cuda.is_initialized() and torch.cuda.is_current_stream_capturing()):
        return contextlib.nullcontext()
    return torch.profiler.record_function(name)


NEIGHBORS = Extension("torchsph_neighbors", "neighbors.cpp", "neighbors_cpu.cpp", "neighbors_cuda.cu",
                      cuda_cflags=("-O3", "--fmad=false", "-lineinfo"))
INTERACTIONS = Extension("torchsph_interactions", "interactions.cpp", "interactions_cpu.cpp", "interactions_cuda.cu",
                         cpu_only_cflags=("-fopenmp",))

__all__ = ["Extension", "NEIGHBORS", "INTERACTIONS", "build_key", "build_root", "build_directory", "build_lock",
           "load", "profile_label"]
