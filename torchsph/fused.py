"""Fused interactions: the weakly-compressible terms of a scene in one pass per particle.

``solver.interactions``:
  pairs   the composable pair-sum path (torchsph.terms: one tensor expression per term, summed
          over the dense (N, K) neighbour layout), which every scene can use;
  fused   one C++/CUDA kernel (csrc/interactions.cu) that walks each particle's neighbour row
          once and sums Continuity, PressureGradient, ArtificialViscosity and DensityDiffusion
          (whichever the scene declares; PressureGradient with or without kernel-gradient
          correction), plus a second pass for the Adami wall pressure; Gravity and StartupDamping
          are added on top. Same formulas as the pair path; tests/test_fused.py checks agreement.
          A scene with any other term (energy, viscosity, tensile correction, ...) raises.
  auto    fused where the scene's terms are all covered, pairs otherwise (the default).

The extension is built on first use with torch.utils.cpp_extension (CPU build on machines
without CUDA, CUDA + CPU build for sm_90 and the visible GPUs otherwise), cached next to the
neighbour extension (``$TORCHSPH_BUILD_DIR``). A failed build raises under ``fused`` and, under
``auto``, warns once and uses the pair path.
"""
from __future__ import annotations

import os
import threading
import warnings
from dataclasses import dataclass, field

import torch

from .cuda_ext import _CSRC, announced_build, build_directory, cuda_arch_env
from .state import Rates
from .terms import ArtificialViscosity, Continuity, DensityDiffusion, Gravity, PressureGradient, StartupDamping
from .walls import AdamiWalls

CONTINUITY, PRESSURE, AV, AV_WALLS, DD, DD_HYDRO, KGC, DD_LOCAL = 1, 2, 4, 8, 16, 32, 64, 128
KERNEL_IDS = {"cubic_spline": 0, "wendland_c2": 1}
SUPPORTED = (Continuity, PressureGradient, ArtificialViscosity, DensityDiffusion, Gravity, StartupDamping)
_LOCK = threading.Lock()
_OPS: dict[bool, object] = {}


def _fake_rates(pos, vel, rho, p, cs, m, ptype, idx, box, periodic, kernel, h, flags, alpha, beta, eps, delta, c0,
                rho0, gravity):
    return torch.empty_like(rho), torch.empty_like(pos)


def _fake_wall(pos, rho, p, ptype, idx, box, periodic, kernel, h, gravity):
    return torch.empty_like(rho)


def load(cuda: bool | None = None):
    """Build (once, cached) and load the extension; returns the op namespace (``wcsph_rates``,
    ``adami_wall_pressure``). ``cuda`` None: the CUDA build when this torch has CUDA and a device."""
    if cuda is None:
        cuda = torch.version.cuda is not None and torch.cuda.is_available()
    with _LOCK:
        if cuda in _OPS:
            return _OPS[cuda]
        name = "torchsph_interactions" if cuda else "torchsph_interactions_cpu"
        bdir = build_directory(cpu_only=not cuda, name=name)
        verbose = os.environ.get("TORCHSPH_VERBOSE_BUILD", "") not in ("", "0")
        decl = str(_CSRC / "interactions.cpp")
        try:
            with announced_build(bdir, name, f"{'CUDA' if cuda else 'CPU'} interaction extension"):
                _build(bdir, cuda, decl, verbose)
        except Exception as err:
            raise RuntimeError(f"Building the torchsph interaction extension ({'CUDA' if cuda else 'CPU'}) in {bdir} "
                               f"failed ({type(err).__name__}); rerun with TORCHSPH_VERBOSE_BUILD=1 to see the "
                               "compiler output, or use solver.interactions=pairs.") from err
        ns = "torchsph" if cuda else "torchsph_cpu"
        lib = getattr(torch.ops, ns)
        torch.library.register_fake(f"{ns}::wcsph_rates", _fake_rates)
        torch.library.register_fake(f"{ns}::adami_wall_pressure", _fake_wall)
        _OPS[cuda] = lib
        return lib


def _build(bdir, cuda: bool, decl: str, verbose: bool) -> None:
    from torch.utils.cpp_extension import load as cpp_load

    if cuda:
        with cuda_arch_env():
            cpp_load(name="torchsph_interactions", sources=[decl, str(_CSRC / "interactions.cu")],
                     build_directory=str(bdir), extra_cflags=["-O3"],
                     extra_cuda_cflags=["-O3", "-lineinfo"], with_cuda=True, is_python_module=False,
                     verbose=verbose)
    else:
        src = bdir / "interactions_cpu_only.cpp"
        text = "#define TORCHSPH_CPU_ONLY 1\n" + (_CSRC / "interactions.cu").read_text()
        if not src.exists() or src.read_text() != text:
            src.write_text(text)
        cpp_load(name="torchsph_interactions_cpu", sources=[decl, str(src)], build_directory=str(bdir),
                 extra_cflags=["-O3", "-DTORCHSPH_CPU_ONLY=1", "-fopenmp"], with_cuda=False,
                 is_python_module=False, verbose=verbose)


class UnsupportedScene(ValueError):
    """The scene uses a term the fused kernel does not cover."""


