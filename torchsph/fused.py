"""Fused interactions: the weakly-compressible terms of a scene in one pass per particle.

``solver.interactions``:
  pairs   the composable pair-sum path (torchsph.terms: one tensor expression per term, summed
          over the dense (N, K) neighbour layout), which every scene can use;
  fused   one C++/CUDA kernel (csrc/interactions.cu) that walks each particle's neighbour row
          once and sums Continuity, PressureGradient, ArtificialViscosity, DensityDiffusion,
          InternalEnergy (with its AV heating) and TensileCorrection (with its work in de/dt when
          the state carries an internal energy), whichever the scene declares (Continuity and
          PressureGradient with or without kernel-gradient correction, under either of its guards;
          different guards in the two terms raise), plus a second pass for
          the Adami wall pressure; Gravity, StartupDamping and BeamDeposition (no pair sum) are
          added on top. AmbientSpray (torchsph.spray) is evaluated in the same pass: its extra
          viscosity (the sound speeds ``cs_spray``) and, on request, the support moment of every
          particle (``FusedWCSPH.__call__``). Same formulas as the pair path; tests/test_fused.py checks agreement.
          The energy, artificial-stress, corrected-continuity and spray terms live in other
          compiled variants of the row code, and de/dt and the moment are only allocated when
          asked for: a scene without them runs the code it ran before.
          A scene with any other term (LaminarViscosity, ArtificialConductivity, ...), or a
          boundary other than AdamiWalls, raises.
  auto    fused where the scene's terms are all covered, pairs otherwise (the default).

The ops (``csrc/interactions.cpp``: schema; ``interactions_cpu.cpp``, ``interactions_cuda.cu``
over the shared row code of ``interactions.h``) are built on first use with torchsph.extensions
(the CPU-only build on machines without CUDA, the CPU + CUDA build for sm_90 and the visible
GPUs otherwise). A failed build raises under ``fused`` and, under ``auto``, warns once and uses
the pair path. ``FusedWCSPH.threads_per_row`` (1, 2, 4, 8, 16; default 1) sets how many threads
of the CUDA kernels share one neighbour row (the CPU walks each row whole).
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass, field

import torch

from . import extensions
from .extensions import INTERACTIONS
from .sources import BeamDeposition
from .spray import AmbientSpray
from .state import Rates
from .terms import (ArtificialViscosity, Continuity, DensityDiffusion, Gravity, InternalEnergy, PressureGradient,
                    StartupDamping, TensileCorrection)
from .walls import AdamiWalls

CONTINUITY, PRESSURE, AV, AV_WALLS, DD, DD_HYDRO, KGC, DD_LOCAL = 1, 2, 4, 8, 16, 32, 64, 128
ENERGY, ENERGY_AV, TENSILE, TENSILE_ENERGY, KGC_CONT = 256, 512, 1024, 2048, 4096
KGC_EIG = 8192  # the "eigenvalue" guard of the kernel-gradient correction (else the "trace" guard)
SPRAY_AV, MOMENT = 16384, 32768  # torchsph.spray: the extra viscosity (cs_spray, alpha_spray); the support moment
THERMO_TERMS = ENERGY | ENERGY_AV | TENSILE | TENSILE_ENERGY  # compiled in only where a scene has them
ENERGY_OUT = ENERGY | ENERGY_AV | TENSILE_ENERGY  # the flags that make de/dt
KERNEL_IDS = {"cubic_spline": 0, "wendland_c2": 1}
SUPPORTED = (Continuity, PressureGradient, ArtificialViscosity, DensityDiffusion, InternalEnergy, TensileCorrection,
             Gravity, StartupDamping, BeamDeposition, AmbientSpray)  # AmbientSpray: Solver.step_on_list
_FAKE_DONE: set[str] = set()


def _fake_rates(pos, vel, rho, p, cs, m, ptype, idx, box, periodic, kernel, h, flags, alpha, beta, eps, delta, c0,
                rho0, gravity, tc_epsilon=0.0, tc_n=4, tc_w_dp=1.0, threads_per_row=1, cs_spray=None, alpha_spray=0.0):
    n = rho.shape[0]
    return (torch.empty_like(rho), torch.empty_like(pos), rho.new_empty(n if flags & ENERGY_OUT else 0),
            rho.new_empty(n if flags & MOMENT else 0))


def _fake_wall(pos, rho, p, ptype, idx, box, periodic, kernel, h, gravity, threads_per_row=1):
    return torch.empty_like(rho)


def load(cuda: bool | None = None):
    """Build (once, cached) and load the extension; returns the op namespace (``wcsph_rates``,
    ``adami_wall_pressure``). ``cuda`` None: the CUDA build when this torch has CUDA and a device."""
    if cuda is None:
        cuda = torch.version.cuda is not None and torch.cuda.is_available()
    try:
        ops = extensions.load(INTERACTIONS, cuda=cuda)
    except RuntimeError as err:
        raise RuntimeError(f"The torchsph interaction extension ({'CUDA' if cuda else 'CPU'}) cannot be used: {err} "
                           "Or use solver.interactions=pairs.") from err
    ns = INTERACTIONS.namespace(cuda)
    if ns not in _FAKE_DONE:
        torch.library.register_fake(f"{ns}::wcsph_rates", _fake_rates)
        torch.library.register_fake(f"{ns}::adami_wall_pressure", _fake_wall)
        _FAKE_DONE.add(ns)
    return ops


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
    tc_epsilon: float = 0.0  # TensileCorrection: epsilon, exponent n, W(dp) (1/m^d)
    tc_n: int = 4
    tc_w_dp: float = 1.0
    gravity: tuple | None = None  # the Gravity term's g (added to dv/dt), None without it
    damping: StartupDamping | None = None  # added to dv/dt like gravity (no pair sum)
    sources: tuple = ()  # pointwise rate terms (BeamDeposition), added on top (no pair sum)
    walls: AdamiWalls | None = None
    threads_per_row: int = 1  # threads of the CUDA kernels per neighbour row: 1, 2, 4, 8 or 16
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
    def from_scene(cls, scene, kernel_name: str, h: float, threads_per_row: int = 1) -> "FusedWCSPH":
        dim = scene.dim
        if threads_per_row not in (1, 2, 4, 8, 16):
            raise ValueError(f"threads_per_row of the fused kernels must be 1, 2, 4, 8 or 16, got {threads_per_row!r}")
        if kernel_name not in KERNEL_IDS:
            raise UnsupportedScene(f"the fused kernel knows kernels {sorted(KERNEL_IDS)}, not {kernel_name!r}")
        kw = {"flags": 0, "kernel": KERNEL_IDS[kernel_name], "h": float(h), "box": tuple(scene.domain.length),
              "periodic": tuple(int(bool(p)) for p in scene.domain.periodic), "dd_gravity": (0.0,) * dim,
              "threads_per_row": int(threads_per_row)}
        seen = set()
        guards = {t.correction_guard for t in scene.terms
                  if isinstance(t, (Continuity, PressureGradient)) and t.kernel_correction}
        if len(guards) > 1:
            raise UnsupportedScene(f"scene {scene.name!r}: Continuity and PressureGradient correct the kernel "
                                   f"gradient with different guards ({', '.join(sorted(guards))}), which the fused "
                                   "kernel (one moment matrix per particle) does not cover")
        if guards == {"eigenvalue"}:
            kw["flags"] |= KGC_EIG
        for term in scene.terms:
            kind = type(term)
            if kind not in SUPPORTED:
                raise UnsupportedScene(f"scene {scene.name!r} uses {kind.__name__}, which the fused kernel does not "
                                       f"cover (it covers {', '.join(t.__name__ for t in SUPPORTED)})")
            if kind in seen:
                raise UnsupportedScene(f"scene {scene.name!r} declares {kind.__name__} twice")
            seen.add(kind)
            if kind is Continuity:
                kw["flags"] |= CONTINUITY | (KGC_CONT if term.kernel_correction else 0)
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
            elif kind is InternalEnergy:
                kw["flags"] |= ENERGY
            elif kind is TensileCorrection:
                kw["flags"] |= TENSILE
                kw.update(tc_epsilon=float(term.epsilon), tc_n=int(term.n), tc_w_dp=float(term.w_dp))
            elif kind is Gravity:
                kw["gravity"] = tuple(float(x) for x in term.g)
            elif kind is StartupDamping:
                kw["damping"] = term
            elif kind is BeamDeposition:
                kw["sources"] = kw.get("sources", ()) + (term,)
        by_kind = {type(t): t for t in scene.terms}
        heat = by_kind.get(InternalEnergy)
        if heat is not None and (heat.alpha or heat.beta):
            # the AV heating uses the kernel's one Pi_ij: the ArtificialViscosity term's, when there is one
            visc = by_kind.get(ArtificialViscosity)
            if visc is not None and (visc.alpha, visc.beta, visc.walls) != (heat.alpha, heat.beta, heat.walls):
                raise UnsupportedScene(f"scene {scene.name!r}: the AV heating of InternalEnergy (alpha={heat.alpha}, "
                                       f"beta={heat.beta}, walls={heat.walls}) differs from ArtificialViscosity "
                                       f"(alpha={visc.alpha}, beta={visc.beta}, walls={visc.walls}), which the "
                                       "fused kernel does not cover")
            kw["flags"] |= ENERGY_AV | (AV_WALLS if heat.walls else 0)
            kw.update(alpha=float(heat.alpha), beta=float(heat.beta))
        b = scene.boundary
        if b is not None:
            if type(b) is not AdamiWalls:
                raise UnsupportedScene(f"scene {scene.name!r} uses the boundary {type(b).__name__}, which the fused "
                                       "kernel does not cover (it covers AdamiWalls)")
            kw["walls"] = b
        return cls(**kw)

    def support_moment(self, s, nbrs, ops):
        """torchsph.spray.support_moment (N,) of state ``s`` as it stands (no wall pressure set), by
        a pass of the kernel with the moment alone (0 on wall rows)."""
        d = s.pos.shape[1]
        with extensions.profile_label("torchsph.interactions.fused"):
            return ops.wcsph_rates(s.pos, s.vel, s.rho, s.p, s.cs, s.m, s.ptype, nbrs.idx, list(self.box),
                                   list(self.periodic), self.kernel, self.h, MOMENT, 0.0, 0.0, 0.01, 0.0, 0.0, 0.0,
                                   [0.0] * d, 0.0, 4, 1.0, self.threads_per_row)[3]

    def __call__(self, s, nbrs, ops, t=None, cs_spray=None, alpha_spray: float = 0.0, moment: bool = False):
        """(state with the wall pressure set, Rates) for state ``s`` on neighbour list ``nbrs`` at
        stage time ``t`` (s; only StartupDamping and BeamDeposition read it). AmbientSpray in the
        same pass: ``cs_spray`` (N,) (AmbientSpray.sound_speed_of_pairs) adds its extra viscosity
        of Monaghan alpha ``alpha_spray`` to dv/dt; ``moment``: (state, Rates, m) with m (N,) the
        support moment (torchsph.spray.support_moment) of the state the terms see (0 on wall rows)."""
        idx = nbrs.idx
        flags = self.flags
        if flags & TENSILE and s.e is not None:
            flags |= TENSILE_ENERGY  # as TensileCorrection: its work in de/dt when the state has e
        if cs_spray is not None and alpha_spray:
            flags |= SPRAY_AV
        if moment:
            flags |= MOMENT
        with extensions.profile_label("torchsph.interactions.fused"):
            if self.walls is not None:
                p_w = ops.adami_wall_pressure(s.pos, s.rho, s.p, s.ptype, idx, list(self.box), list(self.periodic),
                                              self.kernel, self.h, [float(x) for x in self.walls.gravity],
                                              self.threads_per_row)
                s = self.walls.finish(s, p_w)
            drho, dv, de, mom = ops.wcsph_rates(s.pos, s.vel, s.rho, s.p, s.cs, s.m, s.ptype, idx, list(self.box),
                                                list(self.periodic), self.kernel, self.h, flags, self.alpha,
                                                self.beta, 0.01, self.delta, self.c0, self.rho0,
                                                list(self.dd_gravity), self.tc_epsilon, self.tc_n, self.tc_w_dp,
                                                self.threads_per_row, cs_spray if flags & SPRAY_AV else None,
                                                float(alpha_spray))
        if self.gravity is not None:
            dv = dv + (torch.tensor(self.gravity, dtype=dv.dtype, device=dv.device)
                       if torch.compiler.is_compiling() else self.gravity_tensor(dv))
        if self.damping is not None:
            dv = dv + self.damping.dv_dt(s.vel, t)
        rates = Rates(drho if flags & (CONTINUITY | DD) else None, dv, de if flags & ENERGY_OUT else None)
        for term in self.sources:
            rates = rates + term(s, None, t)
        return (s, rates, mom) if moment else (s, rates)


def resolve(mode: str, scene, kernel_name: str, h: float, device: torch.device, threads_per_row: int = 1):
    """(FusedWCSPH, ops, reason) for solver.interactions = fused | auto when it applies, else
    (None, None, reason); ``reason`` says in a few words why that path was taken."""
    if mode not in ("auto", "fused", "pairs"):
        raise ValueError(f"solver.interactions must be auto, fused or pairs, got {mode!r}")
    if mode == "pairs":
        return None, None, "solver.interactions=pairs"
    try:
        fused = FusedWCSPH.from_scene(scene, kernel_name, h, threads_per_row)
    except UnsupportedScene as err:
        if mode == "fused":
            raise
        return None, None, str(err)
    cuda = device.type == "cuda"
    try:
        ops = load(cuda=cuda)
    except RuntimeError as err:
        if mode == "fused":
            raise
        warnings.warn(f"{err} Using solver.interactions=pairs.", RuntimeWarning, stacklevel=2)
        return None, None, f"the fused extension cannot be built ({str(err).strip().splitlines()[0]})"
    return fused, ops, "the scene's terms are all covered by the fused kernel" if mode == "auto" else \
        "solver.interactions=fused"
