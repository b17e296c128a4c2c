"""The solver of one scene on one device: right-hand side, time-step control, the step on a
fixed neighbour list, the health check of a state, and the neighbour rebuild between steps.

One step (``Solver.step``), all on the device, with no host synchronisation:
  1. on rebuild steps: wrap periodic positions, rebuild the list, reorder the particles by cell
     (OVERFLOW when the list or a cell is over capacity);
  2. dt = min(cfl h / max(c + |v|), force_cfl sqrt(h / max|a|), viscous_cfl h^2 / nu), or the
     fixed ``solver.dt``, clipped so that the step ends exactly on ``t_stop``;
  3. the integrator's stages (torchsph.integrators) over the right-hand side: the scene's
     boundary, then the sum of its terms (or the fused kernel, torchsph.fused); with AmbientSpray
     the spray particles, marked by the support moment in the carry (from the first stage of the
     step before), at the ambient state in every stage, their extra viscosity and the moment of
     this step's start state made in the stages' own interaction passes (torchsph.spray);
  4. fluid particles past a side whose exit policy is "retire" are retired (torchsph.outflow);
     the health check of the new state (``health``) and the skin check (SKIN when a particle
     moved more than half the skin since the last rebuild): flag bits of torchsph.errors. In a
     batch (``groups``) the health check is per member, and a member that fails is frozen
     instead of flagged (``torchsph.outflow.Groups``);
  5. the carry update (t, dt, step, flags, amax, bad_step, and the spray's moment; torchsph.state.Carry).

Execution paths (all the same arithmetic; ``tests/test_performance_paths.py`` checks they agree):
  eager          plain torch ops (solver.compile=false)
  compiled       torch.compile (inductor: fused C++/OpenMP loops on CPUs, fused Triton kernels
                 on GPUs) of the right-hand side and of the stage update (solver.compile=true,
                 compile_scope=rhs), or of the whole step (compile_scope=step)
  CUDA graphs    the compiled step captured once and replayed (solver.cuda_graphs, default on
                 for compiled CUDA runs; torchsph.graphs): one launch per step, what small N needs.
"""
from __future__ import annotations

import dataclasses

import torch

from .domain import side_names
from .errors import DENSITY, LOST, NAN, OVERFLOW, SKIN, TOO_MANY_RETIRED
from .execution import (SKIN_SAFETY, configure_torch, profile_label, resolve_backend, resolve_compile,
                        resolve_compile_scope, resolve_cuda_graphs, resolve_interactions, resolve_skin)
from .graphs import GraphExecutor
from .integrators import advance, apply_eos, make_integrator
from .neighbors import NeighborSearch
from .outflow import Groups, failure_code, park_distance, retire
from .spray import ambient_spray, support_moment, support_moment_on_list
from .state import FLUID, RETIRED, Carry, ParticleState
from .terms import ArtificialViscosity, make_pairs


