"""Checkpoints: the full loop state at an output frame, for restarts that continue bit for bit.

File format: one ``torch.save`` archive (zip) of a dict of CPU tensors and plain values, read back
with ``torch.load(weights_only=True)`` (no code is ever unpickled):

  format    "torchsph-checkpoint";  version  1;  kind  "checkpoint" | "last_good"
  identity  {"scene": YAML of the scene config without t_end, "dtype", "kernel", "h_over_dx"}:
            what must match the config of a resumed run
  frames    frames already in trajectory.h5 / rows in diagnostics.csv at this state
  last_checkpoint_t, last_checkpoint_step   the cadence of ``run.checkpoint_every(_steps)``
  n, dim    particle count and dimension
  runner    ``checkpoint_state(runner)``: state (sorted order), neighbour list and capacities,
            reference positions, carry (t, dt, step, flags, amax, bad_step, and with the spray
            model its moment; a file without the moment resumes with the moment of its state), skin,
            steps_run

Files in the output folder: ``checkpoint.pt`` (the latest regular one) and ``last_good.pt`` (the
state at the start of the frame in which a run blew up). Each is written as ``NAME.tmp``,
fsynced, then renamed over NAME, so a kill at any moment leaves the previous complete file.
"""
from __future__ import annotations

import os
from dataclasses import fields
from pathlib import Path

import torch
from omegaconf import OmegaConf

from .errors import CheckpointError
from .io import fsync_path
from .neighbors import NeighborList
from .runner import Runner, Snapshot
from .state import Carry, ParticleState

FORMAT = "torchsph-checkpoint"
VERSION = 1
CHECKPOINT = "checkpoint.pt"
LAST_GOOD = "last_good.pt"


def checkpoint_state(runner: Runner, last_good: bool = False) -> dict:
    """Everything the loop of ``runner`` depends on, as CPU tensors and plain numbers (its current
    state, or with ``last_good`` the state at the start of the frame that failed)."""
    snap = runner.last_good if last_good else runner.snapshot()
    if snap is None:
        raise ValueError("no last good state to save")

    def cpu(x):
        return None if x is None else x.detach().cpu().clone()

    s, nbrs, carry = snap.s, snap.nbrs, snap.carry
    return {
        "state": {f.name: cpu(getattr(s, f.name)) for f in fields(s)},
        "nbrs": {"idx": cpu(nbrs.idx), "count": cpu(nbrs.count), "overflow": cpu(nbrs.overflow),
                 "order": cpu(nbrs.order), "max_neighbors": int(nbrs.max_neighbors),
                 "cell_capacity": int(nbrs.cell_capacity)},
        "ref_pos": cpu(snap.ref_pos),
        "carry": {k: cpu(getattr(carry, k)) for k in ("t", "dt", "step", "flags", "amax", "bad_step", "moment")
                  if getattr(carry, k) is not None},
        "host": {"t": float(snap.t), "dt": float(snap.dt), "step_count": int(snap.step_count),
                 "steps_run": int(snap.steps_run), "skin": float(snap.skin), "regrowths": int(runner.regrowths)},
    }


def restore(runner: Runner, d: dict) -> Runner:
    """Reinstate a ``checkpoint_state`` dict into ``runner`` (instead of ``runner.start``)."""
    dev = runner.solver.device

    def put(x):
        return None if x is None else x.to(dev)

    host, nb = d["host"], d["nbrs"]
    snap = Snapshot(s=ParticleState(**{k: put(v) for k, v in d["state"].items()}),
                    nbrs=NeighborList(put(nb["idx"]), put(nb["count"]), put(nb["overflow"]), put(nb["order"]),
                                      int(nb["max_neighbors"]), int(nb["cell_capacity"])),
                    ref_pos=put(d["ref_pos"]), carry=Carry(**{k: put(v) for k, v in d["carry"].items()}),
                    t=float(host["t"]), dt=float(host["dt"]), step_count=int(host["step_count"]),
                    steps_run=int(host["steps_run"]), skin=float(host["skin"]))
    runner.resume_from(snap)
    runner.regrowths = int(host.get("regrowths", 0))
    return runner


def identity(cfg) -> dict:
    """The config values a resumed run must share with the run that wrote the checkpoint (h / dx
    as resolved: solver.h_over_dx, or the scene's own)."""
    from .scenes import smoothing_ratio

    scene = OmegaConf.to_container(cfg.scene, resolve=True) if OmegaConf.is_config(cfg.scene) else dict(vars(cfg.scene))
    scene.pop("t_end", None)
    return {"scene": OmegaConf.to_yaml(OmegaConf.create(scene)), "dtype": str(cfg.dtype),
            "kernel": str(cfg.solver.kernel), "h_over_dx": smoothing_ratio(cfg.scene, cfg.solver)}


