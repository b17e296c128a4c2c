"""The time-step loop, on the device.

Inside the loop there is no host synchronisation: the time t, the time step dt, the step count
and the error flags are device tensors. The host looks at them once per chunk of steps (at an
output frame, or every ``run.sync_every`` steps), reading one small tensor. The time step is
clipped so that frames land exactly on their times (steps after that have dt = 0 and are not
counted).

Error flags (bits, OR-ed over the chunk on the device):
  NAN       a position, velocity, density or pressure is NaN or infinite
  OVERFLOW  the neighbour list or a cell overflowed its capacity (handled: grow and redo)
  SKIN      a particle moved more than half the neighbour skin since the last rebuild (handled:
            the skin is doubled and the chunk redone)
  DENSITY   a fluid density left ``run.density_bounds`` * rho0
  LOST      a fluid particle left the domain box
"""
from __future__ import annotations

import math
import time as _time
import warnings
from dataclasses import dataclass, fields

import torch

from .integrators import make_integrator
from .kernels import make_kernel
from .neighbors import NeighborList, NeighborSearch
from .state import FLUID, ParticleState
from .terms import make_pairs

NAN, OVERFLOW, SKIN, DENSITY, LOST = 1, 2, 4, 8, 16
FLAG_NAMES = {NAN: "NaN or infinite values", OVERFLOW: "neighbour-list overflow", SKIN: "neighbour skin exceeded",
              DENSITY: "density out of bounds", LOST: "particles left the domain"}
RECOVERABLE = OVERFLOW | SKIN


class SimulationError(RuntimeError):
    """The run stopped on a blow-up; ``message`` is one line for the user."""


@dataclass
class Carry:
    """Scalars of the loop, all device tensors: t, dt (float64, s), step (int64), flags (int64),
    amax (max |dv/dt| of the last step, m/s^2), bad_step (first step that raised a flag)."""

    t: torch.Tensor
    dt: torch.Tensor
    step: torch.Tensor
    flags: torch.Tensor
    amax: torch.Tensor
    bad_step: torch.Tensor

    def clone(self) -> "Carry":
        return Carry(*(x.clone() for x in (self.t, self.dt, self.step, self.flags, self.amax, self.bad_step)))


def resolve_backend(name: str, device: torch.device) -> str:
    """solver.neighbors=auto: the "cuda" extension on GPUs; on CPUs its kernels compiled as C++
    ("cpp", ~16x faster than the pure-torch backend), or "torch" with a warning when that cannot
    be built (no compiler)."""
    if name == "auto":
        if device.type == "cuda":
            return "cuda"
        from .neighbors import get_backend

        try:
            get_backend("cpp")
            return "cpp"
        except RuntimeError as err:
            warnings.warn(f"{err} Using solver.neighbors=torch.", RuntimeWarning, stacklevel=2)
            return "torch"
    return name


def resolve_compile(value, device: torch.device) -> bool:
    """solver.compile: true/false, or "auto" (on for CUDA devices, off on CPUs: there the C++
    backend's compile time (tens of seconds) only pays off for long runs)."""
    if value in (None, "auto"):
        return device.type == "cuda"
    if isinstance(value, str):
        if value.lower() in ("true", "on", "1"):
            return True
        if value.lower() in ("false", "off", "0", "none"):
            return False
        raise ValueError(f"solver.compile must be true, false or auto, got {value!r}")
    return bool(value)


def resolve_cuda_graphs(value, device: torch.device, compiled: bool) -> bool:
    """solver.cuda_graphs: true/false or None/"auto" (on for CUDA devices when compiled). Asking for
    graphs where they cannot run raises; nothing falls back silently."""
    if value in (None, "auto"):
        return device.type == "cuda" and compiled
    on = value if isinstance(value, bool) else str(value).lower() in ("true", "on", "1")
    if on and device.type != "cuda":
        raise ValueError("solver.cuda_graphs=true needs device=cuda")
    if on and not compiled:
        raise ValueError("solver.cuda_graphs=true needs solver.compile=true (eager terms build constant "
                         "tensors from the host, which a CUDA graph capture forbids)")
    return on


def resolve_compile_scope(value, compiled: bool, use_graphs: bool, fused: bool) -> str:
    """solver.compile_scope: "rhs", "step" or "auto". auto is "step" where a whole step is one
    CUDA graph on the fused kernels (compiled, graphs on, interactions=fused), where removing the
    eager launches between the kernels is what pays; otherwise "rhs" (the pair path would inline
    three right-hand sides into one long compile, and without graphs nothing is saved)."""
    scope = "auto" if value is None else str(value)
    if scope not in ("rhs", "step", "auto"):
        raise ValueError(f"solver.compile_scope must be rhs, step or auto, got {scope!r}")
    if scope == "auto":
        return "step" if (compiled and use_graphs and fused) else "rhs"
    return scope


