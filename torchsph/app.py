"""One run of a scene from a resolved config: build, step, write the output files.

``run(cfg, outdir)`` is what the Hydra app calls; it is also the Python entry point:

    from torchsph.app import run, compose
    result = run(compose(["scene=dam_break", "scene.H_over_dx=20", "scene.t_end=0.1"]), "out/")

A run is a sequence of named steps, each a function below: ``build`` (scene, its size and
memory estimate (``torchsph.limits``), solver, runner), ``restore_or_start`` (from a checkpoint,
or the initial state), ``prepare_output`` (the folder, made only now that every check has passed,
and writable), ``open_writers`` (trajectory, diagnostics, probes, config.yaml), ``loop_frames``
(advance frame by frame, write each, checkpoint), ``finish`` (plots, run_summary.json, the result).
"""
from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from omegaconf import OmegaConf

from . import checkpoint as ckpt
from . import limits, output_dir
from .configure import register_configs, validate
from .errors import ConfigError, SimulationError
from .io import CSVWriter, TrajectoryWriter, atomic_write_text, provenance, read_csv_rows
from .outflow import ExitRecord, park_distance
from .probes import ProbeRecorder
from .runner import Runner
from .scenes import make_scene, resolve_scene_overrides
from .solver import Solver
from .state import FLUID

BASE_COLUMNS = ["time", "step", "dt", "kinetic_energy", "mass", "max_speed"]
DTYPES = {"float32": torch.float32, "float64": torch.float64}


@dataclass
class RunResult:
    outdir: Path
    frames: int
    steps: int
    wall_s: float
    particles: int
    fluid_particles: int
    diagnostics: dict
    solver: Solver
    runner: Runner


@dataclass
class Simulation:
    """What ``build`` makes: the scene, its solver and the loop driving it."""

    scene: object
    solver: Solver
    runner: Runner


@dataclass
class Outputs:
    """The open output files of a run and the frames still to write.

    ``frames``: frames written so far (those before a checkpoint included); ``todo``: the output
    times still to reach (s); ``rows``: the diagnostics rows so far (for the returned table)."""

    outdir: Path
    todo: list
    frames: int
    diag: CSVWriter
    traj: TrajectoryWriter | None = None
    probes: ProbeRecorder | None = None
    rows: list = field(default_factory=list)
    exits: ExitRecord | None = None  # the retired particles (scenes with a "retire" side)


def compose(overrides: list[str] | None = None):
    """The resolved config for ``overrides``, as ``python -m torchsph`` would see it."""
    from hydra import compose as hcompose
    from hydra import initialize_config_dir

    from .config import conf_dir

    overrides = resolve_scene_overrides(list(overrides or []))  # a user's scene module is imported here
    register_configs()
    with initialize_config_dir(config_dir=str(conf_dir()), version_base=None):
        return hcompose(config_name="config", overrides=overrides)


def build_scene(cfg):
    validate(cfg)
    return make_scene(cfg.scene, cfg.solver)


def base_diagnostics(s, t: float, step: int, dt: float) -> dict:
    fluid = s.ptype == FLUID
    m, v = s.m[fluid].double(), s.vel[fluid].double()
    speed = torch.linalg.vector_norm(v, dim=1)
    return {"time": t, "step": step, "dt": dt, "kinetic_energy": float(0.5 * (m * speed**2).sum()),
            "mass": float(m.sum()), "max_speed": float(speed.max())}


def frame_times(t_end: float, frame_dt: float) -> list[float]:
    n_frames = max(1, int(round(t_end / frame_dt)))
    times = [min(t_end, k * frame_dt) for k in range(n_frames + 1)]
    if times[-1] < t_end:
        times.append(t_end)
    return times


# -- the steps of a run ------------------------------------------------------------------------
def prepare_output(cfg, outdir) -> Path:
    """The output folder, created and checked writable, and the config validated (ConfigError)."""
    outdir = Path(outdir)
    output_dir.prepare(outdir)
    validate(cfg)
    return outdir


def build(cfg) -> Simulation:
    """Scene, solver and runner of ``cfg`` (no step taken yet)."""
    scene = build_scene(cfg)
    limits.check_run(scene, cfg)  # particle count and memory stated (refused if too large), range warnings
    solver = Solver(scene, cfg.solver, cfg.device, DTYPES[cfg.dtype], tuple(cfg.run.density_bounds),
                    max_retired_fraction=cfg.run.max_retired_fraction)
    return Simulation(scene, solver, Runner(solver, cfg.run.sync_every, cfg.run.max_steps, cfg.run.sync_time))


