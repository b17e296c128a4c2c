"""Speed against error: the trained GNS surrogate against SPH at the dataset resolution and coarser.

    python scripts/benchmarks/surrogate_vs_sph.py --ckpt RUN/last.ckpt --dataset DIR/2D_DAM_5740_... \
        --resolutions 50 25 12.5 --traj 0 --frames 401 --device cuda --out results/benchmarks/surrogate_vs_sph

For one test trajectory k of a torchsph dam-break dataset:
  reference  the trajectory in the dataset (SPH at the dataset's resolution), frames 0..F-1
  SPH at H/dx = r for every r of --resolutions: the same initial condition (the trajectory's seed
             and drawn parameters, rebuilt by torchsph.dataset.generate.make_member with only
             scene.H_over_dx changed) simulated by torchsph.dataset.generate.simulate, frames at the
             same times; without the dataset's provenance (or with --default-scene) the default dam
             break of ``torchsph.app.compose(["scene=dam_break", "scene.H_over_dx=r"])`` is run
             with ``torchsph.app.run`` instead, and its finest run is the reference
  GNS        rolled out from the reference's first 6 frames to frame F-1 (walls follow the reference)
Time per frame: SPH wall time of the time loop / (F - 1) frames (compilation included, as a user
sees it; a warm-up run is not made); GNS wall time of the rollout / its steps, after a 2-step warm-up,
device synchronised. Errors against the reference over frames 6..F-1 (the frames the GNS predicts):
  pos_mse    mean squared fluid-particle position error, particles matched by index (only where the
             particle set is the reference's: the GNS, and SPH at the dataset resolution)
  sinkhorn   Sinkhorn divergence between the fluid particle clouds (uniform weights, squared distance,
             reg 0.1; torchsph.surrogate.metrics), mean over every --stride-th frame: it compares
             distributions, so it is fair between resolutions with different particle counts
  front_rms  RMS of (x_front - x_front,ref) / H, x_front the largest fluid x (the surge front)
Writes --out/surrogate_vs_sph.{md,json,png}; prints each row as it is measured. Bounded by
--frames (frames simulated and rolled out) and --max-sph-particles (coarser resolutions only above it).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def log(msg: str) -> None:
    print(msg, flush=True)


def _sync(device):
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize()


def reference(dataset: Path, split: str, k: int, frames: int):
    with h5py.File(dataset / f"{split}.h5", "r") as f:
        keys = sorted(f.keys())
        g = f[keys[k]]
        pos = np.asarray(g["position"][:frames], dtype=np.float64)
        ptype = np.asarray(g["particle_type"][:])
        attrs = {a: (v.item() if hasattr(v, "item") else v) for a, v in g.attrs.items()}
    return pos, ptype, attrs


def sph_same_ic(meta: dict, attrs: dict, H_over_dx: float, frames: int, frame_dt: float, device: str):
    """Fluid positions (frames, Nf, dim) of the trajectory's initial condition at another resolution."""
    from torchsph.config import conf_dir
    from torchsph.dataset.generate import make_member, simulate
    from hydra import compose, initialize_config_dir

    conf = meta["provenance"]["config"]
    over = [f"dataset={conf['dataset']['name']}", f"device={device}"]
    for k, v in conf.get("scene", {}).items():
        if k != "name" and isinstance(v, (int, float, bool)) and not isinstance(v, dict):
            over.append(f"scene.{k}={v}")
    over = [o for o in over if not o.startswith("scene.H_over_dx=")] + [f"scene.H_over_dx={H_over_dx}"]
    from torchsph.dataset import config as dcfg  # registers the dataset schemas

    for name in ("register", "register_configs"):
        if hasattr(dcfg, name):
            getattr(dcfg, name)()
            break
    with initialize_config_dir(config_dir=str(conf_dir()), version_base=None):
        cfg = compose("dataset_app", overrides=over)
    params = json.loads(attrs["params"]) if isinstance(attrs.get("params"), str) else dict(attrs.get("params", {}))
    m = make_member(cfg, int(attrs.get("slot", 0)), "test", int(attrs.get("index", 0)), int(attrs["seed"]), params)
    fluid = m.scene.state.ptype.numpy() == 0
    out = []

    def on_frame(i, t, s):
        out.append(s.pos.detach().cpu().numpy()[fluid] + m.shift)

    res = simulate(cfg, m.scene, frames, frame_dt, on_frame)
    return np.asarray(out), res.wall_s, int(fluid.sum()), res.steps


