#!/usr/bin/env python
"""The elliptical drop (examples/elliptical_drop.py) against Monaghan's exact ellipse, over
resolutions, gradient forms and sound speeds: the tables of docs/validation.md ("Free surface:
the elliptical drop").

The smoothing length is the scene's own (h = 2 dx, its ``h_over_dx``) unless --h-over-dx sets
solver.h_over_dx. --c0-factors scales the scene's sound speed c0 (1: the scene's 1400 m/s, not
overridden): the weak-compressibility error of the area scales as p0 / (rho0 c0^2), p0 =
rho0 A0^2 R^2 / 2 the initial centre pressure, so doubling c0 divides it by 4 while a
discretisation error stays. To first order in p / (rho0 c0^2) (linearised Tait, rho = rho0
(1 + p / (rho0 c0^2)); the mean pressure over the ellipse is p0(t) / 2; the mass is fixed) the
area of the weakly compressible drop grows by

    (p0(0) - p0(t)) / (2 rho0 c0^2)        (+0.096 % at t = 7.6 ms, c0 = 1400 m/s)

as its pressure falls: the column "compressible" of the table; "area - compressible" is then the
error of the discretisation.

For each resolution R/dx, each c0 factor and each variant it builds the example scene, sets the continuity and
pressure terms' kernel-gradient correction (``plain``: off; ``trace``: on, with the guard
tr(M)/d >= 0.9; ``eigenvalue``: on, with the guard lambda_min(M) >= 0.25, the terms' default),
runs to --t-end and reports at t_end: the area error a b / R^2 - 1, the semi-axis error
b / b_exact - 1 (semi-axes from the second moments of the positions), the centre pressure
against the exact p0(t), the largest |area error| over the quarter frames, steps and wall time.

    OMP_NUM_THREADS=1 python scripts/validation/elliptical_drop_convergence.py --resolutions 20 40 60 \
        --variants eigenvalue --c0-factors 1 2 --report results/validation/elliptical_drop_defaults   # ~10 min
    OMP_NUM_THREADS=1 python scripts/validation/elliptical_drop_convergence.py --resolutions 20 40 50 60 \
        --h-over-dx 1.3 --report results/validation/elliptical_drop   # ~25 min (1 CPU thread)
"""
from __future__ import annotations

import argparse
import dataclasses
import datetime
import platform
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[2]  # the repository
sys.path.insert(0, str(ROOT))

from torchsph.app import DTYPES, build_scene, compose  # noqa: E402
from torchsph.io import write_report  # noqa: E402
from torchsph.runner import Runner  # noqa: E402
from torchsph.solver import Solver  # noqa: E402
from torchsph.terms import Continuity, PressureGradient  # noqa: E402

SCENE = ROOT / "examples" / "elliptical_drop.py"
VARIANTS = {"plain": {"kernel_correction": False}, "trace": {"correction_guard": "trace"},
            "eigenvalue": {"correction_guard": "eigenvalue"}}


def run(res: float, variant: str, c0_factor: float, args) -> dict:
    overrides = [f"scene={SCENE}", f"scene.R_over_dx={res}", f"scene.t_end={args.t_end}", f"dtype={args.dtype}"]
    if args.h_over_dx is not None:
        overrides.append(f"solver.h_over_dx={args.h_over_dx}")
    if c0_factor != 1:
        overrides.append(f"scene.c0={c0_factor * compose([f'scene={SCENE}']).scene.c0}")
    cfg = compose(overrides)
    scene = build_scene(cfg)
    scene.terms = tuple(dataclasses.replace(t, **VARIANTS[variant]) if isinstance(t, (Continuity, PressureGradient))
                        else t for t in scene.terms)
    runner = Runner(Solver(scene, cfg.solver, "cpu", DTYPES[args.dtype])).start()
    wall = time.perf_counter()
    rows = []
    for k in range(1, 5):
        runner.advance_to(args.t_end * k / 4)
        rows.append(scene.diagnostics(runner.frame_state(), runner.t))
    d = rows[-1]
    c = cfg.scene
    p0_start = 0.5 * c.rho0 * c.A0**2 * c.R**2  # Pa
    compressible = (p0_start - d["p_centre_exact"]) / (2 * c.rho0 * c.c0**2)
    return {"compressible_area_change": compressible, "R_over_dx": res, "variant": variant, "h_over_dx": scene.h / scene.dx, "c0": float(c.c0),
            "p0_over_rho_c0_sq": 0.5 * c.A0**2 * c.R**2 / c.c0**2, "particles": scene.state.n, "steps": runner.step_count,
            "wall_s": time.perf_counter() - wall, "area_error": d["area_error"], "b_error": d["b_error"],
            "max_abs_area_error": max(abs(r["area_error"]) for r in rows), "p_centre": d["p_centre"],
            "p_centre_exact": d["p_centre_exact"], "interactions": runner.solver.interactions}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--resolutions", type=float, nargs="+", default=[20, 40, 60])
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    ap.add_argument("--t-end", type=float, default=0.0076)
    ap.add_argument("--h-over-dx", type=float, default=None, help="solver.h_over_dx (default: the scene's own)")
    ap.add_argument("--c0-factors", type=float, nargs="+", default=[1.0], help="multiples of the scene's c0")
    ap.add_argument("--dtype", default="float32", choices=list(DTYPES))
    ap.add_argument("--report", type=Path, default=None, help="write PREFIX.md and PREFIX.json")
    args = ap.parse_args()
    records = []
    h_note = f"solver.h_over_dx={args.h_over_dx:g}" if args.h_over_dx is not None else "the scene's own h / dx"
    lines = [f"Elliptical drop to t = {args.t_end:g} s, {h_note}, Wendland C2, {args.dtype}, "
             f"CPU {platform.processor() or platform.machine()} x{torch.get_num_threads()} threads, torch "
             f"{torch.__version__}, {datetime.date.today()}", "",
             "| R/dx | h / dx | c0 (m/s) | p0 / (rho0 c0^2) | particles | gradient | area error | compressible "
             "| area - compressible | max abs area error | b / b_exact - 1 | p_centre / p0_exact | steps | wall (s) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for res in args.resolutions:
        for f in args.c0_factors:
            for v in args.variants:
                r = run(res, v, f, args)
                records.append(r)
                lines.append(f"| {res:g} | {r['h_over_dx']:.3g} | {r['c0']:g} | {100 * r['p0_over_rho_c0_sq']:.2f} % | "
                             f"{r['particles']} | {v} | {100 * r['area_error']:+.3f} % | "
                             f"{100 * r['compressible_area_change']:+.3f} % | "
                             f"{100 * (r['area_error'] - r['compressible_area_change']):+.3f} % | "
                             f"{100 * r['max_abs_area_error']:.2f} % | {100 * r['b_error']:+.2f} % | "
                             f"{r['p_centre'] / r['p_centre_exact']:.3f} | {r['steps']} | {r['wall_s']:.0f} |")
                print(lines[-1], flush=True)
    text = "\n".join(lines) + "\n"
    if args.report is not None:
        write_report(args.report, text, records)
    else:
        print(text)


if __name__ == "__main__":
    main()