class Solver:
    """Right-hand side, integrator and time-step control of one scene on one device.

    Public callables: ``rhs`` (the raw right-hand side), ``rhs_fn`` and ``update_fn`` (the
    right-hand side and stage update as they run, compiled under compile_scope=rhs), ``wrap``
    (periodic wrap of positions as it runs), ``step_on_list`` (the raw step on a fixed list),
    ``step`` (one step, rebuild included), ``graphs`` (the GraphExecutor in use, or None).
    """

    def __init__(self, scene, solver_cfg, device="cpu", dtype=torch.float32, density_bounds=(0.5, 2.0),
                 max_retired_fraction: float = 0.01, groups: Groups | None = None):
        self.scene = scene
        self.cfg = solver_cfg
        self.device = torch.device(device)
        self.dtype = dtype
        self.compiled = resolve_compile(getattr(solver_cfg, "compile", False), self.device)
        configure_torch(self.compiled)
        self.kernel = scene.kernel  # the scene's kernel and smoothing length (m), made once (scenes.discretise)
        self.h = scene.h
        ratio = solver_cfg.h_over_dx  # None: the scene's own h / dx (scenes.smoothing_ratio), nothing to compare
        if solver_cfg.kernel != scene.kernel.name or (ratio is not None and abs(ratio * scene.dx - scene.h) > 1e-12 * scene.h):
            raise ValueError(f"scene {scene.name!r} was built for kernel {scene.kernel.name}, h = {scene.h:.6g} m; "
                             f"this solver config asks {solver_cfg.kernel}, h = {solver_cfg.h_over_dx} dx")
        self.integrate, self.stages = make_integrator(solver_cfg.integrator)
        self.backend, self.backend_reason = resolve_backend(solver_cfg.neighbors, self.device)
        self.skin = resolve_skin(solver_cfg, scene) * self.h  # m
        self.density_bounds = density_bounds
        self.max_retired_fraction = float(max_retired_fraction)
        self.groups = groups
        st = scene.state
        self.n_fluid = int(((st.ptype == FLUID) | (st.ptype == RETIRED)).sum())
        self.retiring = scene.domain.any_retire
        self.graphs: GraphExecutor | None = None
        self.spray = ambient_spray(scene.terms)  # torchsph.spray: reset in every stage of step_on_list
        # its extra viscosity on the pair path (the fused kernel has it in its pass)
        self._spray_av = None
        if self.spray is not None and self.spray.alpha:
            self._spray_av = ArtificialViscosity(alpha=self.spray.alpha, beta=0.0)
        self._make_search()
        self.use_graphs = resolve_cuda_graphs(getattr(solver_cfg, "cuda_graphs", None), self.device, self.compiled)
        # the "cuda" neighbour op has no host sync and can sit inside a graph; the torch backend
        # (bincount sizes its output on the host) rebuilds eagerly between graph replays
        self.graph_rebuild = self.use_graphs and self.backend == "cuda" and \
            bool(getattr(solver_cfg, "graph_rebuild", True))
        self._consts = {}
        self.fused, self._fused_ops, self.interactions, self.interactions_reason = resolve_interactions(
            str(getattr(solver_cfg, "interactions", "pairs")), scene, scene.kernel.name, self.h, self.device,
            threads_per_row=int(getattr(solver_cfg, "threads_per_row", 1)))
        self.rhs_fn, self.update_fn, self.wrap = self.rhs, self.advance, self.scene.domain.wrap
        if self.compiled:
            self.rhs_fn = torch.compile(self.rhs, dynamic=False, fullgraph=True)
            self.update_fn = torch.compile(self.advance, dynamic=False, fullgraph=True)
            if self.scene.domain.any_periodic:
                self.wrap = torch.compile(self.scene.domain.wrap, dynamic=False, fullgraph=True)
        # compile scope "step": the whole step as one compiled graph -- dt, RK stages, checks and
        # carry update, and under CUDA graphs also the rebuild (wrap, list, reorder) and the
        # packing into the static buffers -- so that inductor fuses the many small elementwise
        # ops and reductions that run eagerly under "rhs" (about 140 kernels per step on a GPU,
        # the per-step floor at small N); longer compile. "rhs": right-hand side and stage update only.
        self.compile_scope = resolve_compile_scope(getattr(solver_cfg, "compile_scope", "rhs"), self.compiled,
                                                   self.use_graphs, self.fused is not None)
        self._step_on_list = self.step_on_list
        if self.compiled and self.compile_scope == "step":
            # one compiled region, not nested ones: the parts run raw inside it
            self.rhs_fn, self.update_fn, self.wrap = self.rhs, self.advance, self.scene.domain.wrap
            self._step_on_list = torch.compile(self.step_on_list, dynamic=False, fullgraph=True)

    def execution(self) -> dict:
        """The resolved execution path, with the reasons for the auto choices (run_summary.json)."""
        return {"interactions": self.interactions, "interactions_reason": self.interactions_reason,
                "neighbors": self.backend, "neighbors_reason": self.backend_reason, "compiled": self.compiled,
                "compile_scope": self.compile_scope, "cuda_graphs": self.use_graphs}

    def _make_search(self):
        cutoff = self.kernel.support * self.h + self.skin
        self.search = NeighborSearch(self.scene.domain, cutoff, self.backend, self.cfg.cell_hash,
                                     self.cfg.neighbor_safety)
        self.graphs = None  # capacities or cutoff changed: recapture

    def set_skin(self, skin: float) -> None:
        """Use neighbour skin ``skin`` (m) from now on (a new search; graphs are recaptured)."""
        self.skin = float(skin)
        self._make_search()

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
    def rhs(self, s: ParticleState, t, nbrs, cs_spray=None, moment: bool = False):
        """(state with the boundary applied, Rates): the right-hand side L(s, t) on list ``nbrs``.

        AmbientSpray's parts in the same pass (torchsph.spray): ``cs_spray`` (N,), the sound speeds
        of its pairs (AmbientSpray.sound_speed_of_pairs), adds its extra viscosity (Monaghan alpha
        AmbientSpray.alpha, fluid pairs) to dv/dt; ``moment``: (state, Rates, m) with m (N,) the
        support moment of the state the terms see (boundary applied; the fused kernel gives wall
        rows 0)."""
        av = self._spray_av if cs_spray is not None else None
        if self.fused is not None:
            return self.fused(s, nbrs, self._fused_ops, t, cs_spray, av.alpha if av is not None else 0.0, moment)
        pr = make_pairs(s.pos, nbrs, self.kernel, self.h, self.scene.domain)
        if self.scene.boundary is not None:
            s = self.scene.boundary(s, pr)
        rates = None
        for term in self.scene.terms:
            r = term(s, pr, t)
            rates = r if rates is None else rates + r
        if av is not None:
            rates = rates + av(s.replace(cs=cs_spray), pr, t)
        return (s, rates, support_moment(s, pr)) if moment else (s, rates)

    def support_moment(self, s: ParticleState, nbrs) -> torch.Tensor:
        """torchsph.spray.support_moment of every particle of ``s`` as it stands (N,), in a pass of
        its own: by the fused kernel where it runs (0 on wall rows), else as a tensor expression on
        the list."""
        if self.fused is not None:
            return self.fused.support_moment(s, nbrs, self._fused_ops)
        return support_moment_on_list(s, nbrs, self.kernel, self.h, self.scene.domain)

    def advance(self, s: ParticleState, r, dt) -> ParticleState:
        """The stage update s + dt L(s) with the scene's EOS (torchsph.integrators.advance)."""
        return advance(s, r, dt, self.scene.eos)

    def apply_eos(self, s: ParticleState) -> ParticleState:
        """The scene's EOS after a blend of stages (torchsph.integrators.apply_eos)."""
        return apply_eos(s, self.scene.eos)

    def stable_dt(self, s: ParticleState, amax: torch.Tensor) -> torch.Tensor:
        """min of the CFL (c + |v|), force, skin (execution.resolve_skin) and viscous limits (s),
        float64 device scalar."""
        fluid = s.ptype == FLUID
        zero = torch.zeros((), dtype=s.rho.dtype, device=s.rho.device)
        vmax = torch.where(fluid, torch.linalg.vector_norm(s.vel, dim=1), zero).max()
        cmax = torch.where(fluid, s.cs, zero).max()
        dt = self.cfg.cfl * self.h / (cmax + vmax).double()
        dt = torch.minimum(dt, self.cfg.force_cfl * torch.sqrt(self.h / amax.double().clamp(min=1e-30)))
        # the list's skin: a list serves rebuild_every steps of displacement < SKIN_SAFETY skin / 2
        skin_dt = SKIN_SAFETY * 0.5 * self.skin / self.cfg.rebuild_every
        dt = torch.minimum(dt, skin_dt / vmax.double().clamp(min=1e-30))
        if self.scene.nu > 0:
            dt = dt.clamp(max=self.cfg.viscous_cfl * self.h**2 / self.scene.nu)
        return dt

    # -- health -------------------------------------------------------------------------------
    def _box(self, s: ParticleState):
        """(lo, hi): the box each particle is held to, (d,) or per particle (N, d) in a batch."""
        if self.groups is not None:
            g = self.groups.member(s)
            return self.groups.lo[g], self.groups.hi[g]
        dom = self.scene.domain
        return self._const("lo", dom.lo, s.pos.dtype), self._const("hi", dom.hi, s.pos.dtype)

    def _sides(self, policy: str):
        lo, hi = self.scene.domain.sides_with(policy)
        return self._const(f"{policy}_lo", lo), self._const(f"{policy}_hi", hi)

    def failure_code(self, s: ParticleState) -> torch.Tensor:
        """(N,) int64 failure bits of each particle (torchsph.outflow.failure_code)."""
        lo, hi = self._box(s)
        return failure_code(s, self.scene.rho0, self.density_bounds, lo, hi, *self._sides("stop"))

    def retire(self, s: ParticleState) -> ParticleState:
        """Fluid particles past a "retire" side retired and parked (torchsph.outflow.retire)."""
        lo, hi = self._box(s)
        dom = self.scene.domain
        park = park_distance(dom, self.search.cutoff)
        return retire(s, lo, hi, *self._sides("retire"),
                      self._const("park_lo", tuple(x - park for x in dom.lo), s.pos.dtype),
                      self._const("park_hi", tuple(x + park for x in dom.hi), s.pos.dtype))

    def health(self, s: ParticleState) -> dict:
        """Per-particle bad masks of a state, {flag bit: (N,) bool}: NAN (a non-finite position,
        velocity, density or pressure), DENSITY (a fluid rho/rho0 outside ``density_bounds``),
        LOST (a fluid particle past a side of the domain box whose exit policy is "stop"). No host sync."""
        code = self.failure_code(s)
        return {bit: (code & bit) != 0 for bit in (NAN, DENSITY, LOST)}

    def check(self, s: ParticleState) -> torch.Tensor:
        """Error bits of a state (device int64 scalar, no sync): the ``health`` masks reduced."""
        flags = None
        for bit, bad in self.health(s).items():
            f = torch.where(bad.any(), bit, 0)
            flags = f if flags is None else flags | f
        if self.retiring:
            many = (s.ptype == RETIRED).sum() > self.max_retired_fraction * self.n_fluid
            flags = flags | torch.where(many, TOO_MANY_RETIRED, 0)
        return flags

    def count_bad(self, s: ParticleState, flags: int) -> int:
        """Number of particles responsible for ``flags`` (host side, after a stop)."""
        bad = self.bad_mask(s, flags)
        if flags & TOO_MANY_RETIRED:
            return int((s.ptype == RETIRED).sum())
        return 0 if bad is None else int(bad.sum())

    def bad_mask(self, s: ParticleState, flags: int):
        """(N,) bool: the particles responsible for the health bits of ``flags`` (None: none)."""
        bad = None
        for bit, mask in self.health(s).items():
            if flags & bit:
                bad = mask if bad is None else bad | mask
        return bad

    def describe_lost(self, s: ParticleState) -> str:
        """Where the first lost particle is, the side it crossed and the box (host side, after a stop)."""
        mask = self.health(s)[LOST]
        if not bool(mask.any()):
            return ""
        i = int(torch.nonzero(mask)[0])
        lo, hi = self._box(s)
        lo = lo[i] if lo.ndim == 2 else lo
        hi = hi[i] if hi.ndim == 2 else hi
        x = s.pos[i]
        names = side_names(s.dim)
        stop_lo, stop_hi = self.scene.domain.sides_with("stop")
        side = next((names[2 * a + e] for a in range(s.dim) for e, out in
                     ((0, stop_lo[a] and bool(x[a] < lo[a])), (1, stop_hi[a] and bool(x[a] > hi[a]))) if out), "?")
        fmt = lambda v: "(" + ", ".join(f"{float(c):.4g}" for c in v) + ")"  # noqa: E731
        return (f"fluid particle {int(s.pid[i])} at {fmt(x)} m crossed side {side} of the box {fmt(lo)}-{fmt(hi)} m; "
                f"enlarge the scene's Domain or give that side the exit policy \"retire\" (Domain.exits)")

    # -- state preparation -------------------------------------------------------------------
    def initial_state(self) -> ParticleState:
        return self.scene.state.to(self.device, self.dtype)

    def state_of(self, scene) -> ParticleState:
        """The initial state of ``scene`` (a scene of the same system as this solver's) on the device."""
        return scene.state.to(self.device, self.dtype)

    def allocate(self, s: ParticleState):
        """A neighbour list for ``s``, sized from it; never smaller than the last one this solver
        allocated, so that a solver reused for another initial state keeps its captured graphs."""
        nb = self.search.allocate(s.pos, self.cfg.max_neighbors)
        last = getattr(self, "_capacity", None)
        if last is not None and (nb.max_neighbors, nb.cell_capacity) != last \
                and nb.max_neighbors <= last[0] and nb.cell_capacity <= last[1]:
            nb = self.search.allocate(s.pos, *last)
        self._capacity = (nb.max_neighbors, nb.cell_capacity)
        return nb

    def initial_carry(self, s: ParticleState, nbrs, t0: float = 0.0, step0: int = 0) -> Carry:
        s = s.permute(nbrs.order)
        s, r = self.rhs_fn(s, torch.tensor(t0, dtype=torch.float64, device=self.device), nbrs)
        amax = self._amax(s, r)
        dev = self.device
        z = torch.zeros((), dtype=torch.int64, device=dev)
        # the spray of the first step: marked by the moment of its own start state (boundary applied)
        moment = None if self.spray is None else self.support_moment(s, nbrs)
        c = Carry(t=torch.tensor(t0, dtype=torch.float64, device=dev), dt=torch.zeros((), dtype=torch.float64, device=dev),
                  step=z + step0, flags=z.clone(), amax=amax, bad_step=z - 1, moment=moment)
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
        if self.spray is not None and carry.moment is None:  # a carry made without it: the moment of ``s``
            carry = dataclasses.replace(carry, moment=self.support_moment(s, nbrs))
        if self.use_graphs:
            g = self.graphs
            if g is None or not g.matches(s, nbrs):
                g = self.graphs = GraphExecutor(self, s, nbrs)
            return g.step(s, nbrs, ref_pos, carry, t_stop, rebuild, live)
        if rebuild:
            with profile_label("torchsph.neighbors"):
                s = s.replace(pos=self.wrap(s.pos))
                nbrs = self.search.update(s.pos, nbrs)
                s = s.permute(nbrs.order)
            ref_pos = s.pos
            carry = Carry(carry.t, carry.dt, carry.step, carry.flags | torch.where(nbrs.overflow, OVERFLOW, 0),
                          carry.amax, carry.bad_step, carry.moment).permute(nbrs.order)
        s_new, new = self._step_on_list(s, nbrs, ref_pos, carry, t_stop)
        return s_new, nbrs, ref_pos, new

    def own(self, s: ParticleState, nbrs, ref_pos, carry: Carry):
        """Copies of what a ``live`` step returned (unchanged when it returned copies already)."""
        if self.graphs is not None:
            return self.graphs.own(s, nbrs, ref_pos, carry)
        return s, nbrs, ref_pos, carry

    def step_on_list(self, s: ParticleState, nbrs, ref_pos, carry: Carry, t_stop: torch.Tensor):
        """The step on a fixed neighbour list (raw, never compiled itself): dt, the integrator's
        stages, checks, carry update. Returns (s, carry)."""
        flags = carry.flags
        dt_stab = self.time_step(s, carry)
        remaining = (t_stop - carry.t).clamp(min=0.0)
        last = dt_stab >= remaining
        dt = torch.minimum(dt_stab, remaining)

        # spray (torchsph.spray): marked by the carried moment (the first stage's of the step before,
        # or of the run's start state), at the ambient state in every stage; each stage's pass adds
        # the extra viscosity at the stage state, and the first one gives the moment of this step's
        # start state to the next step
        spray = self.spray.marked(s, carry.moment) if self.spray is not None else None
        moments = []

        def rhs(st, t):
            if spray is None:
                with profile_label("torchsph.interactions"):
                    return self.rhs_fn(st, t, nbrs)
            st = self.spray.reset(st, spray, self.scene.eos)
            cs = self.spray.sound_speed_of_pairs(st, spray) if self.spray.alpha else None
            with profile_label("torchsph.interactions"):
                if moments:
                    return self.rhs_fn(st, t, nbrs, cs)
                st, r, m = self.rhs_fn(st, t, nbrs, cs, True)
            moments.append(m)
            return st, r

        def update(st, r, dt_):
            with profile_label("torchsph.update"):
                return self.update_fn(st, r, dt_)

        def eos(st):
            with profile_label("torchsph.update"):
                return self.apply_eos(st)

        s_new, r0 = self.integrate(rhs, update, s, carry.t, dt, eos)
        if self.retiring:
            s_new = self.retire(s_new)
        if self.groups is not None:  # a batch: a member that fails is frozen, the others go on
            s_new = self.groups.freeze(s, s_new, self.failure_code(s_new), self.max_retired_fraction)
        else:
            flags = flags | self.check(s_new)
        moved = dt > 0
        disp = self.scene.domain.displacement(s_new.pos - ref_pos)
        if self.retiring:  # a parked particle moved by PARK, once: no skin violation
            disp = torch.where((s_new.ptype == RETIRED)[:, None], torch.zeros_like(disp), disp)
        skin_bad = (disp * disp).sum(1).max() > (0.5 * self.skin) ** 2
        flags = flags | torch.where(skin_bad, SKIN, 0)
        bad_step = torch.where((flags != 0) & (carry.bad_step < 0), carry.step, carry.bad_step)
        new = Carry(t=torch.where(last, t_stop, carry.t + dt), dt=torch.where(moved, dt_stab, carry.dt),
                    step=carry.step + moved.to(torch.int64), flags=flags,
                    amax=torch.where(moved, self._amax(s, r0), carry.amax.double()), bad_step=bad_step,
                    moment=moments[0] if moments else None)
        return s_new, new

    def grow(self, s: ParticleState, nbrs, flags: int):
        """After a recoverable flag: enlarge the neighbour capacity or the skin."""
        if flags & SKIN:
            self.set_skin(max(2.0 * self.skin, 0.05 * self.h))
            return self.search.allocate(s.pos, nbrs.max_neighbors, nbrs.cell_capacity)
        return self.search.grow(nbrs, s.pos)