def sph_default(H_over_dx: float, frames: int, frame_dt: float, device: str, outdir: Path):
    from torchsph.app import compose, run

    t_end = (frames - 1) * frame_dt
    cfg = compose(["scene=dam_break", f"scene.H_over_dx={H_over_dx}", f"scene.t_end={t_end}",
                   f"output.frame_dt={frame_dt}", "output.plots=false", "output.progress=false", f"device={device}",
                   "run.overwrite=true"])
    res = run(cfg, outdir / f"sph_H{H_over_dx:g}", progress=False)
    with h5py.File(outdir / f"sph_H{H_over_dx:g}" / "trajectory.h5", "r") as f:
        g = f["00000"]
        pos = np.asarray(g["position"][:frames], dtype=np.float64)
        fluid = np.asarray(g["particle_type"][:]) == 0
    return pos[:, fluid], res.wall_s, int(fluid.sum()), res.steps


def errors(fluid: np.ndarray, ref: np.ndarray, H: float, stride: int, device: str, start: int = 6) -> dict:
    from torchsph.surrogate.metrics import sinkhorn

    n = min(len(fluid), len(ref))
    a, b = fluid[start:n], ref[start:n]
    out = {"pos_mse": float(((a - b) ** 2).mean()) if a.shape == b.shape else None}
    out["sinkhorn"] = sinkhorn(torch.as_tensor(a, device=device), torch.as_tensor(b, device=device), stride) \
        if n > start else None
    out["front_rms"] = float(np.sqrt(np.mean(((a[..., 0].max(1) - b[..., 0].max(1)) / H) ** 2))) if n > start else None
    return out


