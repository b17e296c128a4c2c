"""Error against cost (wall time, particle-steps) of the runs of multirun sweeps.

    python -m torchsph -m scene=taylor_green scene.resolution=16,24,32 solver.kernel=wendland_c2,cubic_spline \
        hydra.sweep.dir=runs/sve_tg
    python -m torchsph -m scene=dam_break scene.H_over_dx=10,20 hydra.sweep.dir=runs/sve_db
    python scripts/benchmarks/speed_vs_error.py runs/sve_tg runs/sve_db --md results/benchmarks/speed_vs_error.md --png results/benchmarks/speed_vs_error.png \
        --archive results/sweeps

``--archive DIR`` copies each run's small files (config.yaml, diagnostics.csv, probes.csv,
run_summary.json, .hydra/overrides.yaml; a few kB to tens of kB a run) to DIR, keeping the path below
``runs/``, and makes the table from the copies: the committed table can then be regenerated from
committed files (``python scripts/benchmarks/speed_vs_error.py results/sweeps/*``), after the run folders
themselves are gone. The rows also go to a JSON file beside the markdown (``--json``).

Per run (a folder with config.yaml + diagnostics.csv): scene, resolution, kernel, integrator,
dtype, device from config.yaml; the interactions path (fused | pairs) and the wall time of the time
loop from run_summary.json (written by every run) when present, else the time between writing config.yaml and the last write of
diagnostics.csv (file modification times; includes the per-frame diagnostics); particle-steps
= particles (run_summary.json, else counted by rebuilding the scene from config.yaml) x steps (last row).

Error metrics: taylor_green max(|decay_rate_err|, max |ke_ratio - 1|); dam_break: RMS over the frames with t* <= 2.3 of
(front_x - x_ref)/H against the H/400 WCSPH reference front (data file); pressure_wave: the largest
max |p - p_exact| / A over the four probes before the first free-surface reflection reaches each
(probes.csv against exact linear acoustics, ``validate_pressure_wave.analyse``); poiseuille
profile_err; shock_tube rho_l1; hydrostatic p_err_max.

The markdown gets, per scene, the cheapest run (least wall time) under each error level, and the
picture one row of panels per scene (error against wall time, against particle-steps).
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "validation"))  # convergence.py reads run folders
from convergence import load_run, runs_under  # noqa: E402

LAST = {"taylor_green": "decay_rate_err", "poiseuille": "profile_err",
        "shock_tube": "rho_l1", "hydrostatic": "p_err_max"}


def dam_break_error(cfg, rows):
    from importlib.resources import files

    ref = files("torchsph.data") / "dambreak2d_front_reference_H_2H_tank5.366H.csv"
    lines = [ln for ln in ref.read_text().splitlines() if ln.strip() and not ln.startswith("#")]
    table = list(csv.DictReader(lines))
    data = {k: np.array([float(r[k]) for r in table]) for k in ("t_star", "wcsph_H400")}
    H, g = float(cfg["scene"].get("H", 1.0)), float(cfg["scene"].get("g", 9.81))
    ts = np.array([float(r["time"]) for r in rows]) * math.sqrt(g / H)
    xf = np.array([float(r["front_x"]) for r in rows]) / H
    sel = (ts > 0) & (ts <= 2.3)
    if not sel.any():
        return float("nan")
    xr = np.interp(ts[sel], data["t_star"], data["wcsph_H400"])
    return float(np.sqrt(np.mean((xf[sel] - xr) ** 2)))


def count_particles(cfg) -> int:
    from omegaconf import OmegaConf

    from torchsph.scenes import SCENES, make_scene

    cfg_cls = SCENES[cfg["scene"]["name"]][0]
    sc = {k: (tuple(v) if isinstance(v, list) else v) for k, v in cfg["scene"].items()}
    return make_scene(cfg_cls(**sc), OmegaConf.create(cfg["solver"])).state.n


def summary(d: Path) -> dict:
    js = d / "run_summary.json"
    return json.loads(js.read_text()) if js.exists() else {}


def wall_time(d: Path) -> float:
    sm = summary(d)
    if "wall_s" in sm:
        return float(sm["wall_s"])
    return (d / "diagnostics.csv").stat().st_mtime - (d / "config.yaml").stat().st_mtime


def collect(folders):
    out, seen = [], set()
    for d in runs_under(folders):
        if d.resolve() in seen:  # a folder named twice (a sweep and its parent)
            continue
        seen.add(d.resolve())
        cfg, rows = load_run(d)
        if not rows:
            continue
        scene = cfg["scene"]["name"]
        if scene == "dam_break":
            err = dam_break_error(cfg, rows)
        elif scene == "pressure_wave":
            if not (d / "probes.csv").exists():
                continue
            from validate_pressure_wave import analyse

            pr = analyse(d)["probes"].values()
            err = max(v["max_err_before_over_A"] for v in pr if v["max_err_before_over_A"] is not None)
        elif scene == "taylor_green" and "ke_ratio" in rows[-1]:
            # the fitted decay rate alone misses a run that blows up late (its KE grows while the
            # rate fitted over all frames still looks fine): take the worse of the two
            ke = max(abs(float(r["ke_ratio"]) - 1.0) for r in rows if r["ke_ratio"] not in ("", "nan"))
            err = max(abs(float(rows[-1]["decay_rate_err"])), ke)
        elif scene in LAST and LAST[scene] in rows[-1]:
            err = abs(float(rows[-1][LAST[scene]]))
        else:
            continue
        res = cfg["scene"].get("resolution", cfg["scene"].get("H_over_dx"))
        if scene == "pressure_wave":
            res = round(float(cfg["scene"]["sigma"]) / float(cfg["scene"]["dx"]), 3)  # sigma / dx
        n = int(summary(d).get("particles") or count_particles(cfg))
        steps = int(float(rows[-1]["step"]))
        out.append({"scene": scene, "resolution": res, "kernel": cfg["solver"]["kernel"],
                    "integrator": cfg["solver"]["integrator"], "dtype": cfg["dtype"], "device": cfg["device"],
                    "path": summary(d).get("interactions", "?"), "device_name": summary(d).get("device_name", "?"),
                    "particles": n, "steps": steps, "particle_steps": n * steps, "wall_s": wall_time(d),
                    "error": err, "dir": str(d)})
    return out


ARCHIVED = ("config.yaml", "diagnostics.csv", "probes.csv", "run_summary.json", ".hydra/overrides.yaml")


def archive(folders, dest: Path) -> list:
    """Copy the files the table is made from to ``dest``: the path below ``runs/`` where a run lies
    under a ``runs`` folder, else the named folder's own name and the path below it."""
    import shutil

    tops, seen = [], set()
    for top in folders:
        for d in runs_under([top]):
            if Path(dest).resolve() in d.resolve().parents or d.resolve() in seen:  # archived, or named twice
                continue
            seen.add(d.resolve())
            parts = d.resolve().parts
            rel = (Path(*parts[parts.index("runs") + 1:]) if "runs" in parts
                   else Path(Path(top).resolve().name) / d.resolve().relative_to(Path(top).resolve()))
            for name in ARCHIVED:
                if (d / name).exists():
                    (dest / rel / name).parent.mkdir(parents=True, exist_ok=True)
                    shutil.copy2(d / name, dest / rel / name)  # copy2 keeps mtimes (the fallback wall time)
            tops.append(str(dest / rel.parent))
    return sorted(set(tops))


