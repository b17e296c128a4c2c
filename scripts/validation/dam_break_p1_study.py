#!/usr/bin/env python
"""The 2D dam break's wall pressure at Buchner's sensor P1 (y = 0.267 H) against the experiment,
over model variants, sensors and resolutions.

Every run records, per output frame, the pressure at P1 by each sensor of the scene
(``torchsph.scenes.dam_break``: Shepard interpolation at the wall face with h and with 2h, the
extrapolated pressure of the wall particles behind the sensor, the mean pressure of the fluid
within one kernel radius of the wall face, the normal force of the fluid on the wall there, and
two sensors placed as published simulations of this case place theirs: at y = 0.2 H, and over
0.117-0.267 H with 2h), the
pressure at P2, the run-up height at the wall and the vertical velocity of the fluid at P1. For
each (variant, resolution) this script reports, in units of rho g H,
  * the P1 window means over t* = t sqrt(g/H) in 2.3-2.6 (impact), 2.6-3, 3-4, 4-5 (plateau),
    against the means of Buchner's curve over the same windows
    (torchsph/data/dambreak_buchner2002_wall_pressure_exp.csv, TrixiParticles' digitisation);
  * the impact rise: the first t* at which P1 reaches 0.3 rho g H (Buchner: 2.573 interpolated)
    and the impact peak (largest P1 over t* 2.3-3.5);
  * with ``scene.probe_every``: the same from the every-step probe (probes.csv);
  * the front figures of validate_dam_break.py (error against the H/400 reference, wall arrival).
It writes results/validation/dam_break_p1_study.{md,json}, and per run a picture of P1 by each
sensor, P2 against the experiment and the run-up (results/validation/dam_break_p1_<variant>_H<n>.png).
A run whose record exists in --outdir is not run again; its figures are computed again from its
diagnostics (delete its folder to redo the run); a run that was stopped before its end continues
from its last checkpoint (one every 0.1 simulated s). ``--recompute NAME:H:RUN_DIR`` makes the record
of a finished run that wrote a trajectory, its sensors evaluated on the stored frames.

    python scripts/validation/dam_break_p1_study.py --resolutions 20 --variants default tension c0_100
    python scripts/validation/dam_break_p1_study.py --resolutions --runs default:40:3 trixi:40:3.2
    python scripts/validation/dam_break_p1_study.py --device cuda --resolutions 40 80 160 320 --variants default tension
    python scripts/validation/dam_break_p1_study.py --list      # the variants and their overrides
"""
from __future__ import annotations

import argparse
import datetime
import json
import math
import platform
import shlex
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]  # the repository
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from torchsph.checkpoint import CHECKPOINT  # noqa: E402
from torchsph.io import read_table, write_report  # noqa: E402

from validate_dam_break import RISE, WINDOWS, evaluate, exp_series, p1_figures  # noqa: E402

G, H, RHO0 = 9.81, 1.0, 1000.0
CHECKPOINT_EVERY_S = 0.1  # simulated seconds between the checkpoints of a run (16 to t* = 5)
SENSORS = ("p_wall_P1", "p_P1_shepard", "p_P1_shepard_2h", "p_P1_wall", "p_P1_fluid", "p_P1_force", "p_P1_low",
           "p_P1_span")
# model variants: Hydra overrides on top of the scene's defaults
VARIANTS = {
    "default": [],
    "tension": ["scene.tension=true"],
    "no_kgc": ["scene.kernel_correction=false"],
    "plain": ["scene.kernel_correction=false", "scene.tension=true", "scene.alpha=0.02"],
    "alpha_0.02": ["scene.alpha=0.02"],
    "alpha_0.05": ["scene.alpha=0.05"],
    "delta_0": ["scene.delta=0"],
    "c0_80": ["scene.c0=80"],
    "c0_100": ["scene.c0=100"],
    "h_2dx": ["solver.h_over_dx=2.0"],
    "every_step": ["scene.probe_every=1"],
    "trixi": ["scene.gamma=1", "scene.c0=62.6", "scene.tension=true", "scene.kernel_correction=false",
              "scene.alpha=0.02", "solver.h_over_dx=2.0"],
}


def exp_p1():
    """Buchner's P1 (t*, p / (rho g H)), finite points in time order."""
    return exp_series("trixi_t", "trixi_P1")


def exp_p2():
    return exp_series("trixi_t_P2", "trixi_P2")


def experiment_figures():
    te, pe = exp_p1()
    return p1_figures(te, pe)


