"""One run of a scene from a resolved config: build, step, write the output files.

``run(cfg, outdir)`` is what the Hydra app calls; it is also the Python entry point:

    from torchsph.app import run, compose
    result = run(compose(["scene=dam_break", "scene.H_over_dx=20", "scene.t_end=0.1"]), "out/")
"""
from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from omegaconf import OmegaConf

from .config import ConfigError, validate
from .io import CSVWriter, TrajectoryWriter, provenance
from .runner import Runner, SimulationError, Solver
from .scenes import SCENES
from .state import FLUID

BASE_COLUMNS = ["time", "step", "dt", "kinetic_energy", "mass", "max_speed"]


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


def compose(overrides: list[str] | None = None):
    """The resolved config for ``overrides``, as ``python -m torchsph`` would see it."""
    from hydra import compose as hcompose
    from hydra import initialize_config_dir

    from .config import conf_dir, register_configs

    register_configs()
    with initialize_config_dir(config_dir=str(conf_dir()), version_base=None):
        return hcompose(config_name="config", overrides=list(overrides or []))


def build_scene(cfg):
    validate(cfg)
    cfg_cls, build = SCENES[cfg.scene.name]
    return build(OmegaConf.to_object(cfg.scene) if OmegaConf.is_config(cfg.scene) else cfg.scene, cfg.solver)


def base_diagnostics(s, t: float, step: int, dt: float) -> dict:
    fluid = s.ptype == FLUID
    m, v = s.m[fluid].double(), s.vel[fluid].double()
    speed = torch.linalg.vector_norm(v, dim=1)
    return {"time": t, "step": step, "dt": dt, "kinetic_energy": float(0.5 * (m * speed**2).sum()),
            "mass": float(m.sum()), "max_speed": float(speed.max())}


def _check_writable(outdir: Path) -> None:
    try:
        outdir.mkdir(parents=True, exist_ok=True)
        probe = outdir / ".write_test"
        probe.write_text("")
        probe.unlink()
    except OSError as err:
        raise ConfigError(f"output folder {outdir} cannot be written: {err.strerror or err}") from err


def frame_times(t_end: float, frame_dt: float) -> list[float]:
    n_frames = max(1, int(round(t_end / frame_dt)))
    times = [min(t_end, k * frame_dt) for k in range(n_frames + 1)]
    if times[-1] < t_end:
        times.append(t_end)
    return times


def _write_summary(outdir: Path, solver, runner, wall: float, n: int, n_fluid: int) -> None:
    """run_summary.json: the resolved execution path and the loop's wall time (s), for speed tables."""
    import json

    from .io import atomic_write_text

    dev = solver.device
    name = torch.cuda.get_device_name(dev) if dev.type == "cuda" else f"cpu x{torch.get_num_threads()} threads"
    atomic_write_text(outdir / "run_summary.json", json.dumps({
        "wall_s": wall, "steps": runner.step_count, "particles": n, "fluid_particles": n_fluid,
        "interactions": solver.interactions, "neighbors": solver.backend, "compiled": solver.compiled,
        "cuda_graphs": solver.use_graphs, "device_name": name, "torch": torch.__version__}, indent=1))