def restore_or_start(sim: Simulation, cfg, ck: dict | None) -> None:
    """The runner at the checkpoint ``ck`` (checked against the config), or at the initial state;
    a fixed solver.dt above the stability limit is a ConfigError."""
    if ck is not None:
        ckpt.check_compatible(ck, cfg, sim.scene.state.n, sim.scene.dim)
        ckpt.restore(sim.runner, ck["runner"])
    else:
        sim.runner.start()
    try:
        sim.runner.check_fixed_dt()
    except ValueError as err:
        raise ConfigError(str(err)) from err


def open_writers(sim: Simulation, cfg, outdir: Path, ck: dict | None) -> Outputs:
    """Open trajectory.h5, diagnostics.csv and probes.csv (continuing a checkpoint's files: this
    folder's, else the checkpoint's folder's) and write config.yaml."""
    scene, solver, runner = sim.scene, sim.solver, sim.runner
    frame_dt = cfg.output.frame_dt or scene.frame_dt
    times = frame_times(scene.t_end, frame_dt)
    frames0 = ck["frames"] if ck is not None else 0
    src_dir = Path(ck["path"]).parent if ck is not None else outdir

    def source(name):  # the file to continue: this folder's, else the checkpoint's folder's
        p = outdir / name
        return p if p.exists() or ck is None else src_dir / name

    config_yaml = OmegaConf.to_yaml(cfg, resolve=True) if OmegaConf.is_config(cfg) else str(cfg)
    attrs = {**provenance(config_yaml), "dx": scene.dx, "h": solver.h, "dim": scene.dim, "scene": scene.name,
             "frame_dt": frame_dt, "device": str(solver.device), "dtype": cfg.dtype,
             **{k: v for k, v in scene.meta.items() if isinstance(v, (int, float, str))}}
    ptype = scene.state.ptype.numpy()
    todo = [t for t in times[1:] if t > runner.t] if ck is not None else times[1:]
    capacity = frames0 + len(todo) + (0 if ck is not None else 1)
    traj = None
    if cfg.output.trajectory:
        if ck is not None:  # continue the trajectory, or start a new one at the checkpoint's frame
            keep, first, why = output_dir.trajectory_to_continue(source("trajectory.h5"), frames0)
            if first:
                attrs[output_dir.FIRST_FRAME] = first
            if keep is None:
                print(f"torchsph: {why}: a new trajectory starts at the checkpoint's frame (t={runner.t:.6g} s, "
                      f"frame {first}) in {outdir / 'trajectory.h5'}", flush=True)
                traj = TrajectoryWriter(outdir / "trajectory.h5", ptype, scene.dim, attrs, len(todo) + 1)
                s_ck = runner.frame_state()
                traj.append(runner.t, s_ck.pos.cpu().numpy(), s_ck.vel.cpu().numpy(), s_ck.rho.cpu().numpy(),
                            s_ck.p.cpu().numpy())
            else:
                traj = TrajectoryWriter(outdir / "trajectory.h5", ptype, scene.dim, attrs, capacity - first,
                                        keep_frames=keep, source=source("trajectory.h5"))
        else:
            traj = TrajectoryWriter(outdir / "trajectory.h5", ptype, scene.dim, attrs, capacity)
    s0 = runner.frame_state()
    extra = list(scene.diagnostics(s0, runner.t)) if scene.diagnostics else []
    if ck is not None:
        diag = CSVWriter(outdir / "diagnostics.csv", BASE_COLUMNS + extra, resume=True, keep_rows=frames0,
                         source=source("diagnostics.csv"))
    else:
        diag = CSVWriter(outdir / "diagnostics.csv", BASE_COLUMNS + extra)
    probes = None
    if scene.probes:  # point probes sampled every scene.probe_every steps into probes.csv
        resume_t = runner.t if ck is not None else None  # keep the samples up to the checkpoint's time
        probes = ProbeRecorder(outdir / "probes.csv", scene.probes, scene.kernel, scene.h, resume_t=resume_t,
                               source=source("probes.csv"))
        if scene.probe_every:
            runner.sync_every = min(runner.sync_every or scene.probe_every, scene.probe_every)
    atomic_write_text(outdir / "config.yaml", config_yaml)
    exits = None
    if scene.domain.any_retire:
        exits = ExitRecord.for_system(scene.state.n, scene.domain.lo, scene.domain.hi, scene.domain,
                                      park_distance(scene.domain, solver.search.cutoff))
    return Outputs(outdir, todo, frames0, diag, traj, probes, exits=exits)


