#!/usr/bin/env python
"""Validate the 2D dam break against the H/400 SPH reference and Buchner's wall pressure.

For each resolution H/dx it runs the dam break to t* = t sqrt(g/H) = --t-star-end and reports
  * the surge-front error |x_front - x_ref| / H at t* = 0.5, 1, 1.5, 2 (reference: TrixiParticles
    WCSPH H/dx = 400, torchsph/data/dambreak2d_front_reference_H_2H_tank5.366H.csv);
  * the right-wall arrival time t* at which x_front first reaches 5.35 H (reference 2.355);
  * the P1 plateau: mean p/(rho g H) over t* in [4, 5] against the mean of Buchner's
    experiment over the same window (TrixiParticles digitisation of P1); the P1 window means over
    t* in 2.3-2.6, 2.6-3, 3-4, 4-5 and the impact rise (first t* at which P1 reaches 0.3 rho g H,
    Buchner: 2.573 interpolated, first digitised point above 2.616), as in dam_break_p1_study.py;
  * the wall time, particle count and steps.
Goals at H/dx = 80: front within 0.02 H for t* <= 2, arrival within +-0.03 of 2.355, P1 plateau
within 15 % of experiment. Results are printed and written to results/validation/validation_dam_break.{md,json}.

    python scripts/validation/validate_dam_break.py                      # H/dx = 40 and 80 (CPU: slow)
    python scripts/validation/validate_dam_break.py --device cuda        # on a GPU
    python scripts/validation/validate_dam_break.py --resolutions 20 --t-star-end 2.5   # quick look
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

T_CHECK = (0.5, 1.0, 1.5, 2.0)
ARRIVAL_X = 5.35  # x_front / H defining the arrival at the right wall (as in the reference file)
ARRIVAL_REF = 2.355
PLATEAU = (4.0, 5.0)
GOALS = {"front_H": 0.02, "arrival": 0.03, "p1_rel": 0.15}
WINDOWS = ((2.3, 2.6), (2.6, 3.0), (3.0, 4.0), (4.0, 5.0))  # t* windows of the P1 means
RISE = 0.3  # p / (rho g H) of the impact rise
IMPACT = (2.3, 3.5)  # t* range of the impact peak


def exp_series(t_col="trixi_t", p_col="trixi_P1"):
    """Buchner's curve (t*, p / (rho g H)): finite points in time order."""
    e = load_csv("dambreak_buchner2002_wall_pressure_exp.csv")
    t, p = e[t_col], e[p_col]
    ok = np.isfinite(t) & np.isfinite(p)
    order = np.argsort(t[ok])
    return t[ok][order], p[ok][order]


def first_crossing(ts, p, level=RISE):
    """First t* at which p reaches ``level`` (linear between samples); nan if never."""
    above = np.nonzero(p >= level)[0]
    if len(above) == 0:
        return math.nan
    k = above[0]
    if k == 0:
        return float(ts[0])
    return float(np.interp(level, [p[k - 1], p[k]], [ts[k - 1], ts[k]]))


def window_means(ts, p, cover=0.2):
    """Mean of p over each of WINDOWS; nan where the samples end more than ``cover`` before the
    window's end (a run too short for it)."""
    return [float(np.mean(p[(ts >= a) & (ts <= b)])) if np.any((ts >= a) & (ts <= b)) and ts[-1] >= b - cover
            else math.nan for a, b in WINDOWS]


def p1_figures(ts, p):
    """{'windows': [...], 'rise': t*, 'peak': impact peak, 'peak_t': its t*} for a P1 series in
    rho g H (the impact peak: the largest value over t* in IMPACT)."""
    inside = np.nonzero((ts >= IMPACT[0]) & (ts <= IMPACT[1]))[0]
    k = int(inside[np.argmax(p[inside])]) if len(inside) else int(np.argmax(p))
    return {"windows": window_means(ts, p), "rise": first_crossing(ts, p), "peak": float(p[k]),
            "peak_t": float(ts[k])}


def arrival_time(ts, xf):
    """First t* at which the front reaches ARRIVAL_X (linear between samples); nan if never."""
    return first_crossing(ts, xf, ARRIVAL_X)