def run(cfg, outdir, progress: bool | None = None) -> RunResult:
    """Run the scene of ``cfg``, writing every output file into ``outdir``.

    With ``run.checkpoint_every`` (simulated s) or ``run.checkpoint_every_steps`` a checkpoint is
    written at the first output frame past each interval and at the end; ``run.resume`` continues
    from one (see torchsph.checkpoint and docs/robustness.md). On a blow-up the state at the start
    of the failed frame is saved as ``last_good.pt`` and SimulationError is raised.
    """
    from . import checkpoint as ckpt

    outdir = Path(outdir)
    _check_writable(outdir)
    validate(cfg)
    ck = ckpt.resolve(cfg.run.resume, outdir)  # before any particle is made
    scene = build_scene(cfg)
    dtype = {"float32": torch.float32, "float64": torch.float64}[cfg.dtype]
    solver = Solver(scene, cfg.solver, cfg.device, dtype, tuple(cfg.run.density_bounds))
    runner = Runner(solver, cfg.run.sync_every, cfg.run.max_steps)
    if ck is not None:
        ckpt.check_compatible(ck, cfg, scene.state.n, scene.dim)
        runner.restore(ck["runner"])
    else:
        runner.start()
    try:
        runner.check_fixed_dt()
    except ValueError as err:
        raise ConfigError(str(err)) from err

    frame_dt = cfg.output.frame_dt or scene.frame_dt
    times = frame_times(scene.t_end, frame_dt)
    frames0 = ck["frames"] if ck is not None else 0
    src_dir = Path(ck["path"]).parent if ck is not None else outdir

    def source(name):  # the file to continue: this folder's, else the checkpoint's folder's
        p = outdir / name
        return p if p.exists() or ck is None else src_dir / name

    config_yaml = OmegaConf.to_yaml(cfg) if OmegaConf.is_config(cfg) else str(cfg)
    attrs = {**provenance(config_yaml), "dx": scene.dx, "h": solver.h, "dim": scene.dim, "scene": scene.name,
             "frame_dt": frame_dt, "device": str(solver.device), "dtype": cfg.dtype,
             **{k: v for k, v in scene.meta.items() if isinstance(v, (int, float, str))}}
    ptype = scene.state.ptype.numpy()
    todo = [t for t in times[1:] if t > runner.t] if ck is not None else times[1:]
    capacity = frames0 + len(todo) + (0 if ck is not None else 1)
    traj = None
    if cfg.output.trajectory:
        if ck is not None:
            traj = TrajectoryWriter(outdir / "trajectory.h5", ptype, scene.dim, attrs, capacity, keep_frames=frames0,
                                    source=source("trajectory.h5"))
        else:
            traj = TrajectoryWriter(outdir / "trajectory.h5", ptype, scene.dim, attrs, capacity)
    s0 = runner.frame_state()
    extra = list(scene.diagnostics(s0, runner.t, solver.kernel, solver.h)) if scene.diagnostics else []
    if ck is not None:
        diag = CSVWriter(outdir / "diagnostics.csv", BASE_COLUMNS + extra, resume=True, keep_rows=frames0,
                         source=source("diagnostics.csv"))
    else:
        diag = CSVWriter(outdir / "diagnostics.csv", BASE_COLUMNS + extra)
    probes = None
    if scene.probes:  # point probes sampled every scene.probe_every steps into probes.csv
        from .probes import ProbeRecorder

        if ck is None:
            probes = ProbeRecorder(outdir / "probes.csv", scene.probes, solver.kernel, solver.h)
        else:  # keep the samples up to the checkpoint's time (built on a scratch file, then swapped)
            scratch = outdir / "probes.csv.new"
            probes = ProbeRecorder(scratch, scene.probes, solver.kernel, solver.h)
            t_ck = runner.t
            probes.writer = CSVWriter(outdir / "probes.csv", probes.writer.columns, resume=True,
                                      keep=lambda r: float(r["time"]) <= t_ck, source=source("probes.csv"))
            probes.last_t = t_ck
            scratch.unlink(missing_ok=True)
        if scene.probe_every:
            runner.sync_every = min(runner.sync_every or scene.probe_every, scene.probe_every)
    from .io import atomic_write_text

    atomic_write_text(outdir / "config.yaml", config_yaml)

    show = cfg.output.progress if progress is None else progress
    bar = None
    if show:
        from tqdm import tqdm

        bar = tqdm(total=scene.t_end, initial=runner.t, unit="s", unit_scale=False, desc=scene.name, file=sys.stderr,
                   bar_format="{desc}: {percentage:3.0f}%|{bar}| t={n:.4g}/{total:.4g} s [{elapsed}<{remaining}{postfix}]")
    t_wall = time.perf_counter()
    last = {"t": runner.t, "w": t_wall, "step": runner.step_count}

    def on_sync(r: Runner):
        if probes is not None:
            probes.sample(r.s, r.t)
        if bar is None:
            return
        now = time.perf_counter()
        sps = (r.step_count - last["step"]) / max(now - last["w"], 1e-9)
        bar.update(r.t - last["t"])
        bar.set_postfix_str(f"step {r.step_count}, {sps:.0f} steps/s, dt={r.dt:.3g} s")
        last.update(t=r.t, w=now, step=r.step_count)

    frames = {"n": frames0}

    def write_frame(t):
        s = runner.frame_state()
        row = base_diagnostics(s, t, runner.step_count, runner.dt)
        if scene.diagnostics:
            row.update(scene.diagnostics(s, t, solver.kernel, solver.h))
        if probes is not None:
            probes.sample(s, t)
        if traj is not None:  # trajectory first: a checkpoint's frame count is then always on disk
            traj.append(t, s.pos.cpu().numpy(), s.vel.cpu().numpy(), s.rho.cpu().numpy(), s.p.cpu().numpy())
        diag.append(row)
        frames["n"] += 1
        return row

    every_t, every_n = cfg.run.checkpoint_every, cfg.run.get("checkpoint_every_steps", None)
    checkpointing = every_t is not None or every_n is not None
    cad = {"t": ck["last_checkpoint_t"] if ck else 0.0, "step": ck["last_checkpoint_step"] if ck else 0}

    def maybe_checkpoint(final: bool):
        due = final or (every_t is not None and runner.t >= cad["t"] + every_t * (1 - 1e-9)) \
            or (every_n is not None and runner.step_count >= cad["step"] + every_n)
        if checkpointing and due:
            ckpt.save(outdir / ckpt.CHECKPOINT, runner, cfg, frames["n"], runner.t, runner.step_count)
            cad.update(t=runner.t, step=runner.step_count)

    if ck is not None:  # the frames before the checkpoint, for the returned table
        from .io import read_csv_rows

        rows = [{k: float(v) for k, v in r.items()} for r in read_csv_rows(outdir / "diagnostics.csv")]
    else:
        rows = [write_frame(0.0)]
    try:
        for t in todo:
            runner.advance_to(t, on_sync)
            rows.append(write_frame(runner.t))
            stop = cfg.run.max_steps is not None and runner.step_count >= cfg.run.max_steps
            maybe_checkpoint(final=stop or t == todo[-1])
            if stop:
                break
    except SimulationError as err:
        if runner.last_good is not None:
            p = ckpt.save(outdir / ckpt.LAST_GOOD, runner, cfg, frames["n"], cad["t"], cad["step"], kind="last_good")
            err.args = (f"{err}; last good state (t={runner.last_good[4]:.6g} s, step {runner.last_good[6]}) "
                        f"saved to {p}",)
        raise
    finally:
        if bar is not None:
            bar.close()
        if traj is not None:
            traj.finalize()
    wall = time.perf_counter() - t_wall
    if cfg.output.plots and scene.plots is not None and cfg.output.trajectory:
        scene.plots(outdir, scene)
    table = {k: np.array([float(r[k]) for r in rows], dtype=float) for k in rows[0]} if rows else {}
    n_fluid = int((scene.state.ptype == FLUID).sum())
    _write_summary(outdir, solver, runner, wall, scene.state.n, n_fluid)
    return RunResult(outdir, frames["n"], runner.step_count, wall, scene.state.n, n_fluid, table, solver, runner)
