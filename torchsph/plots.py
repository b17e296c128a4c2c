"""PNG pictures of a run (matplotlib, Agg backend): particle fields at chosen times and time
series against reference data."""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .data import load_csv  # noqa: E402
from .io import read_table, read_trajectory  # noqa: E402


def field_snapshots(traj_path: Path, out_png: Path, times, field: str = "pressure", scale: float = 1.0,
                    label: str = "p (Pa)", length_scale: float = 1.0, length_label: str = "m",
                    time_label=lambda t: f"t = {t:.3g} s", fluid_only: bool = True, vmin=None, vmax=None) -> None:
    """Particles coloured by ``field`` at the frames nearest ``times`` (one panel each)."""
    tr = read_trajectory(traj_path)
    ft = tr["time"]
    if len(ft) == 0:
        return
    idx = sorted({int(np.argmin(np.abs(ft - t))) for t in times})
    fluid = tr["particle_type"] == 0
    vals = tr[field][idx] * scale
    sel = vals[:, fluid] if fluid_only else vals
    lo = np.percentile(sel, 1) if vmin is None else vmin
    hi = np.percentile(sel, 99) if vmax is None else vmax
    n = len(idx)
    cols = min(n, 2)
    rows = (n + cols - 1) // cols
    pos_all = tr["position"][idx]
    span = np.ptp(pos_all[..., 0]) / max(np.ptp(pos_all[..., 1]), 1e-12)
    fig, axes = plt.subplots(rows, cols, figsize=(6.0 * cols, 6.0 * rows / max(span, 0.3) + 0.8), squeeze=False)
    n_pts = tr["position"].shape[1]
    size = max(0.2, min(8.0, 2e4 / n_pts))
    for ax, k, v in zip(axes.flat, idx, vals):
        pos = tr["position"][k] / length_scale
        wall = ~fluid
        if wall.any() and fluid_only:
            ax.scatter(pos[wall, 0], pos[wall, 1], s=size, c="0.6", marker="s", linewidths=0)
        m = fluid if fluid_only else slice(None)
        sc = ax.scatter(pos[m, 0], pos[m, 1], s=size, c=v[m], cmap="jet", vmin=lo, vmax=hi, linewidths=0)
        ax.set_aspect("equal")
        ax.set_title(time_label(ft[k]))
        ax.set_xlabel(f"x ({length_label})")
        ax.set_ylabel(f"y ({length_label})")
    for ax in list(axes.flat)[n:]:
        ax.axis("off")
    fig.colorbar(sc, ax=axes.ravel().tolist(), label=label, shrink=0.8)
    fig.savefig(out_png, dpi=110)
    plt.close(fig)


def dam_break_plots(outdir: Path, c) -> None:
    """Pressure field at four times, the surge front against the reference, P1 and P2 against Buchner."""
    outdir = Path(outdir)
    H, g = c.H, c.g
    ts = np.sqrt(g / H)
    t_end = c.t_end
    field_snapshots(outdir / "trajectory.h5", outdir / "pressure_field.png", [f * t_end for f in (0.25, 0.5, 0.75, 1.0)],
                    scale=1.0 / (c.rho0 * g * H), label="p / (rho0 g H)", length_scale=H, length_label="H",
                    time_label=lambda t: f"t* = t sqrt(g/H) = {t * ts:.2f}", vmin=0.0, vmax=1.0)
    d = read_table(outdir / "diagnostics.csv")
    ref = load_csv("dambreak2d_front_reference_H_2H_tank5.366H.csv")
    fig, ax = plt.subplots(figsize=(6, 4.5))
    for col, lab in (("wcsph_H40", "SPH ref. H/dx=40"), ("wcsph_H80", "SPH ref. H/dx=80"), ("wcsph_H400", "SPH ref. H/dx=400")):
        ax.plot(ref["t_star"], ref[col], "--", lw=1, label=lab)
    ax.plot(d["time"] * ts, d["front_x"] / H, "k-", lw=2, label=f"torchsph H/dx={c.H_over_dx:g}")
    ax.set_xlabel("t sqrt(g/H)")
    ax.set_ylabel("x_front / H")
    ax.set_xlim(0, min(d["time"][-1] * ts, 3.0) + 0.05)
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(outdir / "front_position.png", dpi=110)
    plt.close(fig)
    exp = load_csv("dambreak_buchner2002_wall_pressure_exp.csv")
    for probe, height, t_col, p_col in (("P1", 0.267, "trixi_t", "trixi_P1"), ("P2", 0.973, "trixi_t_P2", "trixi_P2")):
        col = f"p_wall_{probe}"
        if col not in d:
            continue
        fig, ax = plt.subplots(figsize=(6, 4.5))
        t_exp, p_exp = np.asarray(exp[t_col], dtype=float), np.asarray(exp[p_col], dtype=float)
        keep = np.isfinite(t_exp) & np.isfinite(p_exp)
        ax.plot(t_exp[keep], p_exp[keep], "o", ms=3, label=f"Buchner 2002, {probe} (exp.)")
        ax.plot(d["time"] * ts, d[col] / (c.rho0 * g * H), "k-", label=f"torchsph H/dx={c.H_over_dx:g}")
        ax.set_xlabel("t sqrt(g/H)")
        ax.set_ylabel(f"p_{probe} / (rho0 g H)")
        ax.set_title(f"right wall, y = {height:g} H ({c.wall_sensor} sensor)", fontsize=10)
        ax.legend()
        ax.grid(alpha=0.3)
        fig.tight_layout()
        fig.savefig(outdir / f"wall_pressure_{probe}.png", dpi=110)
        plt.close(fig)