def device_label(r) -> str:
    return r["device"] if r["device"] == "cpu" or r["device_name"] == "?" else f"{r['device']} ({r['device_name']})"


def write_md(runs, path: Path, note: str = "", archived: str | None = None):
    lines = ["# Speed against error", "", "Generated by `scripts/benchmarks/speed_vs_error.py` (see its docstring for the "
             "metrics and commands). Wall time from run_summary.json or file timestamps.", ""] + \
            ([note, ""] if note else []) + [
             "| scene | resolution | kernel | integrator | dtype | device | interactions | particles | steps | particle-steps | wall (s) | error |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in sorted(runs, key=lambda r: (r["scene"], r["kernel"], r["integrator"], r["dtype"], device_label(r), r["path"],
                                         float(r["resolution"]))):
        lines.append(f"| {r['scene']} | {r['resolution']} | {r['kernel']} | {r['integrator']} | {r['dtype']} | {device_label(r)} | "
                     f"{r['path']} | "
                     f"{r['particles']} | {r['steps']} | {r['particle_steps']:.3g} | {r['wall_s']:.1f} | {r['error']:.3g} |")
    lines += ["", "Errors: " + "; ".join(f"{k}: {v}" for k, v in METRICS.items() if k in {r["scene"] for r in runs}) + ".",
              "Wall time: the time loop of each run (run_summary.json; compilation and CUDA-graph capture "
              "included, start-up and output excluded). `device` is the run's config, with the card "
              "for GPU runs (run_summary.json).",
              "", "Cheapest run (least wall time) whose error is at most each level:", "",
              "| scene | error <= | run (resolution, kernel, dtype, device, path) | wall (s) | error |", "|---|---|---|---|---|"]
    for scene in sorted({r["scene"] for r in runs}):
        sel = [r for r in runs if r["scene"] == scene and math.isfinite(r["error"])]
        for level in LEVELS.get(scene, (0.1, 0.03, 0.01)):
            ok = [r for r in sel if r["error"] <= level]
            if not ok:
                lines.append(f"| {scene} | {level:g} | none of these runs | - | - |")
                continue
            b = min(ok, key=lambda r: r["wall_s"])
            lines.append(f"| {scene} | {level:g} | {b['resolution']}, {b['kernel']}, {b['dtype']}, {b['device']} "
                         f"({b['device_name']}), {b['path']} | {b['wall_s']:.1f} | {b['error']:.3g} |")
    lines += ["", "Regenerate (each a Hydra multirun, rebuilt from the runs' .hydra/overrides.yaml), then this table:", ""]
    tops = sorted({str(Path(r["dir"]).parent) for r in runs})

    def original(top: str) -> str:  # where the sweep wrote its runs, for an archived copy
        return "runs" + top[len(archived):] if archived and top.startswith(archived) else top

    for cmd in sweep_commands(runs, original):
        lines.append(f"    {cmd}")
    lines.append("    python scripts/benchmarks/speed_vs_error.py " + " ".join(original(t) for t in tops)
                 + (f" --archive {archived}" if archived else ""))
    if archived:
        lines += ["", f"or, from the runs' files committed under `{archived}/`:", "",
                  "    python scripts/benchmarks/speed_vs_error.py " + " ".join(tops)]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")


