"""CUDA-graph execution of ``Solver.step`` on static buffers (solver.cuda_graphs).

A graph replays the kernels recorded once, on the same memory: one launch per step, which is
what small particle counts need (an eager step is ~140 launches of microseconds each). The
executor keeps one set of static buffers per particle count and neighbour capacity:

  F (N, nf)   pos, vel, rho, p, cs, m[, e] packed side by side (nf = 2 d + 4 [+ 1])
  ptype, pid (N,), idx (N, K), count (N,), overflow (), order (N,), ref (N, d)
  Cf = [t, dt, amax] float64, Ci = [step, flags, bad_step] int64, t_stop ()
  M (N,)      the carry's support moment with AmbientSpray (torchsph.spray; reordered with F), else (0,)

Graph ``core`` advances the buffers by one step in place (``Solver.step_on_list``). Graph
``both`` first wraps, rebuilds the list and reorders the buffers, then steps; it is captured
only for the capturable "cuda" neighbour backend (``Solver.graph_rebuild``), and otherwise the
rebuild runs eagerly between replays. Under ``solver.compile_scope=step`` the two bodies,
packing included, are compiled whole.

Every step returns *copies* (one clone of F and of the carry; the list, ptype, pid and ref also
on rebuild steps), so what the Runner keeps (its redo snapshot) is never overwritten, unless
the caller asks for ``live`` outputs (the buffers themselves) and calls ``own`` on what it keeps.
Inputs that are the objects this executor returned last are not copied back in.

Capture hook: ``GraphExecutor.capture(executor, body, warmup)`` makes the replayable object.
The default, ``cuda_graph_capture``, records a CUDA graph; ``direct_replay`` replays by calling
the body, which runs the whole path (buffers, packing, rebuild handling) on a CPU and lets a
profiler see a body's operations one by one. Set it with ``set_capture``.
"""
from __future__ import annotations

import torch

from .errors import OVERFLOW
from .execution import profile_label
from .neighbors import NeighborList
from .state import Carry, ParticleState


def _where_in_package(err: BaseException) -> str:
    """'file:line in function' of the innermost frame of this package in ``err``'s traceback."""
    import traceback

    frames = [f for f in traceback.extract_tb(err.__traceback__) if "torchsph" in f.filename.replace("\\", "/")]
    if not frames:
        return "outside torchsph"
    f = frames[-1]
    return f"{f.filename.split('torchsph', 1)[-1].lstrip('/')}:{f.lineno} in {f.name}"


def record_graph(owner, body, state, warmup: int = 2, capture_error_mode: str = "global", check_sync: bool = False):
    """Record ``body`` as a CUDA graph in ``owner.pool`` (made on first use), after ``warmup`` calls
    on a side stream (lazy initialisation, allocator warm-up); the tensors ``state`` are put back
    to their values before the warm-up, so that recording changes nothing. ``check_sync``: the
    last warm-up call runs under ``torch.cuda.set_sync_debug_mode("error")``, so that an operation
    that waits for the host (``.item()``, a device-to-host copy, a size known only on the device),
    which a graph cannot hold, is a RuntimeError naming where it is, instead of a failed capture;
    the body is then recorded on the warm-up's own stream (a training step's backward: see below)."""
    state = list(state)
    saved = [t.clone() for t in state]
    side = torch.cuda.Stream()
    side.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(side):
        for k in range(warmup):
            if not (check_sync and k == warmup - 1):
                body()
                continue
            prev = torch.cuda.get_sync_debug_mode()
            torch.cuda.set_sync_debug_mode("error")
            try:
                body()
            except RuntimeError as err:
                raise RuntimeError(f"this step cannot be recorded as a CUDA graph: it waits for the host at "
                                   f"{_where_in_package(err)} ({str(err).splitlines()[0][:160]})") from err
            finally:
                torch.cuda.set_sync_debug_mode(prev)
    torch.cuda.current_stream().wait_stream(side)
    with torch.no_grad():
        for t, v in zip(state, saved):
            t.copy_(v)
    if owner.pool is None:
        owner.pool = torch.cuda.graph_pool_handle()
    g = torch.cuda.CUDAGraph()
    if not check_sync:
        with torch.cuda.graph(g, pool=owner.pool, capture_error_mode=capture_error_mode):
            body()
        return g
    # a body with a backward: recorded on the warm-up's stream, so that the autograd engine's
    # stream bookkeeping of the warm-up names the capturing stream; torch's stale-stream override
    # (where the installed torch has it) redirects any other stream it still holds
    override = getattr(torch.autograd.graph, "set_override_stale_capture_stream", None)
    if override is not None:
        override(True)
    try:
        with torch.cuda.graph(g, pool=owner.pool, stream=side, capture_error_mode=capture_error_mode):
            body()
    finally:
        if override is not None:
            override(False)
    return g


