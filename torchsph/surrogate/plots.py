"""Pictures of surrogate rollouts: predicted against true particles at four times, and the metrics
against rollout step (from rollout.h5 and metrics.json of torchsph.surrogate.rollout)."""
from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np


def plot_rollout(outdir, info, metrics: dict, window: str = "00000") -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    outdir = Path(outdir)
    written = []
    with h5py.File(outdir / "rollout.h5", "r") as f:
        if window not in f:
            return written
        g = f[window]
        pred, true, ptype = g["position"][:], g["position_true"][:], g["particle_type"][:]
        I = int(f.attrs.get("input_seq_length", 6))
    T = pred.shape[0]
    times = sorted(set(int(round(x)) for x in np.linspace(I - 1, T - 1, 4)))
    fluid = ptype == 0
    wall = (ptype == 1) | (ptype == 2)
    if pred.shape[-1] == 2:
        fig, axes = plt.subplots(2, len(times), figsize=(3.2 * len(times), 5.2), squeeze=False, sharex=True, sharey=True)
        for c, t in enumerate(times):
            for r, (arr, name) in enumerate(((true, "SPH (dataset)"), (pred, "GNS"))):
                ax = axes[r][c]
                ax.scatter(arr[t, wall, 0], arr[t, wall, 1], s=0.5, c="0.6")
                ax.scatter(arr[t, fluid, 0], arr[t, fluid, 1], s=0.5, c="tab:blue" if r == 0 else "tab:red")
                ax.set_aspect("equal")
                ax.set_title(f"{name}, frame {t}", fontsize=8)
        fig.tight_layout()
        p = outdir / "rollout_particles.png"
        fig.savefig(p, dpi=120)
        plt.close(fig)
        written.append(p)
    per = np.asarray(metrics.get("mse_per_step", []), dtype=float)
    if per.size:
        fig, ax = plt.subplots(figsize=(5, 3.4))
        ax.semilogy(np.arange(1, per.size + 1), np.maximum(per, 1e-30), label="position MSE")
        ax.set_xlabel("rollout step")
        ax.set_ylabel("MSE (mean over windows)")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend()
        fig.tight_layout()
        p = outdir / "rollout_metrics.png"
        fig.savefig(p, dpi=120)
        plt.close(fig)
        written.append(p)
    return written


__all__ = ["plot_rollout"]
