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
from dataclasses import dataclass

import torch

from .integrators import make_integrator
from .kernels import make_kernel
from .neighbors import NeighborSearch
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
    if name == "auto":
        return "cuda" if device.type == "cuda" else "torch"
    return name


class Solver:
    """Right-hand side, integrator and time-step control of one scene on one device."""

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
        self.rhs_fn = self._rhs
        if solver_cfg.compile:
            self.rhs_fn = torch.compile(self._rhs, dynamic=False)

    def _make_search(self):
        cutoff = self.kernel.support * self.h + self.skin
        self.search = NeighborSearch(self.scene.domain, cutoff, self.backend, self.cfg.cell_hash,
                                     self.cfg.neighbor_safety)

    # -- physics ------------------------------------------------------------------------------
    def _rhs(self, s: ParticleState, t, nbrs):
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

    def stable_dt(self, s: ParticleState, amax: torch.Tensor) -> torch.Tensor:
        """min of CFL (c + |v|), force and viscous limits (s), float64 device scalar."""
        fluid = s.ptype == FLUID
        zero = torch.zeros((), dtype=s.rho.dtype, device=s.rho.device)
        vmax = torch.where(fluid, torch.linalg.vector_norm(s.vel, dim=1), zero).max()
        cmax = torch.where(fluid, s.cs, zero).max()
        dt = self.cfg.cfl * self.h / (cmax + vmax).double()
        dt = torch.minimum(dt, self.cfg.force_cfl * torch.sqrt(self.h / amax.double().clamp(min=1e-30)))
        if self.scene.nu > 0:
            dt = torch.minimum(dt, torch.tensor(self.cfg.viscous_cfl * self.h**2 / self.scene.nu,
                                                dtype=torch.float64, device=dt.device))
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
        lo_t = torch.tensor(dom.lo, dtype=s.pos.dtype, device=s.pos.device)
        hi_t = torch.tensor(dom.hi, dtype=s.pos.dtype, device=s.pos.device)
        per = torch.tensor(dom.periodic, device=s.pos.device)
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
        fluid = s.ptype == FLUID
        a = torch.linalg.vector_norm(r.dv_dt, dim=1) if r.dv_dt is not None else torch.zeros_like(s.rho)
        return torch.where(fluid, a, torch.zeros_like(a)).max()

    def time_step(self, s, carry) -> torch.Tensor:
        if self.cfg.dt is not None:
            return torch.tensor(self.cfg.dt, dtype=torch.float64, device=self.device)
        return self.stable_dt(s, carry.amax)

    # -- one step --------------------------------------------------------------------------
    def step(self, s: ParticleState, nbrs, ref_pos, carry: Carry, t_stop: torch.Tensor, rebuild: bool):
        """One time step towards t_stop; returns (s, nbrs, ref_pos, carry). No host sync."""
        if rebuild:
            s = s.replace(pos=self.scene.domain.wrap(s.pos))
            nbrs = self.search.update(s.pos, nbrs)
            s = s.permute(nbrs.order)
            ref_pos = s.pos
            flags = carry.flags | torch.where(nbrs.overflow, OVERFLOW, 0)
        else:
            flags = carry.flags
        dt_stab = self.time_step(s, carry)
        remaining = (t_stop - carry.t).clamp(min=0.0)
        last = dt_stab >= remaining
        dt = torch.minimum(dt_stab, remaining)

        def rhs(st, t):
            return self.rhs_fn(st, t, nbrs)

        s_new, r0 = self.integrate(rhs, self.advance, s, carry.t, dt)
        moved = dt > 0
        disp = self.scene.domain.displacement(s_new.pos - ref_pos)
        skin_bad = (disp * disp).sum(1).max() > (0.5 * self.skin) ** 2
        flags = flags | self.check(s_new) | torch.where(skin_bad, SKIN, 0)
        bad_step = torch.where((flags != 0) & (carry.bad_step < 0), carry.step, carry.bad_step)
        new = Carry(t=torch.where(last, t_stop, carry.t + dt), dt=torch.where(moved, dt_stab, carry.dt),
                    step=carry.step + moved.to(torch.int64), flags=flags,
                    amax=torch.where(moved, self._amax(s, r0), carry.amax), bad_step=bad_step)
        return s_new, nbrs, ref_pos, new

    def grow(self, s: ParticleState, nbrs, flags: int):
        """After a recoverable flag: enlarge the neighbour capacity or the skin."""
        if flags & SKIN:
            self.skin = max(2.0 * self.skin, 0.05 * self.h)
            self._make_search()
            return self.search.allocate(s.pos, nbrs.max_neighbors, nbrs.cell_capacity)
        return self.search.grow(nbrs, s.pos)


class Runner:
    """Drives a Solver from frame to frame: chunks of steps on the device, one host check each."""

    def __init__(self, solver: Solver, sync_every: int = 0, max_steps: int | None = None):
        self.solver = solver
        self.sync_every = sync_every
        self.max_steps = max_steps
        self.steps_run = 0  # loop iterations (for rebuild_every)
        self.wall = 0.0
        self.regrowths = 0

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

    def advance_to(self, t_target: float, on_sync=None):
        """Run until t == t_target (exactly). Recovers from overflow by growing and redoing."""
        sol = self.solver
        snapshot = (self.s, self.nbrs, self.ref_pos, self.carry.clone(), self.t, self.dt, self.step_count,
                    self.steps_run)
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
                s, nbrs, ref, carry = sol.step(s, nbrs, ref, carry, t_stop, rebuild)
                self.steps_run += 1
            host = torch.stack([carry.t, carry.dt, carry.step.double(), carry.flags.double(),
                                carry.bad_step.double()]).cpu().tolist()
            flags = int(host[3])
            if flags & RECOVERABLE and not flags & ~RECOVERABLE:
                # restore the frame's start state, enlarge the buffers, redo
                (self.s, self.nbrs, self.ref_pos, c, self.t, self.dt, self.step_count, self.steps_run) = snapshot
                self.carry = c.clone()
                self.nbrs = sol.grow(self.s, self.nbrs, flags)
                self.s = self.s.permute(self.nbrs.order)
                self.ref_pos = self.s.pos
                self.regrowths += 1
                if self.regrowths > 20:
                    raise SimulationError("neighbour list keeps overflowing after 20 regrowths")
                continue
            if flags:
                names = ", ".join(v for k, v in FLAG_NAMES.items() if flags & k)
                nbad = sol.count_bad(s, flags)
                self.last_good = snapshot
                raise SimulationError(f"blow-up: {names} at step {int(host[4])} (t <= {host[0]:.6g} s), "
                                      f"{nbad} particle(s) affected")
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