@dataclass(frozen=True)
class FusedWCSPH:
    """The fused right-hand side of a scene: flags and coefficients read off its term list."""

    flags: int
    kernel: int
    h: float
    box: tuple
    periodic: tuple
    alpha: float = 0.0
    beta: float = 0.0
    delta: float = 0.0
    c0: float = 0.0
    rho0: float = 0.0
    dd_gravity: tuple = ()
    gravity: tuple | None = None  # the Gravity term's g (added to dv/dt), None without it
    damping: StartupDamping | None = None  # added to dv/dt like gravity (no pair sum)
    walls: AdamiWalls | None = None
    _g: dict = field(default_factory=dict, repr=False, compare=False)  # gravity on each (dtype, device)

    def gravity_tensor(self, like: torch.Tensor) -> torch.Tensor:
        """The Gravity term's g as a device tensor, made once per (dtype, device): no host-to-device
        copy per stage (and none inside a CUDA-graph capture)."""
        key = (like.dtype, like.device)
        g = self._g.get(key)
        if g is None:
            g = self._g[key] = torch.tensor(self.gravity, dtype=like.dtype, device=like.device)
        return g

    @classmethod
    def from_scene(cls, scene, kernel_name: str, h: float) -> "FusedWCSPH":
        dim = scene.dim
        if kernel_name not in KERNEL_IDS:
            raise UnsupportedScene(f"the fused kernel knows kernels {sorted(KERNEL_IDS)}, not {kernel_name!r}")
        kw = {"flags": 0, "kernel": KERNEL_IDS[kernel_name], "h": float(h), "box": tuple(scene.domain.length),
              "periodic": tuple(int(bool(p)) for p in scene.domain.periodic), "dd_gravity": (0.0,) * dim}
        seen = set()
        for term in scene.terms:
            kind = type(term)
            if kind not in SUPPORTED:
                raise UnsupportedScene(f"scene {scene.name!r} uses {kind.__name__}, which the fused kernel does not "
                                       f"cover (it covers {', '.join(t.__name__ for t in SUPPORTED)})")
            if kind in seen:
                raise UnsupportedScene(f"scene {scene.name!r} declares {kind.__name__} twice")
            seen.add(kind)
            if kind is Continuity:
                kw["flags"] |= CONTINUITY
            elif kind is PressureGradient:
                kw["flags"] |= PRESSURE | (KGC if term.kernel_correction else 0)
            elif kind is ArtificialViscosity:
                kw["flags"] |= AV | (AV_WALLS if term.walls else 0)
                kw.update(alpha=float(term.alpha), beta=float(term.beta))
            elif kind is DensityDiffusion:
                kw["flags"] |= DD
                kw.update(delta=float(term.delta), c0=float(term.c0), rho0=float(term.rho0))
                if term.gravity is not None:
                    kw["flags"] |= DD_HYDRO | (DD_LOCAL if term.hydrostatic == "local" else 0)
                    kw["dd_gravity"] = tuple(float(x) for x in term.gravity)
            elif kind is Gravity:
                kw["gravity"] = tuple(float(x) for x in term.g)
            elif kind is StartupDamping:
                kw["damping"] = term
        b = scene.boundary
        if b is not None:
            if type(b) is not AdamiWalls:
                raise UnsupportedScene(f"scene {scene.name!r} uses the boundary {type(b).__name__}, which the fused "
                                       "kernel does not cover (it covers AdamiWalls)")
            kw["walls"] = b
        return cls(**kw)

    def __call__(self, s, nbrs, ops, t=None):
        """(state with the wall pressure set, Rates) for state ``s`` on neighbour list ``nbrs`` at
        stage time ``t`` (s; only StartupDamping reads it)."""
        idx = nbrs.idx
        if self.walls is not None:
            p_w = ops.adami_wall_pressure(s.pos, s.rho, s.p, s.ptype, idx, list(self.box), list(self.periodic),
                                          self.kernel, self.h, [float(x) for x in self.walls.gravity])
            s = self.walls.finish(s, p_w)
        drho, dv = ops.wcsph_rates(s.pos, s.vel, s.rho, s.p, s.cs, s.m, s.ptype, idx, list(self.box),
                                   list(self.periodic), self.kernel, self.h, self.flags, self.alpha, self.beta, 0.01,
                                   self.delta, self.c0, self.rho0, list(self.dd_gravity))
        if self.gravity is not None:
            dv = dv + (torch.tensor(self.gravity, dtype=dv.dtype, device=dv.device)
                       if torch.compiler.is_compiling() else self.gravity_tensor(dv))
        if self.damping is not None:
            dv = dv + self.damping.dv_dt(s.vel, t)
        return s, Rates(drho if self.flags & (CONTINUITY | DD) else None, dv)


def resolve(mode: str, scene, kernel_name: str, h: float, device: torch.device):
    """(FusedWCSPH, ops) for solver.interactions = fused | auto when it applies, else (None, None)."""
    if mode not in ("auto", "fused", "pairs"):
        raise ValueError(f"solver.interactions must be auto, fused or pairs, got {mode!r}")
    if mode == "pairs":
        return None, None
    try:
        fused = FusedWCSPH.from_scene(scene, kernel_name, h)
    except UnsupportedScene:
        if mode == "fused":
            raise
        return None, None
    cuda = device.type == "cuda"
    try:
        ops = load(cuda=cuda)
    except RuntimeError as err:
        if mode == "fused":
            raise
        warnings.warn(f"{err} Using solver.interactions=pairs.", RuntimeWarning, stacklevel=2)
        return None, None
    return fused, ops