METRICS = {"dam_break": "RMS of (front_x - x_ref)/H over t* <= 2.3 against the H/400 WCSPH reference front",
           "taylor_green": "the larger of |b_fit/b - 1| (the decay rate fitted over the run) and max over the frames of |KE/KE_exact - 1| (which catches a run that blows up late)",
           "pressure_wave": "max over the 4 probes of max |p - p_exact|/A before the first free-surface reflection",
           "poiseuille": "max |u - u_exact|/u_max at the end", "shock_tube": "rho L1", "hydrostatic": "p_err_max"}


def sweep_commands(runs, original=str):
    """One `python -m torchsph -m ...` per sweep folder: each override key with its values comma-joined."""
    import yaml

    out = []
    for top in sorted({Path(r["dir"]).parent for r in runs}):
        keys: dict = {}
        for d in sorted(top.iterdir()):
            f = d / ".hydra" / "overrides.yaml"
            if not f.exists():
                continue
            for ov in yaml.safe_load(f.read_text()) or []:
                k, _, v = str(ov).partition("=")
                keys.setdefault(k, [])
                if v not in keys[k]:
                    keys[k].append(v)
        if keys:
            out.append("python -m torchsph -m " + " ".join(f"{k}={','.join(v)}" for k, v in keys.items())
                       + f" hydra.sweep.dir={original(str(top))}")
    return out


