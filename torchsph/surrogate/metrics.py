"""Rollout metrics with LagrangeBench's conventions (``evaluate/metrics.py``), apart from any model.

Arrays are (T, N, dim): T predicted frames (rollout steps 1..T), all particles (walls and other
kinematic particles follow the truth and add zero error; padding should be removed first).
  mse_per_step[t]  = mean over particles and axes of |x_pred - x_true|^2 at step t + 1
                     (minimum image on periodic axes)
  mse_n            = mean of mse_per_step over steps 1..n (MSE5, MSE20); the full-rollout MSE is
                     the mean over all T steps
  e_kin[t]         = dx^dim sum_i |x_i(t + 1) - x_i(t)|^2 / (dt write_every)^2 over consecutive
                     frames (no mass, no 1/2, as LagrangeBench); e_kin_mse the mean over frames of
                     (e_kin_pred - e_kin_true)^2
  sinkhorn         = debiased Sinkhorn divergence S(a, b) - (S(a, a) + S(b, b)) / 2 between the
                     predicted and true particle clouds (uniform weights, squared Euclidean cost,
                     entropic regularisation reg = 0.1, at most 500 iterations, tolerance 1e-5),
                     clipped at 0, averaged over every ``stride``-th frame; computed by POT
                     (``ot.sinkhorn2``), where S is its transport cost <P, C> of the entropic plan.
"""
from __future__ import annotations

import math

import numpy as np
import torch

from ..domain import Domain


def mse_per_step(pred: torch.Tensor, true: torch.Tensor, domain: Domain | None = None) -> torch.Tensor:
    """(T,) mean squared position error over particles and axes at every rollout step."""
    d = pred - true
    if domain is not None:
        d = domain.displacement(d)
    return (d.double() ** 2).mean(dim=(-2, -1))


def mse_n(per_step: torch.Tensor, n: int) -> float | None:
    """Mean of the per-step MSE over steps 1..n (None when the rollout is shorter than n)."""
    if per_step.shape[0] < n:
        return None
    return float(per_step[:n].mean())


def kinetic_energy(traj: torch.Tensor, dx: float, frame_dt: float, domain: Domain | None = None) -> torch.Tensor:
    """(T - 1,) E_kin = dx^dim sum |dx/dt|^2 between consecutive frames of traj (T, N, dim)."""
    v = traj[1:] - traj[:-1]
    if domain is not None:
        v = domain.displacement(v)
    dim = traj.shape[-1]
    return (v.double() / frame_dt).pow(2).sum(dim=(-2, -1)) * dx ** dim


def e_kin_mse(pred: torch.Tensor, true: torch.Tensor, dx: float, frame_dt: float, domain: Domain | None = None) -> float:
    ep, et = kinetic_energy(pred, dx, frame_dt, domain), kinetic_energy(true, dx, frame_dt, domain)
    if ep.numel() == 0:
        return float("nan")
    return float(((ep - et) ** 2).mean())


def _sinkhorn_cost(x: torch.Tensor, y: torch.Tensor, reg: float) -> torch.Tensor:
    import ot

    a = torch.full((x.shape[0],), 1.0 / x.shape[0], dtype=torch.float64, device=x.device)
    b = torch.full((y.shape[0],), 1.0 / y.shape[0], dtype=torch.float64, device=y.device)
    M = torch.cdist(x.double(), y.double()) ** 2
    return ot.sinkhorn2(a, b, M, reg, numItermax=500, stopThr=1e-5)


def sinkhorn_divergence(x: torch.Tensor, y: torch.Tensor, reg: float = 0.1) -> float:
    """Debiased Sinkhorn divergence between point clouds x (N, dim) and y (M, dim) (POT)."""
    sxy = _sinkhorn_cost(x, y, reg)
    sxx = _sinkhorn_cost(x, x, reg)
    syy = _sinkhorn_cost(y, y, reg)
    return max(float(sxy - 0.5 * (sxx + syy)), 0.0)


def sinkhorn(pred: torch.Tensor, true: torch.Tensor, stride: int = 1, reg: float = 0.1) -> float:
    """Mean Sinkhorn divergence over frames 0, stride, 2 stride, ... of (T, N, dim) rollouts."""
    vals = [sinkhorn_divergence(pred[t], true[t], reg) for t in range(0, pred.shape[0], max(1, int(stride)))]
    return float(np.mean(vals)) if vals else float("nan")


def rollout_metrics(pred: torch.Tensor, true: torch.Tensor, dx: float, frame_dt: float, domain: Domain | None = None,
                    sinkhorn_stride: int = 1, with_sinkhorn: bool = True) -> dict:
    """The metrics of one rollout (T, N, dim): mse5, mse20, mse_rollout, e_kin_mse, sinkhorn, and the
    per-step MSE."""
    per = mse_per_step(pred, true, domain)
    return {"mse5": mse_n(per, 5), "mse20": mse_n(per, 20), "mse_rollout": float(per.mean()),
            "e_kin_mse": e_kin_mse(pred, true, dx, frame_dt, domain),
            "sinkhorn": sinkhorn(pred, true, sinkhorn_stride) if with_sinkhorn else None,
            "mse_per_step": per.tolist()}


def average(per_window: list[dict]) -> dict:
    """Means over windows of every scalar metric (None where any window lacks it) and the mean
    per-step MSE curve."""
    out: dict = {}
    for k in ("mse5", "mse20", "mse_rollout", "e_kin_mse", "sinkhorn"):
        vals = [w[k] for w in per_window]
        out[k] = None if any(v is None or (isinstance(v, float) and math.isnan(v)) for v in vals) else float(np.mean(vals))
    curves = [w["mse_per_step"] for w in per_window]
    out["mse_per_step"] = np.mean(np.array(curves), 0).tolist() if curves else []
    out["num_windows"] = len(per_window)
    return out


__all__ = ["mse_per_step", "mse_n", "kinetic_energy", "e_kin_mse", "sinkhorn_divergence", "sinkhorn",
           "rollout_metrics", "average"]
