"""Error budget of the mercury pressure wave: one setting switched at a time.

Each variant is the pressure_wave scene with a few Hydra overrides on top of a common base; every
(variant, sigma/dx) run is analysed as in validate_pressure_wave.py (max |p - p_exact| / A per probe
before the first reflection; the same against the exact field through the probe's interpolation;
the error at t = 0; the x25 peak and its arrival in dx/c) and recorded at once in
results/validation/pressure_wave_budget.json (and .md), so an interrupted budget resumes where it
stopped (``--force`` reruns). The base is ``--base`` (default: the scene's defaults); the variants
are VARIANTS below (``--variants`` picks some). Runs end at ``--t-end`` (default 62 us: after the
last probe's first reflection, 60.7 us at the centre).

  python scripts/validation/pressure_wave_budget.py --ratios 4
  python scripts/validation/pressure_wave_budget.py --ratios 8 --variants defaults plain float64
  python scripts/validation/pressure_wave_budget.py --device cuda --ratios 16 32
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]  # the repository
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from validate_pressure_wave import analyse, fmt, provenance  # noqa: E402

# the scene's previous defaults (no kernel correction, artificial stress on; Wendland C2, h = 1.3 dx,
# alpha = 0.02, CFL 0.25, float32, C5 = Gamma): the reference the contributions are read against
PLAIN = ["scene.kernel_correction=false"]
STRESS = ["scene.tensile_correction=true"]
VARIANTS = {  # name -> (what changes, overrides on top of the base)
    "defaults": ("the scene's defaults (kernel correction, no artificial stress)", []),
    "plain": ("the previous defaults (no kernel correction, artificial stress on)", PLAIN + STRESS),
    "plain_alpha0": ("plain, artificial viscosity off (alpha = 0)", PLAIN + STRESS + ["scene.alpha=0.0"]),
    "plain_alpha0.1": ("plain, alpha = 0.1", PLAIN + STRESS + ["scene.alpha=0.1"]),
    "plain_no_stress": ("plain, artificial stress off", PLAIN + ["scene.tensile_correction=false"]),
    "plain_cubic": ("plain, cubic spline kernel", PLAIN + STRESS + ["solver.kernel=cubic_spline"]),
    "plain_quintic": ("plain, quintic spline, h = dx (support 3 dx)",
                      PLAIN + STRESS + ["solver.kernel=quintic_spline", "solver.h_over_dx=1.0"]),
    "plain_h1.6": ("plain, h = 1.6 dx", PLAIN + STRESS + ["solver.h_over_dx=1.6"]),
    "plain_h1.5": ("plain, h = 1.5 dx", PLAIN + STRESS + ["solver.h_over_dx=1.5"]),
    "plain_cfl0.1": ("plain, CFL 0.1", PLAIN + STRESS + ["solver.cfl=0.1"]),
    "plain_float64": ("plain, float64", PLAIN + STRESS + ["dtype=float64"]),
    "plain_linear_eos": ("plain, EOS linear (C2 = C3 = C5 = C6 = 0)",
                         PLAIN + STRESS + ["scene.material.C2=0.0", "scene.material.C3=0.0", "scene.material.C5=0.0",
                                           "scene.material.C6=0.0"]),
    "kgc_stress": ("kernel correction in continuity and pressure terms, artificial stress on",
                   ["scene.kernel_correction=true"] + STRESS),
    "defaults_h1.6": ("defaults, h = 1.6 dx", ["solver.h_over_dx=1.6"]),
    "defaults_float64": ("defaults, float64", ["dtype=float64"]),
    "defaults_cfl0.1": ("defaults, CFL 0.1", ["solver.cfl=0.1"]),
    "defaults_cubic": ("defaults, cubic spline", ["solver.kernel=cubic_spline"]),
    "defaults_quintic": ("defaults, quintic spline, h = dx", ["solver.kernel=quintic_spline", "solver.h_over_dx=1.0"]),
}
DEFAULT_VARIANTS = ["defaults", "plain", "plain_alpha0", "plain_no_stress", "plain_cubic", "plain_quintic", "plain_h1.6",
                    "plain_cfl0.1", "plain_float64", "plain_linear_eos", "kgc_stress"]
SIGMA = 0.004  # m, the scene's default width


def key(variant: str, ratio: float) -> str:
    return f"{variant}@{ratio:g}"


def write_atomic(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def run_variant(variant: str, ratio: float, args) -> dict:
    from torchsph.app import compose, run

    what, over = VARIANTS[variant]
    outdir = Path(args.workdir) / f"{variant}_sdx{ratio:g}"
    overrides = ["scene=pressure_wave", f"scene.dx={SIGMA / ratio}", f"scene.t_end={args.t_end}",
                 f"device={args.device}", f"dtype={args.dtype}", "output.progress=false", "output.trajectory=false",
                 "output.plots=false", "run.overwrite=true"] + list(args.base) + over
    t0 = time.perf_counter()
    res = run(compose(overrides), outdir, progress=False)
    wall = time.perf_counter() - t0
    r = analyse(outdir, wall, res.steps, res.fluid_particles)
    r.update(variant=variant, what=what, overrides=list(args.base) + over, run_dir=str(outdir), **provenance(args.device))
    return r


def table(results: dict, ratios) -> list[str]:
    """Markdown rows: one per variant, for each ratio the max error before the reflection over the
    four probes, the same against the probe-operator reference, the x25 peak error and arrival."""
    head = "| variant | what changes |"
    rule = "|---|---|"
    for q in ratios:
        head += (f" max err/A (sigma/dx={q:g}) | probe-op err/A ({q:g}) | x25 peak (%) ({q:g}) "
                 f"| x25 arrival (dx/c) ({q:g}) | wall (s), path ({q:g}) |")
        rule += "---|---|---|---|---|"
    rows = [head, rule]
    names = [v for v in VARIANTS if any(key(v, q) in results for q in ratios)]
    for v in names:
        row = f"| {v} | {VARIANTS[v][0]} |"
        for q in ratios:
            r = results.get(key(v, q))
            if r is None:
                row += " not run | | | | |"
                continue
            pk = r.get("x25_peak", {})
            row += (f" {fmt(r['max_err_before_over_A'])} | {fmt(r['max_err_before_probe_operator_over_A'])} "
                    f"| {fmt(pk.get('err_pct'), '{:+.2f}')} | {fmt(pk.get('dt_arrival_over_dx_c'), '{:+.2f}')} "
                    f"| {fmt(r['wall_s'], '{:.0f}')}, {r.get('interactions', '?')} |")
        rows.append(row)
    return rows


def write(results: dict, prefix: Path) -> None:
    write_atomic(prefix.with_suffix(".json"), json.dumps(results, indent=1))
    ratios = sorted({r["sigma_over_dx"] for r in results.values()})
    lines = ["# Pressure-wave error budget", "",
             "Max |p - p_exact| / A over the four probes before the first reflection reaches each; "
             "probe-op: against the exact field through the probe's Shepard interpolation; x25: the outgoing "
             f"peak at 2.5 cm. Runs: {'; '.join(sorted({r.get('card', r['device']) + ', torch ' + r.get('torch', '?') + ', ' + r.get('date', '?') for r in results.values()}))}. "
             "Per-probe figures, the error at t = 0 and the overrides of each run: the .json beside this file. "
             "Wall times: path fused or pairs (solver.interactions=auto), on a machine shared with other work.", "",
             *table(results, ratios), ""]
    write_atomic(prefix.with_suffix(".md"), "\n".join(lines))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ratios", type=float, nargs="+", default=[4.0], help="sigma/dx values")
    ap.add_argument("--variants", nargs="+", default=DEFAULT_VARIANTS, choices=sorted(VARIANTS))
    ap.add_argument("--t-end", type=float, default=6.2e-5, help="s")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--dtype", default="float32", help="float32 | float64 (a variant may override it)")
    ap.add_argument("--base", nargs="*", default=[], help="Hydra overrides under every variant")
    ap.add_argument("--force", action="store_true", help="rerun runs already recorded")
    ap.add_argument("--workdir", default=str(ROOT / "out" / "pressure_wave_budget"))
    ap.add_argument("--out-prefix", default=str(ROOT / "results" / "validation" / "pressure_wave_budget"))
    args = ap.parse_args(argv)
    prefix = Path(args.out_prefix)
    jf = prefix.with_suffix(".json")
    results = json.loads(jf.read_text()) if jf.exists() else {}
    for ratio in args.ratios:
        for v in args.variants:
            k = key(v, ratio)
            if k in results and not args.force:
                continue
            r = run_variant(v, ratio, args)
            results[k] = r
            write(results, prefix)
            pk = r.get("x25_peak", {})
            print(f"{k}: max err/A before {fmt(r['max_err_before_over_A'])} (probe-op "
                  f"{fmt(r['max_err_before_probe_operator_over_A'])}), "
                  + ", ".join(f"{n}={fmt(p['max_err_before_over_A'])}" for n, p in r["probes"].items())
                  + f"; x25 peak {fmt(pk.get('err_pct'), '{:+.2f}')} %, arrival "
                  f"{fmt(pk.get('dt_arrival_over_dx_c'), '{:+.2f}')} dx/c; wall {r['wall_s']:.0f} s", flush=True)
    write(results, prefix)


if __name__ == "__main__":
    main()
