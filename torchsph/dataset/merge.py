"""The merge: work files -> train.h5, valid.h5, test.h5, metadata.json (+ force.py), idempotently.

``merge(root)`` does nothing (returns None) while a slot lacks its work file. Otherwise it
computes the statistics (``stats.statistics``, all splits), writes each split file under a
temporary name and renames it, writes ``force.py`` for a case with gravity, and writes
``metadata.json`` last: a dataset folder with a metadata.json is complete. The metadata records a
digest of the work files it was made from; a rerun whose digest matches (and whose split files
exist) returns at once, so the merge can be rerun any number of times.

Time stepping in metadata.json (LagrangeBench reads ``dt * write_every`` as the frame spacing):
with a fixed ``solver.dt``, ``dt`` = solver.dt and ``write_every`` = frame_dt / dt (validated to be
a whole number). With adaptive steps the last step before each frame is shortened so that frames
land exactly on t_k = k frame_dt; then ``write_every`` = the mean number of steps per frame over
the dataset (rounded, >= 1) and ``dt`` = frame_dt / write_every, so dt * write_every = frame_dt
exactly. ``frame_dt`` and ``time_stepping`` state it explicitly.
"""
from __future__ import annotations

import hashlib
import json
import platform
from pathlib import Path

import numpy as np
import torch

from .. import __version__
from ..io import git_commit
from . import layout
from .stats import combine, default_workers, statistics


def _digest(files: list[Path], config_hash: str) -> str:
    h = hashlib.sha256(config_hash.encode())
    for p in files:
        st = p.stat()
        h.update(f"{p.name}:{st.st_size}:{st.st_mtime_ns}".encode())
    return h.hexdigest()[:16]


def merge(root: Path, force: bool = False) -> Path | None:
    """Write the splits of the dataset folder ``root`` (see the module docstring)."""
    root = Path(root)
    info = json.loads((root / layout.DATASET_JSON).read_text())
    sizes = info["splits"]
    order, slot = {}, 0
    for split in ("train", "valid", "test"):
        order[split] = list(range(slot, slot + sizes[split]))
        slot += sizes[split]
    files = {s: layout.work_path(root, s) for s in range(slot)}
    missing = [s for s, p in files.items() if not p.exists()]
    if missing:
        print(f"torchsph.dataset: merge waits for {len(missing)} of {slot} trajectories", flush=True)
        return None
    all_files = [files[s] for s in range(slot)]
    digest = _digest(all_files, info["config_hash"])
    meta_path = root / layout.METADATA
    if not force and meta_path.exists():
        try:
            old = json.loads(meta_path.read_text())
        except ValueError:
            old = {}
        if old.get("source_digest") == digest and all((root / f).exists() for f, n in
                                                       zip(layout.SPLIT_FILES.values(), sizes.values()) if n):
            return root
    attrs = [layout.read_attrs(p) for p in all_files]
    stored = [layout.read_moments(p) for p in all_files]
    if all(m is not None for m in stored):  # written beside the positions by the work files' writer
        st = combine(stored)
    else:
        st = statistics(all_files, bounds=info["bounds"], periodic=info["periodic_boundary_conditions"],
                        reopen=layout.read_positions, workers=default_workers())
    cfg = info["config"]
    frame_dt = float(info["frame_dt"])
    T = int(info["num_frames"])
    fixed_dt = cfg["solver"].get("dt")
    if fixed_dt:
        write_every = int(round(frame_dt / fixed_dt))
        dt, stepping = float(fixed_dt), "fixed solver.dt, write_every steps per frame"
    else:
        mean_steps = float(np.mean([a["steps"] for a in attrs])) / (T - 1)
        write_every = max(1, int(round(mean_steps)))
        dt = frame_dt / write_every
        stepping = ("adaptive (CFL) steps, the last one before each frame shortened to land on it; "
                    "dt = frame_dt / write_every, write_every = mean steps per frame")
    level = int(cfg["dataset"].get("compression", 1))
    jobs = [(root / fname, [files[s] for s in order[split]], level) for split, fname in layout.SPLIT_FILES.items()
            if order[split]]
    for split, fname in layout.SPLIT_FILES.items():
        if not order[split]:
            (root / fname).unlink(missing_ok=True)
    for job in jobs:
        layout.write_split(*job, workers=default_workers())
    if info.get("gravity"):
        from ..io import atomic_write_text

        atomic_write_text(root / "force.py", layout.force_py(info["dim"], info["gravity"], frame_dt))
    seeds = {split: [int(attrs[s]["seed"]) for s in order[split]] for split in order}
    replaced = []
    for s in range(slot):
        for f in sorted((root / layout.WORK).glob(f"failed_{s:05d}_seed*.json")):
            rec = json.loads(f.read_text())
            replaced.append({"slot": s, "split": rec["split"], "index": rec["index"], "seed": rec["seed"],
                             "params": rec.get("params"), "error": rec["error"]})
    wall = sum(float(a["wall_s"]) / int(a.get("batch_size", 1)) for a in attrs)
    n = int(info["num_particles"])
    meta = {
        "case": info["case"], "solver": "torchsph (weakly-compressible SPH)",
        "dim": info["dim"], "dx": info["dx"], "dt": dt, "write_every": write_every, "frame_dt": frame_dt,
        "time_stepping": stepping,
        "bounds": info["bounds"], "periodic_boundary_conditions": info["periodic_boundary_conditions"],
        "default_connectivity_radius": 1.45 * info["dx"], "num_particles_max": n,
        "sequence_length_train": T, "sequence_length_test": T,
        "num_trajs_train": sizes["train"], "num_trajs_valid": sizes["valid"], "num_trajs_test": sizes["test"],
        **st,
        "g": info.get("gravity", 0.0), "external_force": bool(info.get("gravity")),
        "scene": info["scene"], "recipe": info["recipe"],
        "particle_types": {"FLUID": 0, "SOLID_WALL": 1},
        "seeds": seeds, "replaced_seeds": replaced,
        "provenance": {"torchsph_version": __version__, "git_commit": git_commit(), "torch": torch.__version__,
                       "python": platform.python_version(), "config_hash": info["config_hash"],
                       "devices": sorted({str(a.get("device", "")) for a in attrs}),
                       "batch_sizes": sorted({int(a.get("batch_size", 1)) for a in attrs}),
                       "wall_s_total": wall, "steps_total": int(sum(int(a["steps"]) for a in attrs)),
                       "config": cfg},
        "source_digest": digest,
    }
    layout.atomic_json(meta_path, meta)
    print(f"torchsph.dataset: merged {slot} trajectories into {root}", flush=True)
    return root
