#!/usr/bin/env python3
"""Dataset generation speed for dam_break_2d: trajectories per hour and particle-steps/s.

  python scripts/benchmarks/dataset_speed.py --out results/dataset_speed/h100            (GPU: solo, B = 1, 8, 32, 100)
  python scripts/benchmarks/dataset_speed.py --out results/dataset_speed/h100 --full     (+ the whole 100-trajectory dataset, timed)
  python scripts/benchmarks/dataset_speed.py --device cpu --H-over-dx 20 --steps 40 --batches 1,8 --out results/dataset_speed/cpu

Cases (each measured on the device given, after ``--warmup`` steps that hold compilation and
CUDA-graph capture):
  solo        one member as its own system (``dataset.batch_size=1``)
  batch B     B members as one system (``torchsph.dataset.batch``), for each B of ``--batches``
  joblib J    (CPU only; ``--jobs J``, default 2) J solo trajectories in J processes at once
Each runs ``--steps`` time steps (the members' own adaptive dt; a trajectory of the recipe, 4 s
at c0 = 50 m/s, takes ``steps_per_trajectory`` steps, estimated from the measured mean dt), and
reports
  particle_steps_per_s   = particles (all members, walls included) x steps / wall
  trajectories_per_hour  = 3600 x members / (steps_per_trajectory x wall / steps)
``--full`` then generates the recipe's whole dataset (100 trajectories, 401 frames) into a new
folder ``OUT/full/<date_time>`` with ``dataset.batch_size=--full-batch`` (default auto) and records its wall time
and phases: stepping (host_copy: the stepping loop's frame copies to the host, inside it), the work
files' time after stepping (write: last frames, moments, close, fsync), the thread-seconds of
writing hidden behind stepping (hidden_*), merge and check.

Results are written after every case into OUT/dataset_speed.json (a list of records with the
device name, torch version and date) and OUT/dataset_speed.md (a table); progress is printed as
it goes. ``--set key=value`` passes overrides to the dataset config (e.g. solver.compile_scope=step).
"""
from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import sys
import time
import traceback
from pathlib import Path

import torch