def save(path: Path, runner, cfg, frames: int, last_t: float, last_step: int, kind: str = "checkpoint") -> Path:
    """Write a checkpoint atomically (temporary name, fsync, rename)."""
    path = Path(path)
    d = {"format": FORMAT, "version": VERSION, "kind": kind, "identity": identity(cfg), "frames": int(frames),
         "last_checkpoint_t": float(last_t), "last_checkpoint_step": int(last_step),
         "n": int(runner.s.n), "dim": int(runner.s.dim),
         "runner": checkpoint_state(runner, last_good=(kind == "last_good"))}
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        torch.save(d, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    fsync_path(path)
    return path


def load(path: Path) -> dict:
    """Read and check a checkpoint; CheckpointError (one line) when missing, truncated or foreign."""
    path = Path(path)
    if path.is_dir():
        path = path / CHECKPOINT
    if not path.exists():
        raise CheckpointError(f"cannot resume: checkpoint {path} does not exist")
    try:
        d = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # zip, unpickling, EOF and OS errors alike
        msg = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        if "Weights only load failed" in msg or len(msg) > 100:
            msg = f"{type(err).__name__}"
        with open(path, "rb") as f:
            zip_magic = f.read(4) == b"PK\x03\x04"
        what = "a truncated or damaged archive" if zip_magic else "a foreign file"
        raise CheckpointError(f"cannot resume: {path} is not a readable torchsph checkpoint ({what}: {msg})") from err
    if not isinstance(d, dict) or d.get("format") != FORMAT:
        raise CheckpointError(f"cannot resume: {path} is not a torchsph checkpoint")
    if d.get("version") != VERSION:
        raise CheckpointError(f"cannot resume: {path} has checkpoint version {d.get('version')}, "
                              f"this torchsph reads version {VERSION}")
    for key in ("identity", "frames", "runner", "n", "dim", "last_checkpoint_t", "last_checkpoint_step"):
        if key not in d:
            raise CheckpointError(f"cannot resume: {path} lacks {key!r} (damaged checkpoint)")
    d["path"] = str(path)
    return d


def latest(outdir: Path) -> Path | None:
    """The checkpoint of ``outdir`` with the latest simulated time (checkpoint.pt wins ties)."""
    best, best_t = None, None
    for name in (CHECKPOINT, LAST_GOOD):
        p = Path(outdir) / name
        if not p.exists():
            continue
        try:
            t = float(load(p)["runner"]["host"]["t"])
        except CheckpointError:
            if best is None:
                best = p  # report the damage on load rather than ignore it
            continue
        if best_t is None or t > best_t:
            best, best_t = p, t
    return best


def resolve(resume, outdir: Path) -> dict | None:
    """The checkpoint asked for by ``run.resume`` (false | true | auto | a path), loaded, or None."""
    if resume is None or resume is False or (isinstance(resume, str) and resume.lower() in ("false", "no", "")):
        return None
    if resume is True or (isinstance(resume, str) and resume.lower() in ("true", "yes", "auto", "latest")):
        p = latest(outdir)
        if p is None:
            if isinstance(resume, str) and resume.lower() == "auto":
                return None
            raise CheckpointError(f"cannot resume: no {CHECKPOINT} or {LAST_GOOD} in {outdir} "
                                  f"(pass run.resume=PATH, or run without run.resume)")
        return load(p)
    return load(Path(str(resume)).expanduser())


def check_compatible(ck: dict, cfg, n: int, dim: int) -> None:
    """The resumed config must describe the same particles as the checkpoint's."""
    mine = identity(cfg)
    theirs = ck["identity"]
    for key in ("scene", "dtype", "kernel", "h_over_dx"):
        if theirs.get(key) != mine[key]:
            if key == "scene":
                a = OmegaConf.create(theirs["scene"])
                b = OmegaConf.create(mine["scene"])
                diff = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
                detail = ", ".join(f"scene.{k}: {a.get(k)} -> {b.get(k)}" for k in diff[:3])
            else:
                detail = f"{'solver.' if key in ('kernel', 'h_over_dx') else ''}{key}: {theirs.get(key)} -> {mine[key]}"
            raise CheckpointError(f"cannot resume from {ck['path']}: it was written with another config ({detail})")
    if ck["n"] != n or ck["dim"] != dim:
        raise CheckpointError(f"cannot resume from {ck['path']}: it holds {ck['n']} particles in {ck['dim']}D, "
                              f"the scene has {n} in {dim}D")