class _DirectReplay:
    """Stands in for a captured CUDA graph: replaying it calls the body."""

    def __init__(self, body):
        self.replay = body


def replay_graphs_by_direct_calls(setattr_=setattr) -> None:
    """Run the CUDA-graph path (static buffers, packing, rebuild handling) without capturing
    anything: each 'graph' replays by calling its body. This lets the path run on a CPU (tests) and
    lets a profiler see a body's work one operation at a time (scripts/count_step_kernels.py).
    setattr_: pass pytest's monkeypatch.setattr to undo it after a test."""
    setattr_(_Graphs, "_capture", lambda self, body, warmup=2: _DirectReplay(body))
    setattr_(torch.cuda, "graph_pool_handle", lambda: None)


class _Graphs:
    """CUDA-graph execution of Solver.step on static buffers (one set per particle count and
    neighbour capacity).

    Static buffers: F (N, nf) packs pos, vel, rho, p, cs, m[, e]; ptype, pid, idx (N, K), ref (N, d);
    Cf = [t, dt, amax] float64, Ci = [step, flags, bad_step] int64, t_stop. Graph ``core`` advances
    the buffers by one step in place; graph ``rebuild`` (captured only for the capturable "cuda"
    neighbour backend, run eagerly otherwise) wraps, rebuilds the list and reorders the buffers.
    Every step returns *copies* (one clone of F and of the carry; the list, ptype, pid and ref
    also on rebuild steps), so what the Runner keeps (its redo snapshot) is never overwritten.
    Inputs that are the objects this class returned last are not copied back in.
    """

    def __init__(self, sol: "Solver", s: ParticleState, nbrs):
        self.sol = sol
        dev, dt = s.pos.device, s.pos.dtype
        N, d = s.pos.shape
        self.N, self.d, self.K, self.S = N, d, nbrs.max_neighbors, nbrs.cell_capacity
        self.has_e = s.e is not None
        nf = 2 * d + 4 + int(self.has_e)
        self.F = torch.zeros((N, nf), dtype=dt, device=dev)
        self.ptype = torch.zeros(N, dtype=s.ptype.dtype, device=dev)
        self.pid = torch.zeros(N, dtype=torch.int64, device=dev)
        self.idx = torch.zeros((N, self.K), dtype=torch.int64, device=dev)
        self.count = torch.zeros(N, dtype=torch.int64, device=dev)
        self.overflow = torch.zeros((), dtype=torch.bool, device=dev)
        self.order = torch.zeros(N, dtype=torch.int64, device=dev)
        self.ref = torch.zeros((N, d), dtype=dt, device=dev)
        self.Cf = torch.zeros(3, dtype=torch.float64, device=dev)
        self.Ci = torch.zeros(3, dtype=torch.int64, device=dev)
        self.t_stop = torch.zeros((), dtype=torch.float64, device=dev)
        self.last = {}
        self.pool = torch.cuda.graph_pool_handle()
        self.g_core = None
        self.g_both = None  # rebuild + step in one graph (one replay on rebuild steps)
        self._live = None
        self._live_out = False
        self._core_run, self._both_run = self._core_body, self._both_body
        if sol.compiled and sol.compile_scope == "step":  # the bodies, packing included, compiled whole
            self._core_run = torch.compile(self._core_body, dynamic=False, fullgraph=True)
            self._both_run = torch.compile(self._both_body, dynamic=False, fullgraph=True)

    def matches(self, s, nbrs) -> bool:
        return (s.pos.shape == (self.N, self.d) and nbrs.max_neighbors == self.K and nbrs.cell_capacity == self.S
                and (s.e is not None) == self.has_e and s.pos.dtype == self.F.dtype)

    # -- views of the packed state ------------------------------------------------------------
    def state_of(self, F, ptype, pid) -> ParticleState:
        d = self.d
        return ParticleState(pos=F[:, 0:d], vel=F[:, d:2 * d], rho=F[:, 2 * d], p=F[:, 2 * d + 1],
                             cs=F[:, 2 * d + 2], m=F[:, 2 * d + 3], ptype=ptype, pid=pid,
                             e=F[:, 2 * d + 4] if self.has_e else None)

    def _store_state(self, s: ParticleState) -> None:
        cols = [s.pos, s.vel, s.rho[:, None], s.p[:, None], s.cs[:, None], s.m[:, None]]
        if self.has_e:
            cols.append(s.e[:, None])
        self.F.copy_(torch.cat(cols, 1))

    # -- in / out -------------------------------------------------------------------------------
    def load(self, s, nbrs, ref_pos, carry, t_stop) -> None:
        L = self.last
        if not (s.pos is L.get("pos") and s.vel is L.get("vel") and s.rho is L.get("rho") and s.p is L.get("p")
                and s.cs is L.get("cs") and s.m is L.get("m") and s.e is L.get("e")):
            self._store_state(s)
        for name, buf in (("ptype", self.ptype), ("pid", self.pid)):
            if getattr(s, name) is not L.get(name):
                buf.copy_(getattr(s, name))
        if nbrs.idx is not L.get("idx"):
            self.idx.copy_(nbrs.idx)
            self.count.copy_(nbrs.count)
            self.overflow.copy_(nbrs.overflow)
            self.order.copy_(nbrs.order)
        if ref_pos is not L.get("ref"):
            self.ref.copy_(ref_pos)
        if not (carry.t is L.get("t") and carry.dt is L.get("dt") and carry.amax is L.get("amax")):
            self.Cf.copy_(torch.stack([carry.t.double(), carry.dt.double(), carry.amax.double()]))
        if not (carry.step is L.get("step") and carry.flags is L.get("flags") and carry.bad_step is L.get("bad_step")):
            self.Ci.copy_(torch.stack([carry.step, carry.flags, carry.bad_step]).to(torch.int64))
        if t_stop is not L.get("t_stop"):
            self.t_stop.copy_(t_stop)
            L["t_stop"] = t_stop

    def live_views(self):
        """The static buffers as a (state, list, ref, carry) tuple, made once: what a step returns
        with ``live=True``. Valid until the next replay, which overwrites them in place."""
        if self._live is None:
            s = self.state_of(self.F, self.ptype, self.pid)
            nb = NeighborList(self.idx, self.count, self.overflow, self.order, self.K, self.S)
            carry = Carry(t=self.Cf[0], dt=self.Cf[1], step=self.Ci[0], flags=self.Ci[1], amax=self.Cf[2],
                          bad_step=self.Ci[2])
            self._live = (s, nb, self.ref, carry)
        return self._live

    def _remember(self, s, nb, ref, carry) -> None:
        L = self.last
        for name in ("pos", "vel", "rho", "p", "cs", "m", "e", "ptype", "pid"):
            L[name] = getattr(s, name)
        L["nbrs"], L["idx"], L["ref"] = nb, nb.idx, ref
        L.update(t=carry.t, dt=carry.dt, amax=carry.amax, step=carry.step, flags=carry.flags, bad_step=carry.bad_step)

    def outputs(self, rebuilt: bool, live: bool = False):
        if live:
            out = self.live_views()
            self._remember(*out)
            self._live_out = True
            return out
        if self._live_out:  # the last outputs were the buffers themselves: copy everything
            rebuilt, self._live_out = True, False
        L = self.last
        F = self.F.clone()
        s_views = self.state_of(F, None, None)
        if rebuilt or "ptype" not in L:
            L["ptype"], L["pid"] = self.ptype.clone(), self.pid.clone()
            L["ref"] = self.ref.clone()
            L["nbrs"] = NeighborList(self.idx.clone(), self.count.clone(), self.overflow.clone(), self.order.clone(),
                                     self.K, self.S)
            L["idx"] = L["nbrs"].idx
        s = s_views.replace(ptype=L["ptype"], pid=L["pid"])
        Cf, Ci = self.Cf.clone(), self.Ci.clone()
        carry = Carry(t=Cf[0], dt=Cf[1], step=Ci[0], flags=Ci[1], amax=Cf[2], bad_step=Ci[2])
        out = (s, L["nbrs"], L["ref"], carry)
        self._remember(*out)
        return out

    # -- the two step parts on the static buffers ----------------------------------------------
    def _rebuild_body(self) -> None:
        sol = self.sol
        s = self.state_of(self.F, self.ptype, self.pid)
        pos = sol._wrap(s.pos)
        nb = sol.search.update(pos, NeighborList(None, None, None, None, self.K, self.S))
        o = nb.order
        F2 = torch.cat([pos, self.F[:, self.d:]], 1)
        self.F.copy_(F2[o])
        self.ptype.copy_(self.ptype[o])
        self.pid.copy_(self.pid[o])
        self.idx.copy_(nb.idx)
        self.count.copy_(nb.count)
        self.overflow.copy_(nb.overflow)
        self.order.copy_(o)
        self.ref.copy_(self.F[:, 0:self.d])
        self.Ci[1:2].copy_(self.Ci[1:2] | torch.where(nb.overflow, OVERFLOW, 0))

    def _core_body(self) -> None:
        # the raw step (Solver._core): under compile_scope=step this whole body is what is compiled
        sol = self.sol
        s = self.state_of(self.F, self.ptype, self.pid)
        nbrs = NeighborList(self.idx, self.count, self.overflow, self.order, self.K, self.S)
        carry = Carry(t=self.Cf[0], dt=self.Cf[1], step=self.Ci[0], flags=self.Ci[1], amax=self.Cf[2],
                      bad_step=self.Ci[2])
        s_new, c = sol._core(s, nbrs, self.ref, carry, self.t_stop)
        cols = [s_new.pos, s_new.vel, s_new.rho[:, None], s_new.p[:, None], s_new.cs[:, None], s_new.m[:, None]]
        if self.has_e:
            cols.append(s_new.e[:, None])
        Fn = torch.cat(cols, 1)
        Cfn = torch.stack([c.t, c.dt, c.amax.double()])
        Cin = torch.stack([c.step, c.flags, c.bad_step])
        self.F.copy_(Fn)
        self.Cf.copy_(Cfn)
        self.Ci.copy_(Cin)

    def _capture(self, body, warmup: int = 2):
        saved = [b.clone() for b in (self.F, self.ptype, self.pid, self.idx, self.count, self.overflow, self.order,
                                     self.ref, self.Cf, self.Ci)]
        side = torch.cuda.Stream()
        side.wait_stream(torch.cuda.current_stream())
        with torch.cuda.stream(side):
            for _ in range(warmup):
                body()
        torch.cuda.current_stream().wait_stream(side)
        g = torch.cuda.CUDAGraph()
        with torch.cuda.graph(g, pool=self.pool):
            body()
        for b, v in zip((self.F, self.ptype, self.pid, self.idx, self.count, self.overflow, self.order, self.ref,
                         self.Cf, self.Ci), saved):
            b.copy_(v)
        return g

    def _both_body(self) -> None:
        self._rebuild_body()
        self._core_body()

    def step(self, s, nbrs, ref_pos, carry, t_stop, rebuild: bool, live: bool = False):
        self.load(s, nbrs, ref_pos, carry, t_stop)
        if rebuild and self.sol.graph_rebuild:
            if self.g_both is None:
                try:
                    self.g_both = self._capture(self._both_run)
                except Exception as err:
                    raise RuntimeError(f"capturing the neighbour rebuild ({self.sol.backend} backend) in a CUDA "
                                       "graph failed; set solver.graph_rebuild=false to rebuild eagerly "
                                       "between graph replays") from err
            self.g_both.replay()
            return self.outputs(rebuild, live)
        if rebuild:
            self._rebuild_body()
        if self.g_core is None:
            self.g_core = self._capture(self._core_run)
        self.g_core.replay()
        return self.outputs(rebuild, live)