REPO = os.path.abspath(os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", ".."))
sys.path.insert(0, REPO)  # the checkout's torchsph

T_TRAJECTORY = 4.0  # s: 401 frames 0.01 s apart
PROFILE = False  # --profile: a kernel table of each case


def compose(overrides):
    from hydra import compose as hcompose
    from hydra import initialize_config_dir

    from torchsph.config import conf_dir
    from torchsph.dataset.config import register

    register()
    with initialize_config_dir(config_dir=str(conf_dir()), version_base=None):
        return hcompose(config_name="dataset_app", overrides=list(overrides))


def device_name(device: str) -> str:
    if device.startswith("cuda"):
        return torch.cuda.get_device_name(torch.device(device))
    return f"{platform.processor() or platform.machine()} CPU, {torch.get_num_threads()} threads"


def sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def time_members(overrides: list[str], B: int, steps: int, warmup: int, device: str) -> dict:
    """Run B members as one system for ``warmup`` + ``steps`` steps; the timed part's figures."""
    from torchsph.dataset.batch import combine, groups
    from torchsph.dataset.config import seed_of
    from torchsph.dataset.generate import DTYPES, make_member
    from torchsph.runner import Runner
    from torchsph.solver import Solver

    cfg = compose(overrides)
    ds = cfg.dataset
    if device.startswith("cuda"):
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats()
    t_build = time.perf_counter()
    members = [make_member(cfg, k, "train", k, seed_of(ds, k, 0)) for k in range(B)]
    h = cfg.solver.h_over_dx * members[0].scene.dx
    scene, lay = combine([m.scene for m in members], h)
    grp = groups(lay, scene.state.ptype.numpy(), cfg.device, DTYPES[cfg.dtype])  # per-member checks, as generated
    solver = Solver(scene, cfg.solver, cfg.device, DTYPES[cfg.dtype], tuple(cfg.run.density_bounds),
                    max_retired_fraction=cfg.run.max_retired_fraction, groups=grp)
    runner = Runner(solver, cfg.run.sync_every, warmup)
    runner.start()
    build_s = time.perf_counter() - t_build
    t0 = time.perf_counter()
    runner.advance_to(T_TRAJECTORY)
    sync(device)
    setup_s = time.perf_counter() - t0
    s0, tt0 = runner.step_count, runner.t
    runner.max_steps = warmup + steps
    t1 = time.perf_counter()
    runner.advance_to(T_TRAJECTORY)
    sync(device)
    wall = time.perf_counter() - t1
    n_steps = runner.step_count - s0
    mean_dt = (runner.t - tt0) / max(n_steps, 1)
    steps_per_traj = T_TRAJECTORY / mean_dt
    n = scene.state.n
    if PROFILE:  # the kernels of 20 more steps, by GPU time
        from torch.profiler import ProfilerActivity, profile

        acts = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if device.startswith("cuda") else [])
        runner.max_steps = runner.step_count + 20
        with profile(activities=acts) as prof:
            runner.advance_to(T_TRAJECTORY)
            sync(device)
        key = "self_cuda_time_total" if device.startswith("cuda") else "self_cpu_time_total"
        print(f"dataset_speed: profile of 20 steps, {B} member(s):\n"
              + prof.key_averages().table(sort_by=key, row_limit=18), flush=True)
    mem = torch.cuda.max_memory_allocated() / 2**20 if device.startswith("cuda") else None
    return {"members": B, "particles": n, "particles_per_member": n // B, "steps": n_steps, "wall_s": wall,
            "setup_s": setup_s, "build_s": build_s, "s_per_step": wall / max(n_steps, 1),
            "particle_steps_per_s": n * n_steps / wall, "mean_dt": mean_dt,
            "steps_per_trajectory": steps_per_traj,
            "trajectories_per_hour": 3600.0 * B / (steps_per_traj * wall / max(n_steps, 1)),
            "interactions": solver.interactions, "neighbors": solver.backend, "compiled": solver.compiled,
            "cuda_graphs": solver.use_graphs, "max_memory_MiB": mem}


def _solo_job(args):
    overrides, steps, warmup = args
    torch.set_num_threads(1)
    return time_members(overrides, 1, steps, warmup, "cpu")


def time_joblib(overrides: list[str], jobs: int, steps: int, warmup: int) -> dict:
    """``jobs`` solo members in ``jobs`` processes at once (one thread each): the aggregate rate."""
    from joblib import Parallel, delayed

    t0 = time.perf_counter()
    recs = Parallel(n_jobs=jobs)(delayed(_solo_job)((overrides, steps, warmup)) for _ in range(jobs))
    total = time.perf_counter() - t0
    wall = max(r["wall_s"] for r in recs)
    n = sum(r["particles"] for r in recs)
    spt = recs[0]["steps_per_trajectory"]
    steps_done = min(r["steps"] for r in recs)
    return {"members": jobs, "particles": n, "particles_per_member": recs[0]["particles"], "steps": steps_done,
            "wall_s": wall, "setup_s": total - wall, "s_per_step": wall / max(steps_done, 1),
            "particle_steps_per_s": n * steps_done / wall, "mean_dt": recs[0]["mean_dt"], "steps_per_trajectory": spt,
            "trajectories_per_hour": 3600.0 * jobs / (spt * wall / max(steps_done, 1)),
            "interactions": recs[0]["interactions"], "neighbors": recs[0]["neighbors"],
            "compiled": recs[0]["compiled"], "cuda_graphs": False, "max_memory_MiB": None}