def write_frame(sim: Simulation, out: Outputs, t: float) -> dict:
    """One output frame at time t: probes, trajectory, diagnostics row (returned)."""
    scene, runner = sim.scene, sim.runner
    s = runner.frame_state()
    if out.exits is not None:  # retired particles are written where they left the domain (torchsph.outflow)
        pos = s.pos.cpu().numpy()
        kept = out.exits.update(out.frames, t, pos, s.ptype.cpu().numpy())
        if kept is not pos:
            s = s.replace(pos=torch.as_tensor(kept, dtype=s.pos.dtype, device=s.pos.device))
    row = base_diagnostics(s, t, runner.step_count, runner.dt)
    if scene.diagnostics:
        row.update(scene.diagnostics(s, t))
    if out.probes is not None:
        out.probes.sample(s, t)
    if out.traj is not None:  # trajectory first: a checkpoint's frame count is then always on disk
        out.traj.append(t, s.pos.cpu().numpy(), s.vel.cpu().numpy(), s.rho.cpu().numpy(), s.p.cpu().numpy())
    out.diag.append(row)
    out.frames += 1
    return row


class ProgressBar:
    """tqdm bar over simulated time on stderr with steps/s and dt; ``update`` after each chunk."""

    def __init__(self, scene, runner: Runner):
        from .progress import make_progress  # tqdm on a terminal, else a line every 10 %

        self.bar = make_progress(scene.t_end, runner.t, scene.name, file=sys.stderr)
        self.t, self.w, self.step = runner.t, time.perf_counter(), runner.step_count

    def update(self, r: Runner) -> None:
        now = time.perf_counter()
        sps = (r.step_count - self.step) / max(now - self.w, 1e-9)
        self.bar.update(r.t - self.t)
        self.bar.set_postfix_str(f"step {r.step_count}, {sps:.0f} steps/s, dt={r.dt:.3g} s")
        self.t, self.w, self.step = r.t, now, r.step_count

    def close(self) -> None:
        self.bar.close()


class CheckpointCadence:
    """Checkpoints at the first output frame past each ``run.checkpoint_every`` (simulated s) or
    ``run.checkpoint_every_steps``, and at the end; ``last_t`` / ``last_step`` of the latest one."""

    def __init__(self, cfg, ck: dict | None):
        self.cfg = cfg
        self.every_t, self.every_n = cfg.run.checkpoint_every, cfg.run.get("checkpoint_every_steps", None)
        self.last_t = ck["last_checkpoint_t"] if ck else 0.0
        self.last_step = ck["last_checkpoint_step"] if ck else 0

    def maybe_save(self, runner: Runner, out: Outputs, final: bool) -> None:
        if self.every_t is None and self.every_n is None:
            return
        due = final or (self.every_t is not None and runner.t >= self.last_t + self.every_t * (1 - 1e-9)) \
            or (self.every_n is not None and runner.step_count >= self.last_step + self.every_n)
        if due:
            ckpt.save(out.outdir / ckpt.CHECKPOINT, runner, self.cfg, out.frames, runner.t, runner.step_count)
            self.last_t, self.last_step = runner.t, runner.step_count

    def save_last_good(self, runner: Runner, out: Outputs, err: SimulationError) -> None:
        """After a blow-up: the state at the start of the failed frame as last_good.pt, named in ``err``."""
        if runner.last_good is None:
            return
        p = ckpt.save(out.outdir / ckpt.LAST_GOOD, runner, self.cfg, out.frames, self.last_t, self.last_step,
                      kind="last_good")
        err.args = (f"{err}; last good state (t={runner.last_good.t:.6g} s, step {runner.last_good.step_count}) "
                    f"saved to {p}",)