class Solver:
    """Right-hand side, integrator and time-step control of one scene on one device.

    Execution paths (all the same arithmetic; ``tests/test_performance_paths.py`` checks they agree):
      eager          plain torch ops (solver.compile=false)
      compiled       torch.compile (inductor: fused C++/OpenMP loops on CPUs, fused Triton kernels
                     on GPUs) of the right-hand side and of the stage update (solver.compile=true)
      CUDA graphs    the compiled step captured once and replayed (solver.cuda_graphs, default on
                     for compiled CUDA runs): one launch per step, which is what small N needs.
    """

    def __init__(self, scene, solver_cfg, device="cpu", dtype=torch.float32, density_bounds=(0.5, 2.0)):
        self.scene = scene
        self.cfg = solver_cfg
        # kernel tails produce subnormal floats; on x86 CPUs they cost ~100x per operation
        torch.set_flush_denormal(True)
        self.device = torch.device(device)
        self.dtype = dtype
        self.kernel = make_kernel(solver_cfg.kernel, scene.dim)
        self.h = solver_cfg.h_over_dx * scene.dx
        self.integrate, self.stages = make_integrator(solver_cfg.integrator)
        self.backend = resolve_backend(solver_cfg.neighbors, self.device)
        self.skin = solver_cfg.skin * self.h
        self.density_bounds = density_bounds
        self._make_search()
        self.compiled = resolve_compile(getattr(solver_cfg, "compile", False), self.device)
        self.use_graphs = resolve_cuda_graphs(getattr(solver_cfg, "cuda_graphs", None), self.device, self.compiled)
        # the "cuda" neighbour op has no host sync and can sit inside a graph; the torch backend
        # (bincount sizes its output on the host) rebuilds eagerly between graph replays
        self.graph_rebuild = self.use_graphs and self.backend == "cuda" and \
            bool(getattr(solver_cfg, "graph_rebuild", True))
        self._consts = {}
        from .fused import resolve as resolve_fused

        self.fused, self._fused_ops = resolve_fused(str(getattr(solver_cfg, "interactions", "pairs")), scene,
                                                    solver_cfg.kernel, self.h, self.device)
        self.interactions = "fused" if self.fused is not None else "pairs"
        self.rhs_fn = self._rhs
        self._advance = self.advance
        self._wrap = self.scene.domain.wrap
        if self.compiled:
            # every Solver adds guard entries to the same code objects (one per scene/size); the
            # default limit (8) would make later solvers fall back to eager silently
            for key in ("cache_size_limit", "recompile_limit", "accumulated_cache_size_limit",
                        "accumulated_recompile_limit"):
                if hasattr(torch._dynamo.config, key):
                    setattr(torch._dynamo.config, key, max(getattr(torch._dynamo.config, key), 512))
            self.rhs_fn = torch.compile(self._rhs, dynamic=False, fullgraph=True)
            self._advance = torch.compile(self.advance, dynamic=False, fullgraph=True)
            if self.scene.domain.any_periodic:
                self._wrap = torch.compile(self.scene.domain.wrap, dynamic=False, fullgraph=True)
        # compile scope "step": the whole step as one compiled graph -- dt, RK stages, checks and
        # carry update, and under CUDA graphs also the rebuild (wrap, list, reorder) and the
        # packing into the static buffers -- so that inductor fuses the many small elementwise
        # ops and reductions that run eagerly under "rhs" (about 140 kernels per step on a GPU,
        # the per-step floor at small N); longer compile. "rhs": right-hand side and stage update only.
        self.compile_scope = resolve_compile_scope(getattr(solver_cfg, "compile_scope", "rhs"), self.compiled,
                                                   self.use_graphs, self.fused is not None)
        self._core_fn = self._core
        if self.compiled and self.compile_scope == "step":
            # one compiled region, not nested ones: the parts run raw inside it
            self.rhs_fn, self._advance, self._wrap = self._rhs, self.advance, self.scene.domain.wrap
            self._core_fn = torch.compile(self._core, dynamic=False, fullgraph=True)
        self._graphs = None

    def _make_search(self):
        cutoff = self.kernel.support * self.h + self.skin
        self.search = NeighborSearch(self.scene.domain, cutoff, self.backend, self.cfg.cell_hash,
                                     self.cfg.neighbor_safety)
        self._graphs = None  # capacities or cutoff changed: recapture

    def _const(self, name, values, dtype=None):
        """Small constant tensors on the device, made once (no host->device copy per step, which a
        CUDA graph capture would forbid)."""
        key = (name, dtype)
        c = self._consts.get(key)
        if c is None:
            c = torch.tensor(values, dtype=dtype, device=self.device)
            self._consts[key] = c
        return c

    # -- physics ------------------------------------------------------------------------------
    def _rhs(self, s: ParticleState, t, nbrs):
        if self.fused is not None:
            return self.fused(s, nbrs, self._fused_ops, t)
        pr = make_pairs(s.pos, nbrs, self.kernel, self.h, self.scene.domain)
        if self.scene.boundary is not None:
            s = self.scene.boundary(s, pr)
        rates = None
        for term in self.scene.terms:
            r = term(s, pr, t)
            rates = r if rates is None else rates + r
        return s, rates

    def advance(self, s: ParticleState, r, dt) -> ParticleState:
        """s + dt * L(s) for fluid particles, then the EOS."""
        fluid = (s.ptype == FLUID).to(s.rho.dtype)
        dtf = dt.to(s.rho.dtype) * fluid
        ch = {"pos": s.pos + dtf[:, None] * s.vel}
        ch["vel"] = s.vel + dtf[:, None] * r.dv_dt if r.dv_dt is not None else s.vel
        ch["rho"] = s.rho + dtf * r.drho_dt if r.drho_dt is not None else s.rho
        e = s.e
        if e is not None and r.de_dt is not None:
            e = e + dtf * r.de_dt
        ch["e"] = e
        ch["p"] = self.scene.eos.pressure(ch["rho"], e)
        ch["cs"] = self.scene.eos.sound_speed(ch["rho"], e)
        return s.replace(**ch)

    def apply_eos(self, s: ParticleState) -> ParticleState:
        """p and c from rho (and e): the EOS after an integrator's blend of stages (the density
        clamped first to the EOS's ``rho_min`` where it has one)."""
        rho_min = getattr(self.scene.eos, "rho_min", None)
        if rho_min is not None:
            s = s.replace(rho=s.rho.clamp(min=rho_min))
        return s.replace(p=self.scene.eos.pressure(s.rho, s.e), cs=self.scene.eos.sound_speed(s.rho, s.e))

    def stable_dt(self, s: ParticleState, amax: torch.Tensor) -> torch.Tensor:
        """min of CFL (c + |v|), force and viscous limits (s), float64 device scalar."""
        fluid = s.ptype == FLUID
        zero = torch.zeros((), dtype=s.rho.dtype, device=s.rho.device)
        vmax = torch.where(fluid, torch.linalg.vector_norm(s.vel, dim=1), zero).max()
        cmax = torch.where(fluid, s.cs, zero).max()
        dt = self.cfg.cfl * self.h / (cmax + vmax).double()
        dt = torch.minimum(dt, self.cfg.force_cfl * torch.sqrt(self.h / amax.double().clamp(min=1e-30)))
        if self.scene.nu > 0:
            dt = dt.clamp(max=self.cfg.viscous_cfl * self.h**2 / self.scene.nu)
        return dt

    def check(self, s: ParticleState) -> torch.Tensor:
        """Error bits of a state (device int64 scalar, no sync)."""
        fluid = s.ptype == FLUID
        finite = torch.isfinite(s.pos).all() & torch.isfinite(s.vel).all() & torch.isfinite(s.rho).all() \
            & torch.isfinite(s.p).all()
        flags = torch.where(finite, 0, NAN)
        lo, hi = self.density_bounds
        rr = s.rho / self.scene.rho0
        bad_rho = (fluid & ((rr < lo) | (rr > hi))).any()
        flags = flags | torch.where(bad_rho, DENSITY, 0)
        dom = self.scene.domain
        lo_t = self._const("lo", dom.lo, s.pos.dtype)
        hi_t = self._const("hi", dom.hi, s.pos.dtype)
        per = self._const("per", dom.periodic)
        out = (((s.pos < lo_t) | (s.pos > hi_t)) & ~per).any(1) & fluid
        return flags | torch.where(out.any(), LOST, 0)

    def count_bad(self, s: ParticleState, flags: int) -> int:
        """Number of particles responsible for the flags (host side, after a stop)."""
        fluid = s.ptype == FLUID
        bad = torch.zeros_like(fluid)
        if flags & NAN:
            bad |= ~(torch.isfinite(s.pos).all(1) & torch.isfinite(s.vel).all(1) & torch.isfinite(s.rho))
        if flags & DENSITY:
            rr = s.rho / self.scene.rho0
            bad |= fluid & ((rr < self.density_bounds[0]) | (rr > self.density_bounds[1]))
        if flags & LOST:
            dom = self.scene.domain
            lo_t = torch.tensor(dom.lo, dtype=s.pos.dtype, device=s.pos.device)
            hi_t = torch.tensor(dom.hi, dtype=s.pos.dtype, device=s.pos.device)
            bad |= ((s.pos < lo_t) | (s.pos > hi_t)).any(1) & fluid
        return int(bad.sum())

    # -- state preparation -------------------------------------------------------------------
    def initial_state(self) -> ParticleState:
        return self.scene.state.to(self.device, self.dtype)

    def allocate(self, s: ParticleState):
        nbrs = self.search.allocate(s.pos, self.cfg.max_neighbors)
        return nbrs

    def initial_carry(self, s: ParticleState, nbrs, t0: float = 0.0, step0: int = 0) -> Carry:
        s = s.permute(nbrs.order)
        s, r = self.rhs_fn(s, torch.tensor(t0, dtype=torch.float64, device=self.device), nbrs)
        amax = self._amax(s, r)
        dev = self.device
        z = torch.zeros((), dtype=torch.int64, device=dev)
        c = Carry(t=torch.tensor(t0, dtype=torch.float64, device=dev), dt=torch.zeros((), dtype=torch.float64, device=dev),
                  step=z + step0, flags=z.clone(), amax=amax, bad_step=z - 1)
        c.dt = self.time_step(s, c)
        return c

    def _amax(self, s, r) -> torch.Tensor:
        """max |dv/dt| over fluid particles, float64 device scalar."""
        fluid = s.ptype == FLUID
        a = torch.linalg.vector_norm(r.dv_dt, dim=1) if r.dv_dt is not None else torch.zeros_like(s.rho)
        return torch.where(fluid, a, torch.zeros_like(a)).max().double()

    def time_step(self, s, carry) -> torch.Tensor:
        if self.cfg.dt is not None:
            return self._const("dt_fixed", self.cfg.dt, torch.float64)
        return self.stable_dt(s, carry.amax)

    # -- one step --------------------------------------------------------------------------
    def step(self, s: ParticleState, nbrs, ref_pos, carry: Carry, t_stop: torch.Tensor, rebuild: bool,
             live: bool = False):
        """One time step towards t_stop; returns (s, nbrs, ref_pos, carry). No host sync.

        With CUDA graphs the step is one graph replay on static buffers; the returned tensors are
        fresh copies, safe to keep, unless ``live``: then they are the static buffers themselves
        (no copy at all), which the next step overwrites. A loop that passes each step's outputs
        to the next step runs live and calls ``own`` on what it keeps."""
        if self.use_graphs:
            g = self._graphs
            if g is None or not g.matches(s, nbrs):
                g = self._graphs = _Graphs(self, s, nbrs)
            return g.step(s, nbrs, ref_pos, carry, t_stop, rebuild, live)
        if rebuild:
            s = s.replace(pos=self._wrap(s.pos))
            nbrs = self.search.update(s.pos, nbrs)
            s = s.permute(nbrs.order)
            ref_pos = s.pos
            carry = Carry(carry.t, carry.dt, carry.step, carry.flags | torch.where(nbrs.overflow, OVERFLOW, 0),
                          carry.amax, carry.bad_step)
        s_new, new = self._core_fn(s, nbrs, ref_pos, carry, t_stop)
        return s_new, nbrs, ref_pos, new

    def own(self, s: ParticleState, nbrs, ref_pos, carry: Carry):
        """Copies of what a ``live`` step returned (unchanged when it returned copies already)."""
        g = self._graphs
        if g is not None and g._live_out and s is g._live[0]:
            return g.outputs(True)
        return s, nbrs, ref_pos, carry

    def _core(self, s: ParticleState, nbrs, ref_pos, carry: Carry, t_stop: torch.Tensor):
        """The step on a fixed neighbour list: dt, the integrator's stages, checks, carry update."""
        flags = carry.flags
        dt_stab = self.time_step(s, carry)
        remaining = (t_stop - carry.t).clamp(min=0.0)
        last = dt_stab >= remaining
        dt = torch.minimum(dt_stab, remaining)

        def rhs(st, t):
            return self.rhs_fn(st, t, nbrs)

        s_new, r0 = self.integrate(rhs, self._advance, s, carry.t, dt, self.apply_eos)
        moved = dt > 0
        disp = self.scene.domain.displacement(s_new.pos - ref_pos)
        skin_bad = (disp * disp).sum(1).max() > (0.5 * self.skin) ** 2
        flags = flags | self.check(s_new) | torch.where(skin_bad, SKIN, 0)
        bad_step = torch.where((flags != 0) & (carry.bad_step < 0), carry.step, carry.bad_step)
        new = Carry(t=torch.where(last, t_stop, carry.t + dt), dt=torch.where(moved, dt_stab, carry.dt),
                    step=carry.step + moved.to(torch.int64), flags=flags,
                    amax=torch.where(moved, self._amax(s, r0), carry.amax.double()), bad_step=bad_step)
        return s_new, new

    def grow(self, s: ParticleState, nbrs, flags: int):
        """After a recoverable flag: enlarge the neighbour capacity or the skin."""
        if flags & SKIN:
            self.skin = max(2.0 * self.skin, 0.05 * self.h)
            self._make_search()
            return self.search.allocate(s.pos, nbrs.max_neighbors, nbrs.cell_capacity)
        return self.search.grow(nbrs, s.pos)