def evaluate(d, H=1.0, g=9.81, rho0=1000.0):
    ref = load_csv("dambreak2d_front_reference_H_2H_tank5.366H.csv")
    exp = load_csv("dambreak_buchner2002_wall_pressure_exp.csv")
    ts = d["time"] * math.sqrt(g / H)
    xf = d["front_x"] / H
    out = {}
    for t in T_CHECK:
        if t <= ts[-1]:
            out[f"front_err_t{t:g}"] = abs(float(np.interp(t, ts, xf) - np.interp(t, ref["t_star"], ref["wcsph_H400"])))
    out["arrival_t_star"] = arrival_time(ts, xf)
    out["arrival_err"] = abs(out["arrival_t_star"] - ARRIVAL_REF)
    if ts[-1] >= PLATEAU[1]:
        sim = (ts >= PLATEAU[0]) & (ts <= PLATEAU[1])
        et, ep = exp["trixi_t"], exp["trixi_P1"]
        ok = np.isfinite(et) & np.isfinite(ep)
        win = ok & (et >= PLATEAU[0]) & (et <= PLATEAU[1])
        p_sim = float(np.mean(d["p_wall_P1"][sim]) / (rho0 * g * H))
        p_exp = float(np.mean(ep[win]))
        out.update(p1_plateau_sim=p_sim, p1_plateau_exp=p_exp, p1_rel_err=abs(p_sim - p_exp) / abs(p_exp))
    f = p1_figures(ts, d["p_wall_P1"] / (rho0 * g * H))
    out.update(p1_windows=f["windows"], p1_rise=f["rise"], p1_peak=f["peak"], p1_peak_t=f["peak_t"])
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--resolutions", type=float, nargs="+", default=[40, 80])
    ap.add_argument("--t-star-end", type=float, default=5.5)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--dtype", default="float32")
    ap.add_argument("--outdir", default=str(ROOT / "outputs" / "validate_dam_break"))
    ap.add_argument("--report", default=str(ROOT / "results" / "validation" / "validation_dam_break"))
    ap.add_argument("--extra", nargs="*", default=[], help="extra Hydra overrides for every run")
    args = ap.parse_args(argv)
    import torch

    dev_name = torch.cuda.get_device_name() if args.device.startswith("cuda") else platform.processor() or "cpu"
    g, H = 9.81, 1.0
    t_end = args.t_star_end / math.sqrt(g / H)
    records = []
    for n in args.resolutions:
        ov = [f"scene.H_over_dx={n:g}", f"scene.t_end={t_end}", f"device={args.device}", f"dtype={args.dtype}",
              "output.trajectory=true", "output.plots=true", "run.overwrite=true"] + list(args.extra)
        res = run(compose(ov), Path(args.outdir) / f"H{n:g}", progress=sys.stderr.isatty())
        rec = {"H_over_dx": n, "particles": res.particles, "fluid_particles": res.fluid_particles,
               "steps": res.steps, "wall_s": res.wall_s, "device": dev_name, **evaluate(res.diagnostics)}
        records.append(rec)
        print(json.dumps(rec), flush=True)

    lines = [f"# Dam-break validation ({datetime.date.today()}, {dev_name}, {args.dtype}, torch {torch.__version__})", "",
             "Regenerate: `python scripts/validation/validate_dam_break.py " + " ".join(sys.argv[1:]) + "`", "",
             "Front error |x_front - x_ref|/H against the H/dx = 400 SPH reference; arrival t* when the front reaches "
             "5.35 H (reference 2.355); P1 plateau = mean p/(rho g H) over t* in [4, 5] against Buchner's experiment. "
             f"Goals at H/dx = 80: front <= {GOALS['front_H']} H, arrival within +-{GOALS['arrival']}, "
             f"P1 within {100 * GOALS['p1_rel']:.0f} %.", "",
             "| H/dx | particles | steps | wall (s) | " + " | ".join(f"front err t*={t:g} (H)" for t in T_CHECK)
             + " | arrival t* | P1 sim | P1 exp | P1 err | P1 windows 2.3-2.6 / 2.6-3 / 3-4 / 4-5 | P1 rise to 0.3 |",
             "|" + "---|" * (11 + len(T_CHECK))]
    for r in records:
        fe = " | ".join(f"{r.get(f'front_err_t{t:g}', float('nan')):.4f}" for t in T_CHECK)
        lines.append(f"| {r['H_over_dx']:g} | {r['particles']} | {r['steps']} | {r['wall_s']:.1f} | {fe} | "
                     f"{r['arrival_t_star']:.3f} | {r.get('p1_plateau_sim', float('nan')):.3f} | "
                     f"{r.get('p1_plateau_exp', float('nan')):.3f} | {100 * r.get('p1_rel_err', float('nan')):.1f} % | "
                     + " / ".join(f"{w:.3f}" for w in r.get("p1_windows", [])) + f" | {r.get('p1_rise', float('nan')):.3f} |")
    for r in records:
        if r["H_over_dx"] == 80:
            met = {
                "front": all(r.get(f"front_err_t{t:g}", 1e9) <= GOALS["front_H"] for t in T_CHECK),
                "arrival": r["arrival_err"] <= GOALS["arrival"],
                "p1": r.get("p1_rel_err", 1e9) <= GOALS["p1_rel"],
            }
            lines += ["", "Goals at H/dx = 80: " + ", ".join(f"{k} {'met' if v else 'NOT met'}" for k, v in met.items())]
    write_report(args.report, "\n".join(lines) + "\n", records)


if __name__ == "__main__":
    main()