LEVELS = {"dam_break": (0.1, 0.05, 0.02), "taylor_green": (0.1, 0.03, 0.01), "pressure_wave": (0.1, 0.05, 0.02),
          "poiseuille": (0.02, 0.01)}


def short_number(v, _pos=None) -> str:
    """1e-03 -> 0.001, 5e+06 -> 5e6: short tick labels."""
    return f"{v:g}" if 1e-3 <= abs(v) < 1e4 else f"{v:.0e}".replace("e+0", "e").replace("e-0", "e-").replace("e+", "e")


def plot(runs, path: Path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    scenes = sorted({r["scene"] for r in runs})
    fig, axes = plt.subplots(len(scenes), 2, figsize=(11, 3.4 * len(scenes)), squeeze=False)
    for row, scene in zip(axes, scenes):
        rs = [r for r in runs if r["scene"] == scene]
        def key_of(r):
            return (r["kernel"], r["integrator"], r["dtype"], device_label(r).replace("NVIDIA ", ""), r["path"])

        keys = sorted({key_of(r) for r in rs})
        for key in keys:
            sel = sorted((r for r in rs if key_of(r) == key),
                         key=lambda r: float(r["resolution"]))
            for ax, xk in zip(row, ("wall_s", "particle_steps")):
                ax.loglog([r[xk] for r in sel], [max(r["error"], 1e-12) for r in sel], "o-", label="/".join(key))
                for r in sel:
                    ax.annotate(f"{r['resolution']:g}", (r[xk], max(r["error"], 1e-12)), fontsize=6,
                                textcoords="offset points", xytext=(3, 3))
        row[0].set_xlabel("wall time (s)")
        row[1].set_xlabel("particle-steps")
        for ax in row:
            for axis, lim in ((ax.xaxis, ax.get_xlim()), (ax.yaxis, ax.get_ylim())):
                # labels at 10^k (wide ranges) or 1, 2, 5 x 10^k (narrow ones): none crowded, none missing
                wide = math.log10(lim[1] / lim[0]) > 2.5
                axis.set_major_locator(matplotlib.ticker.LogLocator(base=10, subs=(1.0,) if wide else (1.0, 2.0, 5.0)))
                axis.set_major_formatter(matplotlib.ticker.FuncFormatter(short_number))
                axis.set_minor_formatter(matplotlib.ticker.NullFormatter())
            ax.set_ylabel(f"{scene} error")
            ax.grid(True, which="both", alpha=0.3)
        row[1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("folders", nargs="+")
    ap.add_argument("--md", default="results/benchmarks/speed_vs_error.md")
    ap.add_argument("--png", default="results/benchmarks/speed_vs_error.png")
    ap.add_argument("--json", default=None, help="the rows as JSON (default: the markdown's path with .json)")
    ap.add_argument("--archive", default=None, metavar="DIR",
                    help="copy the runs' small files to DIR and make the table from the copies")
    ap.add_argument("--note", default="", help="a paragraph put under the title (where and when the runs ran)")
    a = ap.parse_args(argv)
    folders = a.folders
    if a.archive:
        folders = archive(folders, Path(a.archive)) + [f for f in folders if Path(a.archive).resolve()
                                                        in Path(f).resolve().parents]
    runs = collect(folders)
    if not runs:
        sys.exit("no runs with a known error metric under " + ", ".join(a.folders))
    archived = str(Path(a.archive)) if a.archive else None
    if archived is None and a.folders:  # the table is made from copies already archived
        hits = {f.split("/sweeps/")[0] + "/sweeps" for f in a.folders if "/sweeps/" in f}
        archived = hits.pop() if len(hits) == 1 else None
    write_md(runs, Path(a.md), a.note, archived)
    js = Path(a.json) if a.json else Path(a.md).with_suffix(".json")
    tmp = js.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(runs, indent=1) + "\n")
    tmp.replace(js)
    plot(runs, Path(a.png))
    for r in runs:
        print(r["scene"], r["resolution"], r["kernel"], r["integrator"], r["dtype"], f"{r['wall_s']:.1f}s", f"{r['error']:.3g}")


if __name__ == "__main__":
    main()
