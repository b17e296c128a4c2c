#!/usr/bin/env python
"""The long hydrostatic tank (the hardest wall / density-diffusion test) against its goal:
probe pressure within 1 % of rho0 g (H - y) to t* = t sqrt(g/H) = 100, no particle through a
wall, kinetic energy bounded.

For each resolution (particles across H) it runs ``scene=hydrostatic`` to --t-star-end, with
--extra Hydra overrides, into OUTDIR/R<res>; with --reuse a folder that already holds a finished
run (diagnostics.csv reaching --t-star-end) is read instead of run again. Reports, over the
frames with t* >= --from-t-star (the start-up transient is reported apart): median and maximum
of p_err_probe (7 centre-line probes, relative to the local rho0 g (H - y)) and of p_err_probe_w
(against the weight of the compressed water above), the signed per-probe medians, the largest
error before the window, max KE / (M g H), particles outside. Prints a table and writes it to
--report (.md, .json).

    python scripts/validation/validate_hydrostatic.py --resolutions 20 40                  # ~17 min (CPU)
    python scripts/validation/validate_hydrostatic.py --resolutions 80 --t-star-end 30 --from-t-star 10
"""
from __future__ import annotations

import argparse
import datetime
import json
import platform
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]  # the repository
sys.path.insert(0, str(ROOT))

from torchsph.io import read_table, write_report  # noqa: E402

PROBES = (10, 20, 30, 40, 50, 60, 70)  # y / H in %


def read(outdir: Path):
    d = read_table(outdir / "diagnostics.csv")
    if not d:
        raise ValueError(f"{outdir / 'diagnostics.csv'} holds no frame")
    return d


def made_with(outdir: Path, res: int, extra) -> bool:
    """Whether the run in ``outdir`` (its config.yaml) has scene.resolution = res and every
    ``key=value`` of ``extra``: --reuse must not report a run under settings it was not made with."""
    import yaml
    from omegaconf import OmegaConf

    cfg = OmegaConf.load(outdir / "config.yaml")
    want = {"scene.resolution": res, **{k: yaml.safe_load(v) for k, v in (ov.split("=", 1) for ov in extra)}}
    return all(OmegaConf.select(cfg, k) == v for k, v in want.items())


def summary(d, t_from):
    t = d["t_star"]
    win = t >= t_from
    if not win.any():
        raise ValueError(f"no frame at t* >= {t_from} (the run ends at t* = {t[-1]:g})")
    pe, pw = d["p_err_probe"][win], d["p_err_probe_w"][win]
    early = (t > 0) & ~win
    return {"t_star_end": float(t[-1]), "steps": int(d["step"][-1]), "frames_in_window": int(win.sum()),
            "p_err_median": float(np.median(pe)), "p_err_max": float(pe.max()),
            "p_err_max_at_t_star": float(t[win][pe.argmax()]),
            "p_err_w_median": float(np.median(pw)), "p_err_w_max": float(pw.max()),
            "frac_frames_above_1pct": float((pe > 0.01).mean()),
            "startup_max": float(d["p_err_probe"][early].max()) if early.any() else None,
            "per_probe_median_pct": [round(100 * float(np.median(d[f"p_rel_y{k}"][win])), 2) for k in PROBES],
            "ke_norm_max": float(d["ke_norm"].max()), "n_outside_max": int(d["n_outside"].max())}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--resolutions", type=int, nargs="+", default=[20, 40])
    ap.add_argument("--t-star-end", type=float, default=100.0)
    ap.add_argument("--from-t-star", type=float, default=20.0, help="start of the window the goal is judged on")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--dtype", default="float32")
    ap.add_argument("--extra", nargs="*", default=[], help="extra Hydra overrides for every run")
    ap.add_argument("--outdir", default=str(ROOT / "outputs" / "validate_hydrostatic"))
    ap.add_argument("--reuse", action="store_true", help="read finished runs in OUTDIR/R<res> instead of rerunning")
    ap.add_argument("--report", default=str(ROOT / "results" / "validation" / "validation_hydrostatic"))
    args = ap.parse_args(argv)
    import torch

    from torchsph.app import compose, run

    records = []
    for res in args.resolutions:
        out = Path(args.outdir) / f"R{res}"
        wall = None
        try:
            d = read(out) if args.reuse and made_with(out, res, args.extra) else None
            if d is not None and d["t_star"][-1] < args.t_star_end - 1e-6:
                d = None
        except (OSError, ValueError):
            d = None
        if args.reuse and d is None:
            print(f"{out}: no finished run with these settings to reuse; running it", file=sys.stderr, flush=True)
        if d is None:
            ov = ["scene=hydrostatic", f"scene.resolution={res}", f"scene.t_star_end={args.t_star_end}",
                  f"device={args.device}", f"dtype={args.dtype}", "output.trajectory=false", "output.plots=false",
                  "run.overwrite=true"]
            r = run(compose(ov + list(args.extra)), out, progress=sys.stderr.isatty())
            wall, d = r.wall_s, r.diagnostics
        else:
            meta = out / "run_summary.json"
            wall = json.loads(meta.read_text()).get("wall_s") if meta.exists() else None
        rec = {"resolution": res, "extra": list(args.extra), "wall_s": wall, **summary(d, args.from_t_star)}
        records.append(rec)
        print(json.dumps(rec), flush=True)

    dev = torch.cuda.get_device_name() if args.device.startswith("cuda") else platform.processor() or "cpu"
    f = args.from_t_star
    lines = [f"# Hydrostatic tank to t* = {args.t_star_end:g} ({datetime.date.today()}, {dev}, {args.dtype}, "
             f"torch {torch.__version__})", "",
             "Regenerate: `python scripts/validation/validate_hydrostatic.py " + " ".join(sys.argv[1:]) + "`", "",
             f"Goal: probe pressure within 1 % of rho0 g (H - y), no particle through a wall, KE bounded. Medians and "
             f"maxima over the frames with t* >= {f:g}; 'start-up max' is the largest error before that.", "",
             "| particles across H | overrides | steps | wall s | median / max p_err_probe (max at t*) | "
             "median / max p_err_probe_w | frames > 1 % | start-up max | per-probe medians y = 0.1 ... 0.7 H (%) | "
             "max KE / (M g H) | outside |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in records:
        wall = "-" if r["wall_s"] is None else f"{r['wall_s']:.0f}"
        su = "-" if r["startup_max"] is None else f"{100 * r['startup_max']:.2f} %"
        lines.append(f"| {r['resolution']} | {' '.join(r['extra']) or 'scene defaults'} | {r['steps']} | {wall} | "
                     f"{100 * r['p_err_median']:.2f} % / {100 * r['p_err_max']:.2f} % ({r['p_err_max_at_t_star']:g}) | "
                     f"{100 * r['p_err_w_median']:.2f} % / {100 * r['p_err_w_max']:.2f} % | "
                     f"{100 * r['frac_frames_above_1pct']:.1f} % | {su} | "
                     f"{', '.join(f'{v:+.2f}' for v in r['per_probe_median_pct'])} | {r['ke_norm_max']:.1e} | "
                     f"{r['n_outside_max']} |")
    write_report(args.report, "\n".join(lines) + "\n", records)


if __name__ == "__main__":
    main()
