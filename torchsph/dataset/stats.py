"""Normalisation statistics of a dataset, as LagrangeBench defines them.

For one trajectory, positions x (T, N, d) and particle types (N,), over FLUID particles only:

    v_t = x_{t+1} - x_t          (T-1, N_f, d)   displacement per stored frame (not divided by dt;
                                                 on periodic axes the minimum image, v - L round(v / L))
    a_t = v_{t+1} - v_t          (T-2, N_f, d)

Per axis, the dataset means are the averages of the per-trajectory means over all trajectories of
all splits: mean_v = (1/M) sum_m <v>_m. The standard deviations are about those global means:
std_v = sqrt((1/M) sum_m <(v - mean_v)^2>_m) (the pooled variance when every trajectory has as
many samples, which holds within a torchsph dataset); a std below 1e-7 is set to 1 (an axis
without motion is not scaled). They are computed in one pass, each trajectory read once, from the
per-trajectory moments: <(v - mean_v)^2>_m = var_m + (<v>_m - mean_v)^2; with ``workers`` > 1
the trajectories are read and reduced in that many processes at once.
"""
from __future__ import annotations

from typing import Iterable

import numpy as np

FLUID = 0
STD_FLOOR = 1e-7


def displacements(pos: np.ndarray, ptype: np.ndarray, bounds=None, periodic=None) -> tuple[np.ndarray, np.ndarray]:
    """(vel (T-1, N_f, d), acc (T-2, N_f, d)) float64 of one trajectory (see the module docstring)."""
    x = np.asarray(pos, dtype=np.float64)[:, np.asarray(ptype) == FLUID]
    v = np.diff(x, axis=0)
    if periodic is not None and any(periodic):
        L = np.array([hi - lo for lo, hi in bounds], dtype=np.float64)
        per = np.asarray(periodic, dtype=bool)
        v[..., per] -= L[per] * np.round(v[..., per] / L[per])
    return v, np.diff(v, axis=0)


def _means(arr: np.ndarray) -> np.ndarray:
    return arr.reshape(-1, arr.shape[-1]).mean(0)


def moments(pos: np.ndarray, ptype: np.ndarray, bounds=None, periodic=None) -> np.ndarray:
    """(4, d): <v>, var(v), <a>, var(a) of one trajectory (float64; the displacements of
    ``displacements``, taken in one pass from the fluid columns of the stored positions)."""
    x = np.take(pos, np.flatnonzero(np.asarray(ptype) == FLUID), axis=1)
    v = np.subtract(x[1:], x[:-1], dtype=np.float64)
    if periodic is not None and any(periodic):
        L = np.array([hi - lo for lo, hi in bounds], dtype=np.float64)
        per = np.asarray(periodic, dtype=bool)
        v[..., per] -= L[per] * np.round(v[..., per] / L[per])
    a = v[1:] - v[:-1]
    out = []
    for arr in (v, a):
        r = arr.reshape(-1, arr.shape[-1])
        mean = r.mean(0)
        c = r - mean
        out += [mean, np.einsum("ij,ij->j", c, c) / max(r.shape[0], 1)]
    return np.stack(out)


def _moments_of(args):
    reopen, item, bounds, periodic = args
    return moments(*reopen(item), bounds=bounds, periodic=periodic)


def statistics(trajectories: Iterable, bounds=None, periodic=None, reopen=None, workers: int = 1) -> dict[str, list[float]]:
    """vel_mean, vel_std, acc_mean, acc_std (lists of d floats) of ``trajectories``.

    ``trajectories``: a sequence of (pos, ptype) pairs, or of keys that ``reopen(key)`` turns into
    such pairs (each read once; with ``workers`` > 1, ``reopen`` must be a module-level function)."""
    items = list(trajectories)
    load = reopen if reopen is not None else (lambda it: it)
    if not items:
        raise ValueError("no trajectories to compute statistics from")
    if workers > 1 and reopen is not None and len(items) > 1:
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(min(workers, len(items))) as ex:
            mom = list(ex.map(_moments_of, [(reopen, it, bounds, periodic) for it in items]))
    else:
        mom = [moments(*load(it), bounds=bounds, periodic=periodic) for it in items]
    return combine(mom)


def combine(moments_list) -> dict[str, list[float]]:
    """vel_mean, vel_std, acc_mean, acc_std from the per-trajectory ``moments`` (M of them, (4, d)
    each), as ``statistics`` computes them."""
    mom = np.asarray(moments_list, dtype=np.float64)  # (M, 4, d)
    if mom.ndim != 3 or mom.shape[1] != 4 or mom.shape[0] == 0:
        raise ValueError(f"moments must be (M >= 1, 4, d), got shape {mom.shape}")
    vel_mean, acc_mean = mom[:, 0].mean(0), mom[:, 2].mean(0)
    vel_std = np.sqrt((mom[:, 1] + (mom[:, 0] - vel_mean) ** 2).mean(0))
    acc_std = np.sqrt((mom[:, 3] + (mom[:, 2] - acc_mean) ** 2).mean(0))
    vel_std = np.where(vel_std < STD_FLOOR, 1.0, vel_std)
    acc_std = np.where(acc_std < STD_FLOOR, 1.0, acc_std)
    return {"vel_mean": vel_mean.tolist(), "vel_std": vel_std.tolist(),
            "acc_mean": acc_mean.tolist(), "acc_std": acc_std.tolist()}


def default_workers() -> int:
    """Processes for reading trajectories: the cores this process may use, at most 16."""
    import os

    try:
        n = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        n = os.cpu_count() or 1
    return max(1, min(16, n))


def compare(found: dict, expected: dict, rtol: float = 1e-4, atol_scale: float = 1e-6) -> str | None:
    """None when every statistic agrees, else a one-line description of the first that differs.
    Means are compared against their std scale (atol = atol_scale * std), stds relatively."""
    for key in ("vel_mean", "vel_std", "acc_mean", "acc_std"):
        a = np.asarray(found[key], float)
        b = np.asarray(expected.get(key, []), float)
        if a.shape != b.shape:
            return f"{key} has {b.size} components in metadata.json, the data have {a.size}"
        scale = np.asarray(expected.get(key.replace("mean", "std"), np.ones_like(b)), float)
        tol = atol_scale * np.abs(scale) + rtol * np.abs(b)
        if not (np.abs(a - b) <= tol).all():
            return f"{key} in metadata.json is {b.tolist()}, the data give {a.tolist()}"
    return None