PHASES = {  # the generator's log lines (torchsph.dataset.pipeline.log) -> record keys (s)
    "stepping_s": r"steps in ([0-9.]+) s \(",
    "first_frame_s": r"first frame interval ([0-9.]+) s",
    "host_copy_s": r"frames to the host ([0-9.]+) s of it",
    "write_s": r"work file\(s\) written in ([0-9.]+) s after stepping",
    "write_last_frames_s": r"\(last frames ([0-9.]+),",
    "write_moments_s": r", moments ([0-9.]+),",
    "write_close_s": r", close ([0-9.]+),",
    "write_fsync_s": r", fsync ([0-9.]+) s;",
    "hidden_thread_s": r"while stepping ([0-9.]+) thread-s",
    "hidden_prepare_thread_s": r"thread-s: prepare ([0-9.]+),",
    "hidden_compress_thread_s": r", compress ([0-9.]+),",
    "hidden_write_thread_s": r", write ([0-9.]+), sync",
    "hidden_sync_thread_s": r", sync ([0-9.]+)\)",
    "batch_s": r"\), ([0-9.]+) s in all",
    "job_s": r"this job: \d+ trajectories in ([0-9.]+) s",
    "merge_s": r"merge: ([0-9.]+) s",
}


def phases(log: str) -> dict:
    """Seconds per phase from a dataset job's log (summed over batches where there are several)."""
    import re

    out = {}
    for key, pat in PHASES.items():
        vals = [float(v) for v in re.findall(pat, log)]
        if vals:
            out[key] = round(sum(vals), 3)
    return out


def time_full(overrides: list[str], out: Path, batch) -> dict:
    """The recipe's whole dataset as a user makes it: ``python -m torchsph.dataset ...`` then
    ``python -m torchsph.dataset.check DIR``, each a fresh process, into a fresh folder (a rerun
    must not resume); wall_s is from the first command's start to the check's end."""
    import subprocess

    out = out / datetime.datetime.now().strftime("%Y%m%d_%H%M%S")
    out.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([REPO, os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep)}
    gen_cmd = [sys.executable, "-m", "torchsph.dataset", *overrides, f"output.dir={out}",
               f"dataset.batch_size={batch}", f"hydra.run.dir={out / 'hydra'}"]
    t0 = time.perf_counter()
    g = subprocess.run(gen_cmd, env=env, capture_output=True, text=True)
    gen = time.perf_counter() - t0
    (out / "generate.log").write_text(g.stdout + g.stderr)
    if g.returncode != 0:
        raise RuntimeError(f"the dataset command failed ({g.returncode}): {(g.stderr.strip().splitlines() or [''])[-1]}")
    roots = [p for p in out.iterdir() if p.is_dir() and (p / "metadata.json").exists()]
    if len(roots) != 1:
        raise RuntimeError(f"expected one finished dataset folder in {out}, found {len(roots)}")
    root = roots[0]
    t1 = time.perf_counter()
    c = subprocess.run([sys.executable, "-m", "torchsph.dataset.check", str(root)], env=env, capture_output=True,
                       text=True)
    wall, check_s = time.perf_counter() - t0, time.perf_counter() - t1
    (out / "check.log").write_text(c.stdout + c.stderr)
    if c.returncode != 0:
        raise RuntimeError(f"the check failed ({c.returncode}): {(c.stdout + c.stderr).strip().splitlines()[-1]}")
    meta = json.loads((root / "metadata.json").read_text())
    n_traj = meta["num_trajs_train"] + meta["num_trajs_valid"] + meta["num_trajs_test"]
    retired = 0
    import h5py

    for split in ("train", "valid", "test"):
        if (root / f"{split}.h5").exists():
            with h5py.File(root / f"{split}.h5") as f:
                retired += sum(int((f[k]["retired_frame"][()] >= 0).sum()) for k in f if "retired_frame" in f[k])
    return {"members": n_traj, "particles": meta["num_particles_max"], "wall_s": wall, "generate_s": gen,
            "check_s": check_s, **phases(g.stdout + g.stderr),
            "retired_particles": retired, "replaced_fraction": len(meta["replaced_seeds"]) / max(
                n_traj + len(meta["replaced_seeds"]), 1),
            "recipe": meta["recipe"], "num_frames": meta["sequence_length_train"],
            "trajectories_per_hour": 3600.0 * n_traj / wall, "steps_total": meta["provenance"]["steps_total"],
            "batch_sizes": meta["provenance"]["batch_sizes"], "dataset": str(root),
            "fields": ["position"] + list(meta["provenance"]["config"]["dataset"].get("fields") or []),
            "replaced_seeds": len(meta["replaced_seeds"]), "command": " ".join(gen_cmd[1:])}


