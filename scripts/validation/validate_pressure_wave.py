"""Validation of the mercury pressure wave against exact linear acoustics.

For sigma/dx in --ratios (default 4 8 16; --quick: 4 8) runs the pressure_wave scene (sigma = 4 mm,
A = 20 MPa, L = 10 cm, to t_end = 0.1 ms) and compares the probes with
``exact.gaussian_pulse_square_free_surface``:
  * max |p - p_exact| / A per probe, before and after the first reflection reaches it
    (t_refl = (distance to the nearest image source - 3 sigma)/c0),
  * the outgoing peak at 2.5 cm (parabolic fit over the samples around the maximum, before the
    reflection): amplitude error (%) and arrival (peak) time error (s, and in units of dx/c0),
  * wall time, steps, particles.
Writes results/validation/validation_pressure_wave.json and .md (or --out-prefix). ``--reuse DIR`` analyses an
existing run folder (its config.yaml + probes.csv) instead of running, e.g. the acceptance run.

  python scripts/validation/validate_pressure_wave.py --quick
  python scripts/validation/validate_pressure_wave.py --device cuda --ratios 4 8 16 32
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]  # the repository
sys.path.insert(0, str(ROOT))

from torchsph.io import read_table  # noqa: E402
from torchsph.scenes.pressure_wave import PROBES, first_reflection_time, probe_reference  # noqa: E402


def parabolic_peak(t, p):
    """(time, value) of the maximum of samples p(t), refined by a parabola through 3 points."""
    k = int(np.argmax(p))
    if 0 < k < len(p) - 1:
        t0, t1, t2 = t[k - 1:k + 2]
        p0, p1, p2 = p[k - 1:k + 2]
        A = np.array([[t0**2, t0, 1], [t1**2, t1, 1], [t2**2, t2, 1]])
        a, b, c = np.linalg.solve(A, [p0, p1, p2])
        if a < 0:
            tp = -b / (2 * a)
            return float(tp), float(c - b * b / (4 * a))
    return float(t[k]), float(p[k])


def analyse(outdir: Path, wall: float | None = None, steps: int | None = None, particles: int | None = None) -> dict:
    from omegaconf import OmegaConf

    cfg = OmegaConf.load(outdir / "config.yaml")
    sc = cfg.scene
    rho0, C1 = float(sc.material.rho0), float(sc.material.C1)
    c0 = math.sqrt(C1 / rho0)
    A = float(sc.peak_pressure) if sc.peak_temperature_rise is None else \
        float(sc.material.C4) * rho0 * float(sc.material.cv) * float(sc.peak_temperature_rise)
    sigma, L, dx = float(sc.sigma), float(sc.L), float(sc.dx)
    if steps is None and (outdir / "diagnostics.csv").exists():
        diag = read_table(outdir / "diagnostics.csv")
        steps = int(diag["step"][-1]) if diag else None
    d = read_table(outdir / "probes.csv")
    t = d["time"]
    ref = probe_reference(t, A, sigma, c0, L)
    out = {"dx_m": dx, "sigma_over_dx": sigma / dx, "particles": particles or int(round(L / dx)) ** 2,
           "t_end_s": float(t[-1]), "samples": int(t.size), "dtype": str(cfg.dtype), "device": str(cfg.device),
           "peak_pressure_Pa": A, "c0_m_s": c0, "steps": steps, "wall_s": wall, "probes": {}}
    for name, pt in PROBES:
        tr = first_reflection_time(pt, sigma, c0, L)
        before, after = t < tr, t >= tr
        err = np.abs(d[name] - ref[name]) / A
        out["probes"][name] = {"t_reflection_s": tr,
                               "max_err_before_over_A": float(err[before].max()) if before.any() else None,
                               "max_err_after_over_A": float(err[after].max()) if after.any() else None}
    tr25 = first_reflection_time(PROBES[1][1], sigma, c0, L)
    m = t < tr25
    if m.sum() > 3 and t[m][-1] > 0.025 / c0 + 2 * sigma / c0:
        tp, pp = parabolic_peak(t[m], d["p_x25"][m])
        tt = np.linspace(0.0, min(tr25, float(t[-1])), 4001)
        te, pe = parabolic_peak(tt, probe_reference(tt, A, sigma, c0, L)["p_x25"])
        out["x25_peak"] = {"sph_Pa": pp, "exact_Pa": pe, "err_pct": 100 * (pp / pe - 1), "t_sph_s": tp,
                           "t_exact_s": te, "dt_arrival_s": tp - te, "dt_arrival_over_dx_c": (tp - te) / (dx / c0)}
    return out


def run_one(ratio: float, args) -> dict:
    from torchsph.app import compose, run

    sigma = 0.004
    dx = sigma / ratio
    outdir = Path(args.workdir) / f"sdx{ratio:g}"
    over = ["scene=pressure_wave", f"scene.dx={dx}", f"scene.t_end={args.t_end}", f"device={args.device}",
            f"dtype={args.dtype}", "output.progress=false"] + list(args.set)
    t0 = time.perf_counter()
    res = run(compose(over), outdir, progress=False)
    wall = time.perf_counter() - t0
    r = analyse(outdir, wall, res.steps, res.fluid_particles)
    r["run_dir"] = str(outdir)
    return r


def fmt(x, f="{:.4f}"):
    return "-" if x is None else f.format(x)


def write_report(results, prefix: Path, note: str) -> None:
    prefix.parent.mkdir(parents=True, exist_ok=True)
    prefix.with_suffix(".json").write_text(json.dumps(results, indent=2))
    lines = ["# Validation: mercury pressure wave", "",
             "Gaussian deposition sigma = 4 mm, peak pressure A = 20 MPa, 10 cm x 10 cm mercury square, free surfaces,",
             "polynomial EOS (C1 = rho0 c0^2, c0 = 1450 m/s, C4 = C5 = Gamma), against exact linear acoustics",
             "(`exact.gaussian_pulse_square_free_surface`). Errors are max |p - p_exact| / A per probe, before / after",
             "the first reflection reaches the probe. Probe values are Shepard (kernel) interpolations.", "",
             f"{note}", "",
             "| sigma/dx | dx (mm) | particles | steps | wall (s) | device | centre before | x25 before | x45 before | diag35 before "
             "| centre after | x25 after | x45 after | diag35 after | x25 peak err (%) | x25 arrival err (us) | (dx/c) |",
             "|" + "---|" * 17]
    for r in results:
        pb = r["probes"]
        pk = r.get("x25_peak", {})
        lines.append("| " + " | ".join([
            f"{r['sigma_over_dx']:g}", f"{r['dx_m'] * 1e3:g}", str(r["particles"]), fmt(r["steps"], "{}"), fmt(r["wall_s"], "{:.0f}"),
            r["device"], *(fmt(pb[n]["max_err_before_over_A"]) for n, _ in PROBES),
            *(fmt(pb[n]["max_err_after_over_A"]) for n, _ in PROBES),
            fmt(pk.get("err_pct"), "{:+.2f}"), fmt(pk.get("dt_arrival_s") and pk["dt_arrival_s"] * 1e6, "{:+.3f}"),
            fmt(pk.get("dt_arrival_over_dx_c"), "{:+.2f}")]) + " |")
    lines += ["", "Goal at sigma/dx >= 10: x25 peak within 3 %, arrival within dx/c.", ""]
    prefix.with_suffix(".md").write_text("\n".join(lines))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ratios", type=float, nargs="+", default=None, help="sigma/dx values (default 4 8 16)")
    ap.add_argument("--quick", action="store_true", help="sigma/dx = 4 and 8 only")
    ap.add_argument("--t-end", type=float, default=1e-4)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--dtype", default="float32")
    ap.add_argument("--set", nargs="*", default=[], help="extra Hydra overrides, e.g. solver.cfl=0.2")
    ap.add_argument("--reuse", nargs="*", default=[], help="existing run folders to analyse instead of running")
    ap.add_argument("--workdir", default=str(ROOT / "out" / "validate_pressure_wave"))
    ap.add_argument("--out-prefix", default=str(ROOT / "results" / "validation" / "validation_pressure_wave"))
    ap.add_argument("--note", default="")
    args = ap.parse_args(argv)
    results = []
    for d in args.reuse:
        r = analyse(Path(d))
        r["run_dir"] = d
        results.append(r)
    ratios = args.ratios or ([4, 8] if args.quick else [4, 8, 16])
    if args.reuse and args.ratios is None and not args.quick:
        ratios = []
    for ratio in ratios:
        r = run_one(ratio, args)
        results.append(r)
        print(json.dumps(r, indent=1), flush=True)
    results.sort(key=lambda r: r["sigma_over_dx"])
    for r in results:
        pk = r.get("x25_peak", {})
        print(f"sigma/dx={r['sigma_over_dx']:g}: before-reflection max err/A "
              + ", ".join(f"{n}={fmt(r['probes'][n]['max_err_before_over_A'])}" for n, _ in PROBES)
              + f"; x25 peak {fmt(pk.get('err_pct'), '{:+.2f}')} %, arrival {fmt(pk.get('dt_arrival_over_dx_c'), '{:+.2f}')} dx/c"
              + f"; wall {fmt(r['wall_s'], '{:.0f}')} s")
    write_report(results, Path(args.out_prefix), args.note)


if __name__ == "__main__":
    main()
