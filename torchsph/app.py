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
from .runner import Runner, Solver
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

    from .__main__ import CONF_DIR
    from .config import register_configs

    register_configs()
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base=None):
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


def run(cfg, outdir, progress: bool | None = None) -> RunResult:
    """Run the scene of ``cfg``, writing every output file into ``outdir``."""
    outdir = Path(outdir)
    try:
        outdir.mkdir(parents=True, exist_ok=True)
        probe = outdir / ".write_test"
        probe.write_text("")
        probe.unlink()
    except OSError as err:
        raise ConfigError(f"output folder {outdir} cannot be written: {err.strerror or err}") from err
    scene = build_scene(cfg)
    dtype = {"float32": torch.float32, "float64": torch.float64}[cfg.dtype]
    solver = Solver(scene, cfg.solver, cfg.device, dtype, tuple(cfg.run.density_bounds))
    runner = Runner(solver, cfg.run.sync_every, cfg.run.max_steps).start()
    try:
        runner.check_fixed_dt()
    except ValueError as err:
        raise ConfigError(str(err)) from err

    frame_dt = cfg.output.frame_dt or scene.frame_dt
    n_frames = max(1, int(round(scene.t_end / frame_dt)))
    times = [min(scene.t_end, k * frame_dt) for k in range(n_frames + 1)]
    if times[-1] < scene.t_end:
        times.append(scene.t_end)

    config_yaml = OmegaConf.to_yaml(cfg) if OmegaConf.is_config(cfg) else str(cfg)
    attrs = {**provenance(config_yaml), "dx": scene.dx, "h": solver.h, "dim": scene.dim, "scene": scene.name,
             "frame_dt": frame_dt, "device": str(solver.device), "dtype": cfg.dtype,
             **{k: v for k, v in scene.meta.items() if isinstance(v, (int, float, str))}}
    ptype = scene.state.ptype.numpy()
    traj = TrajectoryWriter(outdir / "trajectory.h5", ptype, scene.dim, attrs) if cfg.output.trajectory else None
    s0 = runner.frame_state()
    extra = list(scene.diagnostics(s0, 0.0, solver.kernel, solver.h)) if scene.diagnostics else []
    diag = CSVWriter(outdir / "diagnostics.csv", BASE_COLUMNS + extra)
    (outdir / "config.yaml").write_text(config_yaml)

    show = cfg.output.progress if progress is None else progress
    bar = None
    if show:
        from tqdm import tqdm

        bar = tqdm(total=scene.t_end, unit="s", unit_scale=False, desc=scene.name, file=sys.stderr,
                   bar_format="{desc}: {percentage:3.0f}%|{bar}| t={n:.4g}/{total:.4g} s [{elapsed}<{remaining}{postfix}]")
    t_wall = time.perf_counter()
    last = {"t": 0.0, "w": t_wall, "step": 0}

    def on_sync(r: Runner):
        if bar is None:
            return
        now = time.perf_counter()
        sps = (r.step_count - last["step"]) / max(now - last["w"], 1e-9)
        bar.update(r.t - last["t"])
        bar.set_postfix_str(f"step {r.step_count}, {sps:.0f} steps/s, dt={r.dt:.3g} s")
        last.update(t=r.t, w=now, step=r.step_count)

    def write_frame(t):
        s = runner.frame_state()
        row = base_diagnostics(s, t, runner.step_count, runner.dt)
        if scene.diagnostics:
            row.update(scene.diagnostics(s, t, solver.kernel, solver.h))
        diag.append(row)
        if traj is not None:
            traj.append(t, s.pos.cpu().numpy(), s.vel.cpu().numpy(), s.rho.cpu().numpy(), s.p.cpu().numpy())
        return row

    rows = [write_frame(0.0)]
    try:
        for t in times[1:]:
            runner.advance_to(t, on_sync)
            rows.append(write_frame(runner.t))
            if cfg.run.max_steps is not None and runner.step_count >= cfg.run.max_steps:
                break
    finally:
        if bar is not None:
            bar.close()
    wall = time.perf_counter() - t_wall
    if cfg.output.plots and scene.plots is not None and cfg.output.trajectory:
        scene.plots(outdir, scene)
    table = {k: np.array([r[k] for r in rows], dtype=float) for k in rows[0]}
    n_fluid = int((scene.state.ptype == FLUID).sum())
    return RunResult(outdir, len(rows), runner.step_count, wall, scene.state.n, n_fluid, table, solver, runner)
