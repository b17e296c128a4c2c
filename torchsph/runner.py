"""The host loop: drives a Solver from frame to frame, in chunks of steps on the device.

Inside a chunk there is no host synchronisation: the time t, the time step dt, the step count
and the error flags are device tensors (torchsph.state.Carry). The host looks at them once per
chunk (at an output frame, every ``run.sync_every`` steps or ``run.sync_time`` simulated
seconds, and at most every MAX_CHUNK_STEPS steps), reading one small tensor. The
time step is clipped so that frames land exactly on their times (steps after that have dt = 0
and are not counted).

After a chunk, by the flags it raised (torchsph.errors):
  none                       keep the chunk's result and go on;
  OVERFLOW and/or SKIN only  restore the chunk's start state, enlarge the neighbour capacity
                             (or double the skin) and redo the chunk, up to MAX_REGROWTHS times
                             a frame;
  anything else              stop with SimulationError (one line: what, when, how many
                             particles), keeping the frame's start state in ``last_good``.
"""
from __future__ import annotations

import math
import time as _time
from dataclasses import dataclass

import torch

from .errors import LOST, RECOVERABLE, TOO_MANY_RETIRED, SimulationError, flag_names
from .neighbors import NeighborList
from .solver import Solver
from .state import Carry, ParticleState


@dataclass(frozen=True)
class Snapshot:
    """Everything the loop depends on at one moment (the start of a chunk): state in the current
    sorted order, neighbour list, reference positions of the last rebuild, carry, the host
    mirrors t (s), dt (s), step_count and steps_run, and the neighbour skin (m)."""

    s: ParticleState
    nbrs: NeighborList
    ref_pos: torch.Tensor
    carry: Carry
    t: float
    dt: float
    step_count: int
    steps_run: int
    skin: float


class Runner:
    """Drives a Solver from frame to frame: chunks of steps on the device, one host check each.

    The host state (``t``, ``dt``, ``step_count``, ``steps_run``) mirrors the device carry after
    every chunk. ``snapshot`` / ``resume_from`` capture and reinstate everything the loop depends
    on, so a restored run continues bit for bit (torchsph.checkpoint stores a snapshot in a file).
    """

    MAX_REGROWTHS = 20  # per frame
    MAX_CHUNK_STEPS = 1000  # steps between host checks at most (a redo repeats at most this many)

    def __init__(self, solver: Solver, sync_every: int = 0, max_steps: int | None = None,
                 sync_time: float | None = None):
        self.solver = solver
        self.sync_every = sync_every
        self.sync_time = sync_time
        self.max_steps = max_steps
        self.steps_run = 0  # loop iterations (for rebuild_every)
        self.wall = 0.0
        self.regrowths = 0  # total over the run
        self.last_good: Snapshot | None = None  # after a SimulationError: the state at the start of the failed frame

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

    def snapshot(self) -> Snapshot:
        """The loop's state now (the carry copied; the other tensors are never written in place)."""
        return Snapshot(self.s, self.nbrs, self.ref_pos, self.carry.clone(), self.t, self.dt, self.step_count,
                        self.steps_run, self.solver.skin)

    def resume_from(self, snap: Snapshot) -> "Runner":
        """Reinstate a snapshot (instead of ``start``); the solver takes its skin."""
        if snap.skin != self.solver.skin:  # the skin was enlarged during the first part of the run
            self.solver.set_skin(snap.skin)
        self._rewind(snap)
        return self

    def _rewind(self, snap: Snapshot) -> None:
        """Back to ``snap``'s loop state (the solver's skin is left as it is)."""
        self.s, self.nbrs, self.ref_pos, self.carry = snap.s, snap.nbrs, snap.ref_pos, snap.carry.clone()
        self.t, self.dt, self.step_count, self.steps_run = snap.t, snap.dt, snap.step_count, snap.steps_run

    def advance_to(self, t_target: float, on_sync=None):
        """Run until t == t_target (exactly). Recovers from overflow by growing and redoing."""
        sol = self.solver
        snapshot = self.snapshot()
        regrowths = 0
        t_stop = torch.tensor(t_target, dtype=torch.float64, device=sol.device)
        t0 = _time.perf_counter()
        while self.t < t_target:
            n = max(1, int(math.ceil((t_target - self.t) / max(self.dt, 1e-300) * (1 - 1e-9))))
            n = min(n, self.MAX_CHUNK_STEPS)
            if self.sync_every:
                n = min(n, self.sync_every)
            if self.sync_time:
                n = min(n, max(1, int(math.ceil(self.sync_time / max(self.dt, 1e-300)))))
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
                    raise SimulationError(
                        f"{flag_names(flags, ' and ')} persists after {regrowths} regrowths (capacity "
                        f"{nbrs.max_neighbors} neighbours, {nbrs.cell_capacity} per cell) at step {int(host[4]) + 1} "
                        f"between t={snapshot.t:.6g} s and t={host[0]:.6g} s, {s.n} particles")
                # restore the frame's start state, enlarge the buffers, redo
                self._rewind(snapshot)
                self.nbrs = sol.grow(self.s, self.nbrs, flags)
                self.s = self.s.permute(self.nbrs.order)
                self.carry = self.carry.permute(self.nbrs.order)
                self.ref_pos = self.s.pos
                self.regrowths += 1
                regrowths += 1
                continue
            if flags:
                nbad = sol.count_bad(s, flags)
                self.last_good = snapshot
                self.wall += _time.perf_counter() - t0
                what = f"{nbad} of {s.n} particles affected"
                if flags & TOO_MANY_RETIRED:
                    what = (f"{nbad} of {sol.n_fluid} fluid particles retired, more than "
                            f"run.max_retired_fraction={sol.max_retired_fraction:g}")
                if flags & LOST:
                    what += "; " + sol.describe_lost(s)
                raise SimulationError(f"blow-up: {flag_names(flags)} at step {int(host[4]) + 1} between "
                                      f"t={snapshot.t:.6g} s and t={host[0]:.6g} s, {what}")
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