def surrogate(ckpt: Path, dataset: Path, pos: np.ndarray, ptype: np.ndarray, device: str):
    from torchsph.surrogate.rollout import load_module
    from torchsph.surrogate.simulator import RolloutDiverged, rollout

    module = load_module(ckpt, dataset, device)
    sim = module.simulator(device)
    I = module.I
    window = torch.as_tensor(pos.transpose(1, 0, 2), dtype=torch.float32, device=device)[None]
    pt = torch.as_tensor(ptype, dtype=torch.long, device=device)[None]
    steps = window.shape[2] - I
    rollout(sim, window, pt, min(2, steps))  # warm-up: graph capacity, compilation
    _sync(device)
    t0 = time.perf_counter()
    diverged = None
    try:
        pred = rollout(sim, window, pt, steps)
    except RolloutDiverged as err:  # the frames before it are kept and compared; the row says so
        pred, diverged = err.pred, err.step
    _sync(device)
    wall = time.perf_counter() - t0
    full = np.concatenate([pos[:I], pred[0].cpu().double().numpy()])
    return full, wall, steps, diverged


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ckpt", type=Path, required=True)
    ap.add_argument("--dataset", type=Path, required=True)
    ap.add_argument("--split", default="test")
    ap.add_argument("--traj", type=int, default=0, help="trajectory number in the split")
    ap.add_argument("--resolutions", type=float, nargs="+", default=[50, 25, 12.5], help="SPH H/dx to run")
    ap.add_argument("--frames", type=int, default=None, help="frames to simulate / roll out (default: all)")
    ap.add_argument("--stride", type=int, default=10, help="every n-th frame for the Sinkhorn divergence")
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--default-scene", action="store_true", help="run the default dam break, not the trajectory's IC")
    ap.add_argument("--max-sph-particles", type=int, default=None, help="skip SPH runs with more fluid particles")
    ap.add_argument("--out", type=Path, default=Path("results/benchmarks/surrogate_vs_sph"))
    a = ap.parse_args(argv)
    a.out.mkdir(parents=True, exist_ok=True)
    meta = json.loads((a.dataset / "metadata.json").read_text())
    frame_dt = float(meta["dt"]) * float(meta["write_every"])
    with h5py.File(a.dataset / f"{a.split}.h5", "r") as f:
        T = f[sorted(f.keys())[a.traj]]["position"].shape[0]
    frames = T if a.frames is None else min(T, a.frames)
    pos, ptype, attrs = reference(a.dataset, a.split, a.traj, frames)
    H = float(meta.get("provenance", {}).get("config", {}).get("scene", {}).get("H", 1.0))
    same_ic = not a.default_scene and "provenance" in meta and "seed" in attrs
    dev_name = torch.cuda.get_device_name() if str(a.device).startswith("cuda") else f"cpu x{torch.get_num_threads()} threads"
    log(f"surrogate_vs_sph: {a.dataset.name} {a.split}[{a.traj}], {frames} frames of {frame_dt:g} s, device {dev_name}, "
        f"{'the trajectory' if same_ic else 'the default dam break'}'s initial condition")
    rows, ref_fluid = [], pos[:, ptype == 0]
    sph_runs = {}
    for r in sorted(a.resolutions, reverse=True):
        log(f"  SPH H/dx = {r:g} ...")
        try:
            if same_ic:
                fl, wall, nf, steps = sph_same_ic(meta, attrs, r, frames, frame_dt, a.device)
            else:
                fl, wall, nf, steps = sph_default(r, frames, frame_dt, a.device, a.out)
        except Exception as err:  # one failed resolution does not lose the others
            log(f"    failed: {type(err).__name__}: {err}")
            continue
        sph_runs[r] = fl
        if a.max_sph_particles is not None and nf > a.max_sph_particles:
            log(f"    {nf} fluid particles above --max-sph-particles; kept for timing only")
        rows.append({"method": f"SPH H/dx={r:g}", "fluid_particles": nf, "steps": steps,
                     "time_per_frame_s": wall / max(frames - 1, 1), "wall_s": wall})
        log(f"    {nf} fluid particles, {steps} steps, {wall:.1f} s, {rows[-1]['time_per_frame_s'] * 1e3:.2f} ms/frame")
    if not same_ic:  # the finest own run is the reference, the GNS starts from it (walls of the dataset)
        if not sph_runs:
            log("no SPH run succeeded")
            return 1
        ref_fluid = sph_runs[max(sph_runs)]
        walls = pos[:1, ptype != 0].repeat(len(ref_fluid), 0)
        pos = np.concatenate([ref_fluid, walls], 1)
        ptype = np.concatenate([np.zeros(ref_fluid.shape[1], int), ptype[ptype != 0]])
    log("  GNS rollout ...")
    pred, wall, steps, diverged = surrogate(a.ckpt, a.dataset, pos, ptype, a.device)
    # a diverged rollout: its time per frame over every step it took, its errors over the frames before
    rows.append({"method": "GNS" if diverged is None else f"GNS (diverged at step {diverged})",
                 "fluid_particles": int((ptype == 0).sum()), "steps": steps, "diverged_at_step": diverged,
                 "time_per_frame_s": wall / steps, "wall_s": wall,
                 **errors(pred[:, ptype == 0], ref_fluid[:len(pred)], H, a.stride, a.device)})
    log(f"    {steps} steps in {wall:.2f} s, {rows[-1]['time_per_frame_s'] * 1e3:.2f} ms/frame"
        + ("" if diverged is None else f"; diverged at step {diverged}"))
    for row in rows:
        if row["method"].startswith("SPH"):
            row.update(errors(sph_runs[float(row["method"].split("=")[1])], ref_fluid, H, a.stride, a.device))
    meta_out = {"dataset": str(a.dataset), "split": a.split, "traj": a.traj, "frames": frames, "device": dev_name,
                "torch": torch.__version__, "date": time.strftime("%Y-%m-%d"), "same_initial_condition": same_ic,
                "rows": rows}
    (a.out / "surrogate_vs_sph.json").write_text(json.dumps(meta_out, indent=1))
    fmt = lambda v: "-" if v is None else f"{v:.3g}"  # noqa: E731
    lines = [f"Surrogate against SPH: {a.dataset.name}, {a.split} trajectory {a.traj}, {frames} frames, {dev_name}, "
             f"torch {torch.__version__}, {meta_out['date']}", "",
             "| method | fluid particles | time / frame (ms) | pos MSE | Sinkhorn | front RMS / H |", "|---|---|---|---|---|---|"]
    for row in sorted(rows, key=lambda r: r["time_per_frame_s"]):
        lines.append(f"| {row['method']} | {row['fluid_particles']} | {row['time_per_frame_s'] * 1e3:.3g} | "
                     f"{fmt(row.get('pos_mse'))} | {fmt(row.get('sinkhorn'))} | {fmt(row.get('front_rms'))} |")
    (a.out / "surrogate_vs_sph.md").write_text("\n".join(lines) + "\n")
    log("\n".join(lines))
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, axes = plt.subplots(1, 2, figsize=(9, 3.6))
        for ax, key, label in ((axes[0], "sinkhorn", "Sinkhorn divergence (m^2)"), (axes[1], "front_rms", "front RMS / H")):
            for row in rows:
                if row.get(key) is not None:
                    ax.loglog(row["time_per_frame_s"] * 1e3, max(row[key], 1e-12), "o" if row["method"].startswith("GNS") else "s",
                              label=row["method"])
            ax.set_xlabel("time per frame (ms)")
            ax.set_ylabel(label)
            ax.grid(True, which="both", alpha=0.3)
        axes[0].legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(a.out / "surrogate_vs_sph.png", dpi=130)
    except Exception as err:  # the table matters more than the picture
        log(f"plot failed: {err}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