def analyse(outdir: Path) -> dict:
    """The P1 figures of every sensor of one finished run in ``outdir``, and its front figures."""
    d = read_table(outdir / "diagnostics.csv")
    ts = d["time"] * math.sqrt(G / H)
    scale = 1.0 / (RHO0 * G * H)
    rec = {"sensors": {k: p1_figures(ts, d[k] * scale) for k in SENSORS if k in d}}
    probes = outdir / "probes.csv"
    if probes.exists():
        pr = read_table(probes)
        rec["sensors"]["probe_every_step"] = p1_figures(pr["time"] * math.sqrt(G / H), pr["P1"] * scale)
    if "runup" in d:
        k = int(np.argmax(d["runup"]))
        rec["runup_max_H"], rec["runup_max_t"] = float(d["runup"][k] / H), float(ts[k])
    front = evaluate({k: d[k] for k in ("time", "front_x", "p_wall_P1")})
    rec.update({k: v for k, v in front.items() if k.startswith(("front_err", "arrival"))})
    return rec


def plot_run(outdir: Path, png: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    d = read_table(outdir / "diagnostics.csv")
    ts = d["time"] * math.sqrt(G / H)
    scale = 1.0 / (RHO0 * G * H)
    te, pe = exp_p1()
    fig, (ax, ax2, ax3) = plt.subplots(3, 1, figsize=(7, 9), sharex=True,
                                       gridspec_kw={"height_ratios": [3, 1.5, 1.5]})
    ax.plot(te, pe, "o", ms=3, color="k", label="Buchner 2002, P1 (exp.)")
    probes = outdir / "probes.csv"
    if probes.exists():
        pr = read_table(probes)
        ax.plot(pr["time"] * math.sqrt(G / H), pr["P1"] * scale, "-", lw=0.5, color="0.6",
                label="Shepard at the face, every step")
    for k, lab in (("p_P1_shepard", "Shepard at the face (h)"), ("p_P1_shepard_2h", "Shepard at the face (2h)"),
                   ("p_P1_wall", "wall particles (Adami)"), ("p_P1_fluid", "fluid within 2h of the wall"),
                   ("p_P1_force", "force on the wall"), ("p_P1_low", "Shepard at y = 0.2 H (h)"),
                   ("p_P1_span", "Shepard over 0.117-0.267 H (2h)")):
        if k in d:
            ax.plot(ts, d[k] * scale, "-", lw=1.2, label=lab)
    ax.set_ylabel("p_P1 / (rho g H)")
    ax.set_ylim(-0.1, 2.0)
    ax.set_title(title)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    t2, p2 = exp_p2()
    ax2.plot(t2, p2, "o", ms=3, color="k", label="Buchner 2002, P2 (exp.)")
    if "p_wall_P2" in d:
        ax2.plot(ts, d["p_wall_P2"] * scale, "-", label="torchsph P2 (scene sensor)")
    ax2.set_ylabel("p_P2 / (rho g H)")
    ax2.legend(fontsize=8)
    ax2.grid(alpha=0.3)
    if "runup" in d:
        ax3.plot(ts, d["runup"] / H, "-", label="run-up height at the wall / H")
    if "vy_P1" in d:
        ax3.plot(ts, d["vy_P1"] / np.sqrt(G * H), "-", label="vertical velocity at P1 / sqrt(gH)")
    ax3.legend(fontsize=8)
    ax3.set_ylabel("run-up / H, v_y / sqrt(gH)")
    ax3.set_xlabel("t sqrt(g/H)")
    ax3.set_xlim(2.0, ts[-1])
    ax3.grid(alpha=0.3)
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    tmp = png.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    tmp.replace(png)


def run_one(n: float, name: str, args, t_star_end: float | None = None) -> dict:
    """Run (or reload) one (resolution, variant) to t* = ``t_star_end`` (default --t-star-end); its record."""
    from torchsph.app import compose, run

    outdir = Path(args.outdir) / f"{name}_H{n:g}"
    rec_path = outdir / "p1_record.json"
    if rec_path.exists():  # the run is kept; its figures are computed again from its diagnostics
        return {**json.loads(rec_path.read_text()), **analyse(outdir)}
    t_end = (t_star_end or args.t_star_end) / math.sqrt(G / H)
    # a checkpoint every CHECKPOINT_EVERY_S simulated seconds: a run that was stopped (a killed job,
    # a machine that went away) continues from its last checkpoint when the script is run again
    resume = (outdir / CHECKPOINT).exists()
    ov = [f"scene.H_over_dx={n:g}", f"scene.t_end={t_end}", f"device={args.device}", f"dtype={args.dtype}",
          "output.trajectory=false", "output.plots=false", f"run.checkpoint_every={CHECKPOINT_EVERY_S}",
          "run.resume=true" if resume else "run.overwrite=true"] + VARIANTS[name] + list(args.extra)
    if resume:
        print(f"{outdir.name}: continuing from its checkpoint", file=sys.stderr, flush=True)
    res = run(compose(ov), outdir, progress=sys.stderr.isatty())
    rec = {"H_over_dx": n, "variant": name, "overrides": VARIANTS[name] + list(args.extra), "particles": res.particles,
           "steps": res.steps, "wall_s": res.wall_s, **({"wall_s_note": "the last segment of a resumed run"}
                                                      if resume else {}), **analyse(outdir)}
    tmp = rec_path.with_suffix(".tmp")
    tmp.write_text(json.dumps(rec, indent=1))
    tmp.replace(rec_path)
    return rec


def recompute(run_dir: Path, name: str, n: float, args) -> dict:
    """The record of a finished run that wrote a trajectory (``run_dir``: its config.yaml,
    trajectory.h5, run_summary.json), its sensors evaluated again on every stored frame by the
    scene's own diagnostics (the current code's sensors on that run's states). The new
    diagnostics.csv and the record go to --outdir/<name>_H<n>."""
    import torch
    from omegaconf import OmegaConf

    from torchsph.app import build_scene, compose
    from torchsph.io import CSVWriter, read_trajectory

    outdir = Path(args.outdir) / f"{name}_H{n:g}"
    rec_path = outdir / "p1_record.json"
    if rec_path.exists():
        return {**json.loads(rec_path.read_text()), **analyse(outdir)}
    run_cfg = OmegaConf.load(run_dir / "config.yaml")
    ov = [f"scene.{k}={v}" for k, v in run_cfg.scene.items() if k != "name"]
    ov += [f"solver.{k}={v}" for k, v in run_cfg.solver.items() if k in ("kernel", "h_over_dx")]
    scene = build_scene(compose(ov))
    tr = read_trajectory(run_dir / "trajectory.h5")
    base = scene.state
    outdir.mkdir(parents=True, exist_ok=True)
    rows = []
    for k, t in enumerate(tr["time"]):
        st = base.replace(pos=torch.as_tensor(tr["position"][k], dtype=torch.float64),
                          vel=torch.as_tensor(tr["velocity"][k], dtype=torch.float64),
                          rho=torch.as_tensor(tr["density"][k], dtype=torch.float64),
                          p=torch.as_tensor(tr["pressure"][k], dtype=torch.float64))
        rows.append({"time": float(t), **scene.diagnostics(st, float(t))})
    writer = CSVWriter(outdir / "diagnostics.csv", list(rows[0]))
    for r in rows:
        writer.append(r)
    summary = json.loads((run_dir / "run_summary.json").read_text()) if (run_dir / "run_summary.json").exists() else {}
    rec = {"H_over_dx": n, "variant": name, "overrides": ov, "particles": scene.state.n,
           "steps": summary.get("steps", 0), "wall_s": summary.get("wall_s", float("nan")),
           "sensors_recomputed_from": str(run_dir), **analyse(outdir)}
    tmp = rec_path.with_suffix(".tmp")
    tmp.write_text(json.dumps(rec, indent=1))
    tmp.replace(rec_path)
    return rec


def fmt(x, f="{:.2f}"):
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f.format(x)


def report(records, args, dev_name) -> str:
    import torch

    ex = experiment_figures()
    head = ("| H/dx | variant | sensor | " + " | ".join(f"t* {a:g}-{b:g}" for a, b in WINDOWS)
            + f" | rise to {RISE} (t*) | impact peak (t*) | front err t*=2 (H) | arrival t* | wall (s) |")
    lines = [f"# Dam-break P1 study ({datetime.date.today()}, {dev_name}, {args.dtype}, torch {torch.__version__})", "",
             "Regenerate: `python scripts/validation/dam_break_p1_study.py " + shlex.join(sys.argv[1:]) + "`", "",
             "P1 = pressure on the right wall at y = 0.267 H, window means of p/(rho g H); rise = first t* at which "
             f"P1 reaches {RISE} rho g H. Variants: overrides on the scene's defaults (`--list`). Sensors: "
             "`p_wall_P1` the scene's default (Shepard at the wall face), `p_P1_<sensor>` the scene's sensors "
             "(torchsph/scenes/dam_break.py), `probe_every_step` the Shepard pressure at the P1 point every step. "
             "A run marked 'sensors from its trajectory' had its sensors evaluated on its stored frames "
             "(--recompute)." + (f" {args.note}" if args.note else ""), "",
             head, "|" + "---|" * (head.count("|") - 1),
             "| - | Buchner 2002 | experiment | " + " | ".join(fmt(w) for w in ex["windows"])
             + f" | {ex['rise']:.3f} | {ex['peak']:.2f} ({ex['peak_t']:.2f}) | - | - | - |"]
    for r in records:
        variant = r["variant"] + (" (sensors from its trajectory)" if r.get("sensors_recomputed_from") else "")
        for k, s in r["sensors"].items():
            if not args.all_sensors and k not in ("p_wall_P1", "p_P1_force", "p_P1_low", "p_P1_span", "probe_every_step") \
                    and r["variant"] != "default":
                continue
            lines.append(f"| {r['H_over_dx']:g} | {variant} | {k} | " + " | ".join(fmt(w) for w in s["windows"])
                         + f" | {fmt(s['rise'], '{:.3f}')} | {s['peak']:.2f} ({s['peak_t']:.2f}) | "
                         f"{fmt(r.get('front_err_t2'), '{:.4f}')} | {fmt(r.get('arrival_t_star'), '{:.3f}')} | "
                         f"{r['wall_s']:.0f} |")
    return "\n".join(lines) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--resolutions", type=float, nargs="*", default=[20, 40])
    ap.add_argument("--variants", nargs="+", default=["default"], help="names of VARIANTS (--list)")
    ap.add_argument("--runs", nargs="*", default=[], metavar="NAME:H[:T_STAR_END]",
                    help="single runs (variant, resolution, end time), after the --resolutions x --variants grid")
    ap.add_argument("--t-star-end", type=float, default=5.0)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--dtype", default="float32")
    ap.add_argument("--outdir", default=str(ROOT / "outputs" / "dam_break_p1_study"))
    ap.add_argument("--report", default=str(ROOT / "results" / "validation" / "dam_break_p1_study"))
    ap.add_argument("--figures", default=str(ROOT / "results" / "validation"), help="folder of the per-run pictures")
    ap.add_argument("--extra", nargs="*", default=[], help="extra Hydra overrides for every run")
    ap.add_argument("--all-sensors", action="store_true", help="table rows for every sensor of every variant")
    ap.add_argument("--note", default="", help="a sentence for the report (e.g. the machine's load)")
    ap.add_argument("--list", action="store_true", help="print the variants and exit")
    ap.add_argument("--recompute", nargs="*", default=[], metavar="NAME:H:RUN_DIR",
                    help="records of finished runs with a trajectory, their sensors evaluated again")
    ap.add_argument("--include", nargs="*", default=[], metavar="NAME_H",
                    help="records already in --outdir to add to the report (e.g. trixi_H40)")
    args = ap.parse_args(argv)
    if args.list:
        for k, v in VARIANTS.items():
            print(f"{k:12s} {' '.join(v) or '(the scene defaults)'}")
        return
    try:
        runs = [(r.split(":")[0], float(r.split(":")[1]), float(r.split(":")[2]) if r.count(":") > 1 else None)
                for r in args.runs]
        for spec in args.recompute:
            name, n, run_dir = spec.split(":", 2)
            float(n)
            if not (Path(run_dir) / "trajectory.h5").exists():
                ap.error(f"--recompute {spec}: {run_dir} holds no trajectory.h5")
    except (IndexError, ValueError):
        ap.error("--runs takes NAME:H[:T_STAR_END] and --recompute NAME:H:RUN_DIR (H and T_STAR_END numbers)")
    unknown = [v for v in list(args.variants) + [r[0] for r in runs] if v not in VARIANTS]
    if unknown:
        ap.error(f"unknown variants {unknown}; choose from {sorted(VARIANTS)}")
    import torch

    dev_name = torch.cuda.get_device_name() if args.device.startswith("cuda") else platform.processor() or "cpu"
    records = []
    for spec in args.recompute:
        name, n, run_dir = spec.split(":", 2)
        rec = recompute(Path(run_dir), name, float(n), args)
        records.append(rec)
        plot_run(Path(args.outdir) / f"{name}_H{float(n):g}", Path(args.figures) / f"dam_break_p1_{name}_H{float(n):g}.png",
                 f"P1, H/dx = {float(n):g}, variant {name} (sensors recomputed from the trajectory)")
    for key in args.include:
        rec = json.loads((Path(args.outdir) / key / "p1_record.json").read_text())
        records.append({**rec, **analyse(Path(args.outdir) / key)})
        plot_run(Path(args.outdir) / key, Path(args.figures) / f"dam_break_p1_{key}.png",
                 f"P1, H/dx = {rec['H_over_dx']:g}, variant {rec['variant']}")
    grid = [(name, n, None) for n in args.resolutions for name in args.variants]
    for name, n, t_star_end in grid + runs:
        rec = run_one(n, name, args, t_star_end)
        records.append(rec)
        plot_run(Path(args.outdir) / f"{name}_H{n:g}", Path(args.figures) / f"dam_break_p1_{name}_H{n:g}.png",
                 f"P1, H/dx = {n:g}, variant {name}")
        s = rec["sensors"]["p_wall_P1"]
        print(json.dumps({"H_over_dx": n, "variant": name, "windows": [round(w, 3) for w in s["windows"]],
                          "rise": s["rise"], "front_err_t2": rec.get("front_err_t2"),
                          "arrival": rec.get("arrival_t_star"), "wall_s": round(rec["wall_s"], 1)}), flush=True)
    write_report(args.report, report(records, args, dev_name), records)


if __name__ == "__main__":
    main()