def cuda_graph_capture(ex: "GraphExecutor", body, warmup: int = 2):
    """Record ``body`` as a CUDA graph over the executor's buffers (``record_graph``)."""
    return record_graph(ex, body, ex.buffers(), warmup)


class DirectReplay:
    """Stands in for a captured CUDA graph: replaying it calls the body."""

    def __init__(self, body):
        self.replay = body


def direct_replay(ex: "GraphExecutor", body, warmup: int = 2) -> DirectReplay:
    """A capture that records nothing: each replay calls ``body`` (no warm-up calls)."""
    return DirectReplay(body)


class GraphExecutor:
    """Steps of one Solver replayed as CUDA graphs on static buffers (see the module docstring)."""

    capture = staticmethod(cuda_graph_capture)

    def __init__(self, sol, s: ParticleState, nbrs):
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
        self.has_moment = sol.spray is not None
        self.M = torch.zeros(N if self.has_moment else 0, dtype=dt, device=dev)
        self.last = {}
        self.pool = None  # the CUDA graph memory pool, made at the first capture
        self.g_core = None
        self.g_both = None  # rebuild + step in one graph (one replay on rebuild steps)
        self._live = None
        self._live_out = False
        self._core_run, self._both_run = self._core_body, self._both_body
        if sol.compiled and sol.compile_scope == "step":  # the bodies, packing included, compiled whole
            self._core_run = torch.compile(self._core_body, dynamic=False, fullgraph=True)
            self._both_run = torch.compile(self._both_body, dynamic=False, fullgraph=True)

    def matches(self, s, nbrs) -> bool:
        """Whether the buffers fit this state and list (else the Solver makes a new executor)."""
        return (s.pos.shape == (self.N, self.d) and nbrs.max_neighbors == self.K and nbrs.cell_capacity == self.S
                and (s.e is not None) == self.has_e and s.pos.dtype == self.F.dtype)

    def buffers(self) -> tuple:
        """The static buffers a body reads and writes (what a capture saves and restores)."""
        return (self.F, self.ptype, self.pid, self.idx, self.count, self.overflow, self.order, self.ref,
                self.Cf, self.Ci, self.M)

    def bodies(self) -> dict:
        """The two step bodies as they run (compiled under compile_scope=step): ``rebuild_step``
        (rebuild, then step) and ``step``; each advances the buffers in place."""
        return {"rebuild_step": self._both_run, "step": self._core_run}

    @property
    def bodies_compiled(self) -> bool:
        return self._core_run is not self._core_body

    # -- views of the packed state ------------------------------------------------------------
    def _carry_of(self, Cf, Ci, M) -> Carry:
        return Carry(t=Cf[0], dt=Cf[1], step=Ci[0], flags=Ci[1], amax=Cf[2], bad_step=Ci[2],
                     moment=M if self.has_moment else None)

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
        if self.has_moment and carry.moment is not L.get("moment"):
            self.M.copy_(carry.moment)
        if t_stop is not L.get("t_stop"):
            self.t_stop.copy_(t_stop)
            L["t_stop"] = t_stop

    def live_views(self):
        """The static buffers as a (state, list, ref, carry) tuple, made once: what a step returns
        with ``live=True``. Valid until the next replay, which overwrites them in place."""
        if self._live is None:
            s = self.state_of(self.F, self.ptype, self.pid)
            nb = NeighborList(self.idx, self.count, self.overflow, self.order, self.K, self.S)
            carry = self._carry_of(self.Cf, self.Ci, self.M)
            self._live = (s, nb, self.ref, carry)
        return self._live

    def _remember(self, s, nb, ref, carry) -> None:
        L = self.last
        for name in ("pos", "vel", "rho", "p", "cs", "m", "e", "ptype", "pid"):
            L[name] = getattr(s, name)
        L["nbrs"], L["idx"], L["ref"] = nb, nb.idx, ref
        L.update(t=carry.t, dt=carry.dt, amax=carry.amax, step=carry.step, flags=carry.flags, bad_step=carry.bad_step,
                 moment=carry.moment)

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
        if self.sol.retiring or self.sol.groups is not None:  # a step may change types (torchsph.outflow)
            L["ptype"] = self.ptype.clone()
        s = s_views.replace(ptype=L["ptype"], pid=L["pid"])
        carry = self._carry_of(self.Cf.clone(), self.Ci.clone(), self.M.clone() if self.has_moment else None)
        out = (s, L["nbrs"], L["ref"], carry)
        self._remember(*out)
        return out

    def own(self, s: ParticleState, nbrs, ref_pos, carry: Carry):
        """Copies of what a ``live`` step returned (unchanged when it returned copies already)."""
        if self._live_out and s is self._live[0]:
            return self.outputs(True)
        return s, nbrs, ref_pos, carry

    # -- the two step parts on the static buffers ----------------------------------------------
    def _rebuild_body(self) -> None:
        sol = self.sol
        with profile_label("torchsph.neighbors"):
            s = self.state_of(self.F, self.ptype, self.pid)
            pos = sol.wrap(s.pos)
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
            if self.has_moment:
                self.M.copy_(self.M[o])
            self.ref.copy_(self.F[:, 0:self.d])
            self.Ci[1:2].copy_(self.Ci[1:2] | torch.where(nb.overflow, OVERFLOW, 0))

    def _core_body(self) -> None:
        # the raw step (Solver.step_on_list): under compile_scope=step this whole body is what is compiled
        sol = self.sol
        s = self.state_of(self.F, self.ptype, self.pid)
        nbrs = NeighborList(self.idx, self.count, self.overflow, self.order, self.K, self.S)
        carry = self._carry_of(self.Cf, self.Ci, self.M)
        s_new, c = sol.step_on_list(s, nbrs, self.ref, carry, self.t_stop)
        cols = [s_new.pos, s_new.vel, s_new.rho[:, None], s_new.p[:, None], s_new.cs[:, None], s_new.m[:, None]]
        if self.has_e:
            cols.append(s_new.e[:, None])
        Fn = torch.cat(cols, 1)
        Cfn = torch.stack([c.t, c.dt, c.amax.double()])
        Cin = torch.stack([c.step, c.flags, c.bad_step])
        self.F.copy_(Fn)
        self.Cf.copy_(Cfn)
        self.Ci.copy_(Cin)
        if self.has_moment:
            self.M.copy_(c.moment)
        if sol.retiring or sol.groups is not None:
            self.ptype.copy_(s_new.ptype)

    def _both_body(self) -> None:
        self._rebuild_body()
        self._core_body()

    def step(self, s, nbrs, ref_pos, carry, t_stop, rebuild: bool, live: bool = False):
        """``Solver.step`` as graph replays: load the inputs, replay, return the outputs."""
        self.load(s, nbrs, ref_pos, carry, t_stop)
        if rebuild and self.sol.graph_rebuild:
            if self.g_both is None:
                try:
                    self.g_both = self.capture(self, self._both_run)
                except Exception as err:
                    raise RuntimeError(f"capturing the neighbour rebuild ({self.sol.backend} backend) in a CUDA "
                                       "graph failed; set solver.graph_rebuild=false to rebuild eagerly "
                                       "between graph replays") from err
            self.g_both.replay()
            return self.outputs(rebuild, live)
        if rebuild:
            self._rebuild_body()
        if self.g_core is None:
            self.g_core = self.capture(self, self._core_run)
        self.g_core.replay()
        return self.outputs(rebuild, live)


def set_capture(fn) -> object:
    """Use ``fn(executor, body, warmup) -> object with replay()`` to capture graph bodies from now
    on (``cuda_graph_capture`` or ``direct_replay``); returns the previous one."""
    prev = GraphExecutor.capture
    GraphExecutor.capture = staticmethod(fn)
    return prev