def loop_frames(sim: Simulation, cfg, out: Outputs, ck: dict | None, progress: bool | None) -> float:
    """Advance to every output time, writing each frame and checkpointing on the cadence; the
    loop's wall time (s). On a blow-up the last good state is saved and SimulationError raised."""
    runner = sim.runner
    show = cfg.output.progress if progress is None else progress
    bar = ProgressBar(sim.scene, runner) if show else None
    t_wall = time.perf_counter()

    def on_sync(r: Runner):
        if out.probes is not None:
            out.probes.sample(r.s, r.t)
        if bar is not None:
            bar.update(r)

    cadence = CheckpointCadence(cfg, ck)
    if ck is not None:  # the frames before the checkpoint, for the returned table
        out.rows = [{k: float(v) for k, v in r.items()} for r in read_csv_rows(out.outdir / "diagnostics.csv")]
    else:
        out.rows = [write_frame(sim, out, 0.0)]
    try:
        for t in out.todo:
            runner.advance_to(t, on_sync)
            out.rows.append(write_frame(sim, out, runner.t))
            stop = cfg.run.max_steps is not None and runner.step_count >= cfg.run.max_steps
            cadence.maybe_save(runner, out, final=stop or t == out.todo[-1])
            if stop:
                break
    except SimulationError as err:
        cadence.save_last_good(runner, out, err)
        raise
    finally:
        if bar is not None:
            bar.close()
        if out.traj is not None:
            out.traj.finalize()
    return time.perf_counter() - t_wall


def write_summary(outdir: Path, sim: Simulation, wall: float, n: int, n_fluid: int, retired: dict | None = None) -> None:
    """run_summary.json: the resolved execution path (with the reasons for the auto choices), the
    loop's wall time (s), for speed tables, and the retired particles (torchsph.outflow: count,
    first time, sides; null for a scene with no "retire" side)."""
    solver = sim.solver
    dev = solver.device
    name = torch.cuda.get_device_name(dev) if dev.type == "cuda" else f"cpu x{torch.get_num_threads()} threads"
    atomic_write_text(outdir / "run_summary.json", json.dumps({
        "wall_s": wall, "steps": sim.runner.step_count, "particles": n, "fluid_particles": n_fluid,
        "retired": retired, **solver.execution(), "device_name": name, "torch": torch.__version__}, indent=1))


def finish(sim: Simulation, cfg, out: Outputs, wall: float) -> RunResult:
    """Plots (when asked), run_summary.json, and the result with the diagnostics table."""
    scene = sim.scene
    if cfg.output.plots and scene.plots is not None and cfg.output.trajectory:
        scene.plots(out.outdir, scene)
    rows = out.rows
    table = {k: np.array([float(r[k]) for r in rows], dtype=float) for k in rows[0]} if rows else {}
    n_fluid = int((scene.state.ptype == FLUID).sum())
    retired = None
    if out.exits is not None:
        retired = out.exits.summary(scene.dim)
        if retired["count"]:
            print(f"torchsph: {out.exits.describe(scene.dim)}", file=sys.stderr, flush=True)
    write_summary(out.outdir, sim, wall, scene.state.n, n_fluid, retired)
    return RunResult(out.outdir, out.frames, sim.runner.step_count, wall, scene.state.n, n_fluid, table,
                     sim.solver, sim.runner)


def run(cfg, outdir, progress: bool | None = None) -> RunResult:
    """Run the scene of ``cfg``, writing every output file into ``outdir``.

    With ``run.checkpoint_every`` (simulated s) or ``run.checkpoint_every_steps`` a checkpoint is
    written at the first output frame past each interval and at the end; ``run.resume`` continues
    from one (see torchsph.checkpoint and docs/robustness.md). On a blow-up the state at the start
    of the failed frame is saved as ``last_good.pt`` and SimulationError is raised. A new run into
    a folder that holds another run's results is a ConfigError unless ``run.overwrite=true``, as
    on the command line.
    """
    validate(cfg)
    output_dir.check_not_another_run(cfg, Path(outdir))  # before any file is touched
    ck = ckpt.resolve(cfg.run.resume, Path(outdir))  # before any particle is made
    sim = build(cfg)
    restore_or_start(sim, cfg, ck)
    outdir = prepare_output(cfg, outdir)  # the folder is made only now, after every check
    if ck is None:  # a new run: no file of an earlier run in this folder is left beside its results
        output_dir.clear_previous(outdir)
    out = open_writers(sim, cfg, outdir, ck)
    wall = loop_frames(sim, cfg, out, ck, progress)
    return finish(sim, cfg, out, wall)
