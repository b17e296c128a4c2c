#!/usr/bin/env python3
"""The dataset factory's time outside stepping, on synthetic frames: work files, merge, check.

  python scripts/benchmarks/dataset_io_speed.py --out /tmp/io --members 100            (the dam_break_2d size)
  python scripts/benchmarks/dataset_io_speed.py --out /tmp/io --members 8 --frame-s 0.01

A batch of ``--members`` members of ``--particles`` simulated particles each (``--written`` of them
written), ``--frames`` frames of positions drifting on a lattice (float32; a real dam break
compresses a little better), goes through the pipeline's writer (``torchsph.dataset.stream``) while
a stand-in for stepping sleeps ``--frame-s`` seconds per frame (the stepping thread idle, as while
a GPU steps); ``--at-end`` writes the files after the last frame instead, each member's file by one
thread of a pool (the writer before the stream). Then the merge (``merge.merge``) and the check (a
fresh ``python -m torchsph.dataset.check`` process) of the folder. Prints and writes
OUT/dataset_io_speed.json: the stepping thread's time in the writer, the time after the last frame
(last chunk, moments, close, fsync), the thread-seconds hidden while stepping, merge and check.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import torch

REPO = os.path.abspath(os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", ".."))
sys.path.insert(0, REPO)  # the checkout's torchsph

from torchsph.dataset import layout  # noqa: E402
from torchsph.dataset.stats import default_workers, moments  # noqa: E402
from torchsph.dataset.stream import MemberFile, WorkFileStream  # noqa: E402

BOUNDS = [[0.0, 5.366], [0.0, 3.0]]


def system(members: int, particles: int, written: int, frames: int, seed: int = 0):
    """Frame k of the synthetic system as a function (pos, vel, rho, p tensors), and the types."""
    rng = np.random.default_rng(seed)
    side = int(np.ceil(np.sqrt(particles)))
    lattice = 0.02 * np.stack(np.meshgrid(np.arange(side), np.arange(side)), -1).reshape(-1, 2)[:particles]
    x0 = np.concatenate([lattice + [6.0 * j, 0.0] for j in range(members)])
    u = rng.normal(0.0, 0.5, x0.shape)
    n_fluid = int(0.75 * written)
    ptype = np.where(np.arange(particles) < n_fluid, 0, 1)

    x0t, ut = torch.tensor(x0, dtype=torch.float64), torch.tensor(u, dtype=torch.float64)
    fluid = torch.tensor(np.tile(ptype, members) == 0)[:, None]
    g = torch.tensor([0.0, 4.905], dtype=torch.float64)

    def frame(k):
        t = 0.01 * k
        phase = 7.0 * x0t.flip(1) + 3.0 * t
        pos = x0t + ut * t - t * t * g * fluid + 1e-3 * torch.sin(phase)
        vel = ut + 21e-3 * torch.cos(phase)
        return SimpleNamespace(pos=pos.float(), vel=vel.float(), rho=torch.full((len(x0),), 1000.0),
                               p=torch.zeros(len(x0)))

    return frame, ptype


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True, help="a scratch folder (emptied)")
    ap.add_argument("--members", type=int, default=100)
    ap.add_argument("--particles", type=int, default=8000, help="simulated particles per member")
    ap.add_argument("--written", type=int, default=6722, help="written particles per member")
    ap.add_argument("--frames", type=int, default=401)
    ap.add_argument("--frame-s", type=float, default=34.7 / 400, help="seconds of stepping per frame")
    ap.add_argument("--at-end", action="store_true", help="write the files after the last frame")
    ap.add_argument("--no-check", action="store_true")
    args = ap.parse_args(argv)
    shutil.rmtree(args.out, ignore_errors=True)
    name = layout.folder_name(2, "DAM", args.written, args.frames, "io_speed")
    root = args.out / name
    (root / layout.WORK).mkdir(parents=True)
    M, T = args.members, args.frames
    frame, ptype = system(M, args.particles, args.written, T)
    keep = np.arange(args.particles) < args.written
    files = []
    for j in range(M):
        w = layout.TrajectoryWriter(layout.work_path(root, j), T, ptype[keep], 2,
                                    {"slot": j, "split": "train", "index": j, "seed": j, "params": "{}",
                                     "batch_size": M, "device": "synthetic", "config_hash": "io_speed",
                                     "replaced_seeds": "[]"}, compression=1, fields=[])
        rows = slice(j * args.particles, (j + 1) * args.particles)
        files.append(MemberFile(w, rows, np.array([6.0 * j, 0.0]), np.zeros(2), keep, ptype[keep]))
    rec = {"members": M, "frames": T, "particles": args.particles, "written": args.written,
           "frame_s": args.frame_s, "mode": "at end" if args.at_end else "stream", "workers": default_workers()}
    print(f"dataset_io_speed: {M} members x {T} frames x {args.written} written particles "
          f"({M * T * args.written * 8 / 1e9:.2f} GB of float32 positions), {rec['mode']}", flush=True)
    stream = None
    if not args.at_end:
        stream = WorkFileStream(files, M * args.particles, 2, T, "cpu", torch.float32, bounds=BOUNDS,
                                periodic=[False, False])
    kept = torch.empty((T, M * args.particles, 4)) if args.at_end else None
    t_in = 0.0
    t_step0 = time.perf_counter()
    for k in range(T):
        s = frame(k)  # made before the stand-in for stepping, not timed
        time.sleep(args.frame_s)
        t0 = time.perf_counter()
        if stream is not None:
            stream.store(k, 0.01 * k, s)
        else:
            kept[k] = torch.cat([s.pos, s.vel], 1)
        t_in += time.perf_counter() - t0
    rec["stepping_s"] = time.perf_counter() - t_step0
    rec["stepping_thread_in_writer_s"] = t_in
    t0 = time.perf_counter()
    if stream is not None:
        stream.finish(steps=T * 38, wall_s=rec["stepping_s"], particles_simulated=M * args.particles)
        rec.update({f"hidden_{k}_thread_s": v for k, v in stream.spent.items() if k != "copy"})
        rec.update({f"after_{k}_s": v for k, v in stream.tail.items() if k != "all"})
    else:
        from concurrent.futures import ThreadPoolExecutor

        def commit(j):
            m = files[j]
            a = kept[:, m.rows].numpy()
            pos = np.ascontiguousarray((a[..., :2].astype(np.float64) - m.offset + m.shift).astype(np.float32)[:, keep])
            mom = moments(pos, m.ptype, BOUNDS, [False, False])
            m.writer.write_frames(0.01 * np.arange(T), pos, a[..., 2:4][:, keep], None, None)
            m.writer.commit(moments=mom, steps=T * 38, wall_s=rec["stepping_s"])

        with ThreadPoolExecutor(default_workers()) as pool:
            list(pool.map(commit, range(M)))
    rec["after_stepping_s"] = time.perf_counter() - t0
    info = {"config_hash": "io_speed", "name": name, "recipe": "io_speed", "case": "DAM", "dim": 2, "dx": 0.02,
            "num_particles": args.written, "bounds": BOUNDS, "periodic_boundary_conditions": [False, False],
            "gravity": 9.81, "scene": "synthetic", "num_frames": T, "frame_dt": 0.01,
            "splits": {"train": M - 2 * (M // 4), "valid": M // 4, "test": M // 4},
            "config": {"solver": {"dt": None}, "dataset": {"compression": 1}}}
    layout.atomic_json(root / layout.DATASET_JSON, info)
    from torchsph.dataset.merge import merge

    t0 = time.perf_counter()
    merge(root)
    rec["merge_s"] = time.perf_counter() - t0
    if not args.no_check:
        env = {**os.environ, "PYTHONPATH": os.pathsep.join([REPO, os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep)}
        t0 = time.perf_counter()
        c = subprocess.run([sys.executable, "-m", "torchsph.dataset.check", str(root)], env=env, capture_output=True,
                           text=True)
        rec["check_s"] = time.perf_counter() - t0
        rec["check"] = (c.stdout + c.stderr).strip().splitlines()[-1][:200]
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "torchsph.dataset.check", str(root), "--no-png"], env=env,
                       capture_output=True)
        rec["check_no_png_s"] = time.perf_counter() - t0
    for k, v in rec.items():
        print(f"  {k}: {v:.3f}" if isinstance(v, float) else f"  {k}: {v}")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "dataset_io_speed.json").write_text(json.dumps(rec, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
