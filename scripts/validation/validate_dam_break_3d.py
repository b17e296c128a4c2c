#!/usr/bin/env python
"""Validate the 3D dam break with obstacle (SPHERIC Test 2) against Kleefsman et al. (2005).

Runs ``scene=dam_break_3d`` at each --resolutions (particles across H = 0.55 m) and compares the
SPH pressures at the obstacle probes P1 (z = 0.021 m) and P3 (z = 0.101 m) with the MARIN
experiment (torchsph/data/spheric_test2_kleefsman2005_obstacle_pressure_exp.csv), all in
P/(rho g H) against t* = t sqrt(g/H):
  * impact time: first t* where P > 0.3 (experiment: interpolated the same way);
  * peak: max P within 0.5 of the impact time;
  * plateau: mean P over t* in [3, t*_end] (the quasi-steady run-up after the impact);
  * rms: RMS of P_sim - P_exp over t* in [1, t*_end] at the experiment's sample times.
Results are printed and written to results/validation/validation_dam_break_3d.{md,json} (or --report).

    python scripts/validation/validate_dam_break_3d.py --device cuda --resolutions 20 40
"""
from __future__ import annotations

import argparse
import datetime
import json
import math
import platform
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]  # the repository
sys.path.insert(0, str(ROOT))

from torchsph.app import compose, run  # noqa: E402
from torchsph.data import load_csv  # noqa: E402
from torchsph.io import write_report  # noqa: E402

H, G, RHO0 = 0.55, 9.81, 1000.0
IMPACT_LEVEL = 0.3
PLATEAU_T0 = 3.0


def impact_time(t, p):
    k = np.nonzero(p > IMPACT_LEVEL)[0]
    if len(k) == 0:
        return math.nan
    k = k[0]
    return float(t[0]) if k == 0 else float(np.interp(IMPACT_LEVEL, [p[k - 1], p[k]], [t[k - 1], t[k]]))


def compare(ts, ps, te, pe, t_end):
    ok = np.isfinite(te) & np.isfinite(pe) & (te <= t_end)
    te, pe = te[ok], pe[ok]
    out = {}
    ti_s, ti_e = impact_time(ts, ps), impact_time(te, pe)
    out["impact_sim"], out["impact_exp"] = ti_s, ti_e
    for name, t, p, ti in (("sim", ts, ps, ti_s), ("exp", te, pe, ti_e)):
        win = (t >= ti - 0.1) & (t <= ti + 0.5)
        out[f"peak_{name}"] = float(p[win].max()) if np.isfinite(ti) and win.any() else math.nan
        pl = (t >= PLATEAU_T0) & (t <= t_end)
        out[f"plateau_{name}"] = float(p[pl].mean()) if pl.any() else math.nan
    sel = (te >= 1.0) & (te <= ts[-1])
    out["rms"] = float(np.sqrt(np.mean((np.interp(te[sel], ts, ps) - pe[sel]) ** 2))) if sel.any() else math.nan
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--resolutions", type=int, nargs="+", default=[20])
    ap.add_argument("--t-end", type=float, default=2.0, help="simulated time (s)")
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--dtype", default="float32")
    ap.add_argument("--outdir", default=str(ROOT / "outputs" / "validate_dam_break_3d"))
    ap.add_argument("--report", default=str(ROOT / "results" / "validation" / "validation_dam_break_3d"))
    ap.add_argument("--extra", nargs="*", default=[])
    args = ap.parse_args(argv)
    import torch

    dev_name = torch.cuda.get_device_name() if args.device.startswith("cuda") else platform.processor() or "cpu"
    exp = load_csv("spheric_test2_kleefsman2005_obstacle_pressure_exp.csv")
    tscale = math.sqrt(G / H)
    records, series = [], {}
    for n in args.resolutions:
        ov = ["scene=dam_break_3d", f"scene.resolution={n}", f"scene.t_end={args.t_end}", f"device={args.device}",
              f"dtype={args.dtype}", "output.trajectory=false", "output.plots=false", "run.overwrite=true"] + list(args.extra)
        res = run(compose(ov), Path(args.outdir) / f"res{n}", progress=sys.stderr.isatty())
        d = res.diagnostics
        ts = np.asarray(d["time"]) * tscale
        rec = {"resolution": n, "dx": H / n, "particles": res.particles, "fluid_particles": res.fluid_particles,
               "steps": res.steps, "wall_s": res.wall_s, "device": dev_name}
        for probe in ("P1", "P3"):
            ps = np.asarray(d[f"p_{probe}"]) / (RHO0 * G * H)
            series[(n, probe)] = (ts, ps)
            for k, v in compare(ts, ps, exp[f"{probe}_t"], exp[probe], args.t_end * tscale).items():
                rec[f"{probe}_{k}"] = v
        records.append(rec)
        print(json.dumps(rec), flush=True)

    lines = ["# 3D dam break with obstacle (SPHERIC Test 2) against Kleefsman et al. 2005",
             "", f"{datetime.date.today()}, {dev_name}, {args.dtype}, torch {torch.__version__}. Regenerate: "
             "`python scripts/validation/validate_dam_break_3d.py " + " ".join(sys.argv[1:]) + "`", "",
             f"P/(rho g H) at the obstacle probes; impact = first t* with P > {IMPACT_LEVEL}; peak = max within 0.5 "
             f"of impact; plateau = mean over t* in [{PLATEAU_T0:g}, t*_end]; rms = RMS(P_sim - P_exp) over "
             "t* >= 1 at the experiment's samples.", "",
             "| res | particles | steps | wall (s) | probe | impact sim / exp | peak sim / exp | plateau sim / exp | rms |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in records:
        for p in ("P1", "P3"):
            lines.append(f"| {r['resolution']} | {r['particles']} | {r['steps']} | {r['wall_s']:.1f} | {p} | "
                         f"{r[f'{p}_impact_sim']:.3f} / {r[f'{p}_impact_exp']:.3f} | {r[f'{p}_peak_sim']:.3f} / "
                         f"{r[f'{p}_peak_exp']:.3f} | {r[f'{p}_plateau_sim']:.3f} / {r[f'{p}_plateau_exp']:.3f} | "
                         f"{r[f'{p}_rms']:.3f} |")
    rep = write_report(args.report, "\n".join(lines) + "\n", records)
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, axes = plt.subplots(1, 2, figsize=(11, 3.8), sharey=True)
        for ax, p in zip(axes, ("P1", "P3")):
            ax.plot(exp[f"{p}_t"], exp[p], "k.", ms=4, label="Kleefsman 2005 (exp.)")
            for n in args.resolutions:
                ts, ps = series[(n, p)]
                ax.plot(ts, ps, lw=1, label=f"torchsph, {n} across H")
            ax.set_xlim(0, args.t_end * tscale)
            ax.set_title(f"obstacle probe {p}")
            ax.set_xlabel("t sqrt(g/H)")
        axes[0].set_ylabel("P / (rho g H)")
        axes[0].legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(rep.with_suffix(".png"), dpi=110)
    except Exception as err:  # plotting is a convenience; the numbers are written above
        print(f"plot skipped: {err}")


if __name__ == "__main__":
    main()