class Runner:
    """Drives a Solver from frame to frame: chunks of steps on the device, one host check each.

    The host state (``t``, ``dt``, ``step_count``, ``steps_run``) mirrors the device carry after
    every chunk. ``checkpoint_state`` / ``restore`` capture and reinstate everything the loop
    depends on (state in the current sorted order, neighbour list and capacities, reference
    positions, carry, skin, counters), so a restored run continues bit for bit.
    """

    MAX_REGROWTHS = 20  # per frame

    def __init__(self, solver: Solver, sync_every: int = 0, max_steps: int | None = None):
        self.solver = solver
        self.sync_every = sync_every
        self.max_steps = max_steps
        self.steps_run = 0  # loop iterations (for rebuild_every)
        self.wall = 0.0
        self.regrowths = 0  # total over the run
        self.last_good = None  # after a SimulationError: the state at the start of the failed frame

    def start(self, s: ParticleState | None = None, t0: float = 0.0, step0: int = 0):
        sol = self.solver
        s = sol.initial_state() if s is None else s
        self.nbrs = sol.allocate(s)
        self.carry = sol.initial_carry(s, self.nbrs, t0, step0)
        self.s = s.permute(self.nbrs.order)
        self.ref_pos = self.s.pos
        host = torch.stack([self.carry.t, self.carry.dt]).cpu().tolist()
        self.t, self.dt = host
        self.step_count = step0
        return self

    def check_fixed_dt(self) -> None:
        """Raise ValueError when a fixed solver.dt exceeds the stability limit of the initial state."""
        sol = self.solver
        if sol.cfg.dt is None:
            return
        limit = float(sol.stable_dt(self.s, self.carry.amax))
        if sol.cfg.dt > limit:
            raise ValueError(f"solver.dt={sol.cfg.dt:g} s is above the stability limit {limit:.3g} s "
                             f"(CFL {sol.cfg.cfl}, force criterion); lower it or use adaptive steps (solver.dt=null)")

    def _snapshot(self):
        return (self.s, self.nbrs, self.ref_pos, self.carry.clone(), self.t, self.dt, self.step_count,
                self.steps_run, self.solver.skin)

    def advance_to(self, t_target: float, on_sync=None):
        """Run until t == t_target (exactly). Recovers from overflow by growing and redoing."""
        sol = self.solver
        snapshot = self._snapshot()
        regrowths = 0
        t_stop = torch.tensor(t_target, dtype=torch.float64, device=sol.device)
        t0 = _time.perf_counter()
        while self.t < t_target:
            n = max(1, int(math.ceil((t_target - self.t) / max(self.dt, 1e-300) * (1 - 1e-9))))
            if self.sync_every:
                n = min(n, self.sync_every)
            if self.max_steps is not None:
                n = max(1, min(n, self.max_steps - self.step_count))
            s, nbrs, ref, carry = self.s, self.nbrs, self.ref_pos, self.carry
            for _ in range(n):
                rebuild = self.steps_run % sol.cfg.rebuild_every == 0
                s, nbrs, ref, carry = sol.step(s, nbrs, ref, carry, t_stop, rebuild, live=True)
                self.steps_run += 1
            s, nbrs, ref, carry = sol.own(s, nbrs, ref, carry)
            host = torch.stack([carry.t, carry.dt, carry.step.double(), carry.flags.double(),
                                carry.bad_step.double()]).cpu().tolist()
            flags = int(host[3])
            if flags & RECOVERABLE and not flags & ~RECOVERABLE:
                if regrowths >= self.MAX_REGROWTHS:
                    self.last_good = snapshot
                    self.wall += _time.perf_counter() - t0
                    what = " and ".join(v for k, v in FLAG_NAMES.items() if flags & k)
                    raise SimulationError(
                        f"{what} persists after {regrowths} regrowths (capacity {nbrs.max_neighbors} neighbours, "
                        f"{nbrs.cell_capacity} per cell) at step {int(host[4]) + 1} between t={snapshot[4]:.6g} s "
                        f"and t={host[0]:.6g} s, {s.n} particles")
                # restore the frame's start state, enlarge the buffers, redo
                (self.s, self.nbrs, self.ref_pos, c, self.t, self.dt, self.step_count, self.steps_run, _) = snapshot
                self.carry = c.clone()
                self.nbrs = sol.grow(self.s, self.nbrs, flags)
                self.s = self.s.permute(self.nbrs.order)
                self.ref_pos = self.s.pos
                self.regrowths += 1
                regrowths += 1
                continue
            if flags:
                names = ", ".join(v for k, v in FLAG_NAMES.items() if flags & k)
                nbad = sol.count_bad(s, flags)
                self.last_good = snapshot
                self.wall += _time.perf_counter() - t0
                raise SimulationError(f"blow-up: {names} at step {int(host[4]) + 1} between t={snapshot[4]:.6g} s "
                                      f"and t={host[0]:.6g} s, {nbad} of {s.n} particles affected")
            self.s, self.nbrs, self.ref_pos, self.carry = s, nbrs, ref, carry
            self.t, self.dt, self.step_count = host[0], host[1], int(host[2])
            if on_sync is not None:
                on_sync(self)
            if self.max_steps is not None and self.step_count >= self.max_steps:
                break
        self.wall += _time.perf_counter() - t0
        return self

    def frame_state(self) -> ParticleState:
        """The current state in original particle order."""
        return self.s.in_original_order()

    # -- checkpoints (host side; see torchsph.checkpoint for the file format) ---------------
    def checkpoint_state(self, last_good: bool = False) -> dict:
        """Everything the loop depends on, as CPU tensors and plain numbers (the current state, or
        with ``last_good`` the state at the start of the frame that failed)."""
        snap = self.last_good if last_good else self._snapshot()
        if snap is None:
            raise ValueError("no last good state to save")
        s, nbrs, ref_pos, carry, t, dt, step_count, steps_run, skin = snap

        def cpu(x):
            return None if x is None else x.detach().cpu().clone()

        return {
            "state": {f.name: cpu(getattr(s, f.name)) for f in fields(s)},
            "nbrs": {"idx": cpu(nbrs.idx), "count": cpu(nbrs.count), "overflow": cpu(nbrs.overflow),
                     "order": cpu(nbrs.order), "max_neighbors": int(nbrs.max_neighbors),
                     "cell_capacity": int(nbrs.cell_capacity)},
            "ref_pos": cpu(ref_pos),
            "carry": {k: cpu(getattr(carry, k)) for k in ("t", "dt", "step", "flags", "amax", "bad_step")},
            "host": {"t": float(t), "dt": float(dt), "step_count": int(step_count), "steps_run": int(steps_run),
                     "skin": float(skin), "regrowths": int(self.regrowths)},
        }

    def restore(self, d: dict) -> "Runner":
        """Reinstate a ``checkpoint_state`` dict (instead of ``start``)."""
        sol = self.solver
        dev = sol.device

        def put(x):
            return None if x is None else x.to(dev)

        host = d["host"]
        if float(host["skin"]) != sol.skin:  # the skin was enlarged during the first part of the run
            sol.skin = float(host["skin"])
            sol._make_search()
        self.s = ParticleState(**{k: put(v) for k, v in d["state"].items()})
        nb = d["nbrs"]
        self.nbrs = NeighborList(put(nb["idx"]), put(nb["count"]), put(nb["overflow"]), put(nb["order"]),
                                 int(nb["max_neighbors"]), int(nb["cell_capacity"]))
        self.ref_pos = put(d["ref_pos"])
        self.carry = Carry(**{k: put(v) for k, v in d["carry"].items()})
        self.t, self.dt = float(host["t"]), float(host["dt"])
        self.step_count, self.steps_run = int(host["step_count"]), int(host["steps_run"])
        self.regrowths = int(host.get("regrowths", 0))
        return self