def write(out: Path, records: list[dict], header: dict) -> None:
    out.mkdir(parents=True, exist_ok=True)
    tmp = out / "dataset_speed.json.tmp"
    tmp.write_text(json.dumps({**header, "records": records}, indent=1))
    os.replace(tmp, out / "dataset_speed.json")
    lines = [f"# dam_break_2d dataset generation speed", "",
             f"{header['device_name']}, torch {header['torch']}, {header['date']}, H/dx = {header['H_over_dx']}, "
             f"overrides: {' '.join(header['overrides']) or 'none'}", "",
             "| case | members | particles | steps timed | s/step | particle-steps/s | steps/trajectory | "
             "trajectories/hour | vs solo |",
             "|---|---|---|---|---|---|---|---|---|"]
    solo = next((r for r in records if r["case"] == "solo" and "error" not in r), None)
    for r in records:
        if "error" in r:
            lines.append(f"| {r['case']} | {r.get('members', '')} | | | | | | failed: {r['error']} | |")
            continue
        if r["case"].startswith("full"):
            lines.append(f"| {r['case']}: {r.get('recipe', '')} ({r['members']} trajectories, batch {r['batch_sizes']}; "
                         f"{r['replaced_seeds']} seeds replaced, {r.get('retired_particles', '?')} particles retired) "
                         f"| {r['members']} | {r['particles']:,} each | {r['steps_total']:,} (all) | | | | "
                         f"{r['trajectories_per_hour']:.3g} (wall {r['wall_s']:.0f} s to a checked dataset) | |")
            split = ", ".join(f"{k[:-2].replace('_', ' ')} {r[k]:.1f} s" for k in (
                "stepping_s", "first_frame_s", "host_copy_s", "write_s", "write_last_frames_s", "write_moments_s", "write_close_s",
                "write_fsync_s", "hidden_thread_s", "batch_s", "job_s", "merge_s", "check_s") if k in r)
            if split:
                lines.append(f"| &nbsp; phases of {r['case']} | | | | | | | {split} | |")
            continue
        ratio = f"{r['trajectories_per_hour'] / solo['trajectories_per_hour']:.2f}x" if solo else ""
        lines.append(f"| {r['case']} | {r['members']} | {r['particles']:,} | {r['steps']} | {r['s_per_step']:.3g} | "
                     f"{r['particle_steps_per_s']:.3g} | {r['steps_per_trajectory']:.0f} | "
                     f"{r['trajectories_per_hour']:.3g} | {ratio} |")
    tmp = out / "dataset_speed.md.tmp"
    tmp.write_text("\n".join(lines) + "\n")
    os.replace(tmp, out / "dataset_speed.md")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--H-over-dx", type=float, default=50.0, help="resolution (the recipe's 50: 5,000 fluid particles)")
    ap.add_argument("--batches", default="1,8,32,100", help="batch sizes B (1 is the solo case)")
    ap.add_argument("--steps", type=int, default=None, help="timed steps per case (default 1000 on GPUs, 50 on CPUs)")
    ap.add_argument("--warmup", type=int, default=None, help="untimed steps first (default 30 on GPUs, 5 on CPUs)")
    ap.add_argument("--jobs", type=int, default=2, help="joblib processes of the CPU case (0: none)")
    ap.add_argument("--full", action="store_true", help="also generate the whole dataset, timed")
    ap.add_argument("--profile", action="store_true", help="print the kernels of 20 more steps of each case")
    ap.add_argument("--full-batch", default="auto", help="dataset.batch_size of the --full run")
    ap.add_argument("--full-recipes", default="dam_break_2d", help="recipes of --full, comma-separated "
                    "(their own resolution; e.g. dam_break_2d,dam_break_3d)")
    ap.add_argument("--full-repeat", type=int, default=1, help="runs of each --full recipe, each in a fresh folder "
                    "(the first on a fresh machine pays torch.compile; the next find its cache, as a user's second run)")
    ap.add_argument("--set", action="append", default=[], help="an override for the dataset config (repeatable)")
    args = ap.parse_args(argv)
    global PROFILE
    PROFILE = args.profile
    gpu = args.device.startswith("cuda")
    steps = args.steps or (1000 if gpu else 50)
    warmup = args.warmup if args.warmup is not None else (30 if gpu else 5)
    overrides = ["dataset=dam_break_2d", f"scene.H_over_dx={args.H_over_dx}", f"device={args.device}", *args.set]
    header = {"device": args.device, "device_name": device_name(args.device), "torch": torch.__version__,
              "date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
              "H_over_dx": args.H_over_dx, "overrides": args.set, "steps": steps, "warmup": warmup}
    print(f"dataset_speed: {header['device_name']}, torch {header['torch']}", flush=True)
    records: list[dict] = []
    cases = [("solo" if b == 1 else f"batch {b}", b) for b in (int(x) for x in args.batches.split(",") if x.strip())]
    if not gpu and args.jobs > 0:
        cases.append((f"joblib {args.jobs} jobs", -args.jobs))
    for name, b in cases:
        print(f"dataset_speed: {name} ...", flush=True)
        try:
            rec = time_joblib(overrides, -b, steps, warmup) if b < 0 else time_members(overrides, b, steps, warmup,
                                                                                     args.device)
            rec = {"case": name, **rec}
            print(f"dataset_speed: {name}: {rec['particles']:,} particles, {rec['s_per_step'] * 1e3:.3g} ms/step, "
                  f"{rec['particle_steps_per_s']:.3g} particle-steps/s, {rec['trajectories_per_hour']:.3g} "
                  f"trajectories/hour", flush=True)
        except Exception as err:  # a case that cannot run (e.g. out of memory) is recorded, the rest go on
            traceback.print_exc()
            rec = {"case": name, "members": abs(b), "error": f"{type(err).__name__}: {str(err).splitlines()[0][:200]}"}
            if gpu:
                torch.cuda.empty_cache()
        records.append(rec)
        write(args.out, records, header)
    runs = [(recipe, k) for recipe in (args.full_recipes.split(",") if args.full else [])
            for k in range(max(1, args.full_repeat))]
    for recipe, k in runs:
        name = ("full" if recipe == "dam_break_2d" else f"full {recipe}") + (f" (run {k + 1})" if k else "")
        print(f"dataset_speed: {name}: the whole {recipe} dataset ...", flush=True)
        over = ([f"dataset={recipe}", f"device={args.device}", *args.set] if recipe != "dam_break_2d" else overrides)
        try:
            rec = {"case": name, **time_full(over, args.out / "full" / recipe, args.full_batch)}
            print(f"dataset_speed: {name}: {rec['members']} trajectories in {rec['wall_s']:.1f} s to a checked dataset, "
                  f"{rec['replaced_seeds']} seed(s) replaced, {rec['retired_particles']} particle(s) retired", flush=True)
        except Exception as err:
            traceback.print_exc()
            rec = {"case": name, "error": f"{type(err).__name__}: {str(err).splitlines()[0][:200]}"}
        records.append(rec)
        write(args.out, records, header)
    print(f"dataset_speed: results in {args.out}/dataset_speed.md", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
