"""Inputs and targets of the GNS (Sanchez-Gonzalez et al. 2020, as LagrangeBench builds them).

Units: positions in the dataset's units (m for torchsph datasets), time in frames: a "velocity" is
the displacement per stored frame, v_t = x_t - x_{t-1} (minimum image on periodic axes), and an
"acceleration" its difference, a_t = v_{t+1} - v_t = x_{t+1} - 2 x_t + x_{t-1}.

Normalisation (``Normalization.from_metadata``): per axis, with the dataset's statistics, each std
widened by the training noise std sigma as LagrangeBench does, std' = sqrt(std^2 + sigma^2):
    v_hat = (v - vel_mean) / vel_std',   a_hat = (a - acc_mean) / acc_std'.
Node features (per particle, from I = 6 positions): the I - 1 normalised velocities (flattened),
the distances to the lower and upper bounds divided by the connectivity radius R and clipped to
[-1, 1] (2 dim values; only where no axis is periodic), the external force of ``force.py``.
Edge features (edge j -> i, i the receiver): (x_i - x_j) / R and its norm (LagrangeBench's
``rel_disp``: receiver minus sender).
Target: a_hat of the last input frame. Integration (semi-implicit Euler, dt = 1 frame):
    v_{t+1} = v_t + a,   x_{t+1} = x_t + v_{t+1}   (wrapped into the box on periodic axes).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from ..domain import Domain
from .data import DatasetInfo, kinematic_mask


@dataclass(frozen=True)
class Normalization:
    vel_mean: torch.Tensor  # (dim,)
    vel_std: torch.Tensor  # (dim,) widened by the noise std
    acc_mean: torch.Tensor
    acc_std: torch.Tensor

    @staticmethod
    def from_metadata(meta: dict, noise_std: float) -> "Normalization":
        t = lambda k: torch.tensor(meta[k], dtype=torch.float64)  # noqa: E731
        widen = lambda s: torch.sqrt(s * s + float(noise_std) ** 2)  # noqa: E731
        return Normalization(t("vel_mean").float(), widen(t("vel_std")).float(),
                             t("acc_mean").float(), widen(t("acc_std")).float())

    def to(self, device) -> "Normalization":
        return Normalization(*(x.to(device) for x in (self.vel_mean, self.vel_std, self.acc_mean, self.acc_std)))


def domain_of(info: DatasetInfo) -> Domain:
    """The box of the dataset's bounds with its periodic axes."""
    b = info.bounds
    return Domain(tuple(x[0] for x in b), tuple(x[1] for x in b), info.periodic)


def velocities(pos: torch.Tensor, domain: Domain) -> torch.Tensor:
    """Displacements per frame (..., N, L - 1, dim) of a sequence (..., N, L, dim)."""
    return domain.displacement(pos[..., 1:, :] - pos[..., :-1, :])


def node_features(pos: torch.Tensor, norm: Normalization, info: DatasetInfo, domain: Domain,
                  force=None) -> torch.Tensor:
    """(N, F) node features from the input positions (N, I, dim) (see the module docstring)."""
    N = pos.shape[0]
    v = (velocities(pos, domain) - norm.vel_mean) / norm.vel_std
    feats = [v.reshape(N, -1)]
    last = pos[:, -1]
    if not domain.any_periodic:
        R = info.radius
        lo = torch.stack([last[:, a] - domain.lo[a] for a in range(domain.dim)], 1)
        hi = torch.stack([domain.hi[a] - last[:, a] for a in range(domain.dim)], 1)
        feats.append(torch.cat([lo, hi], 1).div(R).clamp(-1.0, 1.0))
    if force is not None:
        feats.append(force(last).to(pos.dtype))
    return torch.cat(feats, 1)


def num_node_features(info: DatasetInfo, input_seq_length: int) -> int:
    d = info.dim
    return (input_seq_length - 1) * d + (0 if any(info.periodic) else 2 * d) + (d if info.force_fn is not None else 0)


def edge_features(last: torch.Tensor, senders: torch.Tensor, mask: torch.Tensor, radius: float,
                  domain: Domain) -> torch.Tensor:
    """(N, K, dim + 1) edge features for the dense graph: row i receives from ``senders[i, k]``.

    (x_i - x_j) / R and |x_i - x_j| / R, zero in empty slots (mask False)."""
    return _with_norm(domain.displacement(last[:, None, :] - last[senders]) / radius * mask[..., None])


def _with_norm(dr: torch.Tensor) -> torch.Tensor:
    """(..., dim) displacements / R -> (..., dim + 1): with their norm appended."""
    return torch.cat([dr, torch.linalg.vector_norm(dr, dim=-1, keepdim=True)], -1)


def edge_features_compact(last: torch.Tensor, edges, radius: float, domain: Domain) -> torch.Tensor:
    """(E, dim + 1) edge features of an EdgeList (torchsph.surrogate.graph), as ``edge_features``:
    (x_i - x_j) / R and its norm for edge j -> i, zero on unused entries."""
    return _with_norm(domain.displacement(last[edges.receivers] - last[edges.senders]) / radius * edges.mask[:, None])


def target_acceleration(pos3: torch.Tensor, norm: Normalization, domain: Domain) -> torch.Tensor:
    """Normalised acceleration (N, dim) from three consecutive frames (N, 3, dim)."""
    v = velocities(pos3, domain)
    return (v[:, 1] - v[:, 0] - norm.acc_mean.to(pos3.dtype)) / norm.acc_std.to(pos3.dtype)


def integrate(acc_hat: torch.Tensor, pos: torch.Tensor, norm: Normalization, domain: Domain) -> torch.Tensor:
    """Next position (N, dim) from a normalised acceleration (N, dim) and the positions (N, L, dim):
    semi-implicit Euler with dt = 1 frame, v' = v + a, x' = x + v'."""
    a = acc_hat.to(pos.dtype) * norm.acc_std.to(pos.dtype) + norm.acc_mean.to(pos.dtype)
    v = domain.displacement(pos[:, -1] - pos[:, -2]) + a
    return domain.wrap(pos[:, -1] + v)


def random_walk_noise(pos: torch.Tensor, particle_type: torch.Tensor, input_seq_length: int, noise_std: float,
                      generator: torch.Generator | None = None) -> torch.Tensor:
    """Random-walk noise (Sanchez-Gonzalez et al. 2020) for a window (N, L, dim).

    The I - 1 input velocities get independent normal increments of std sigma / sqrt(I - 1),
    accumulated along the sequence (so the last input velocity has std sigma), and the positions the
    running sum of that velocity noise (zero at the first frame). Frames after the inputs (target and
    pushforward frames) get the noise of the last input frame, so the target acceleration corrects
    the perturbed last velocity. Kinematic particles (walls, padding) get none. Returns the noise,
    to be added to ``pos``."""
    N, L, dim = pos.shape
    I = int(input_seq_length)
    n_vel = I - 1
    dv = torch.randn((N, n_vel, dim), generator=generator, device=pos.device, dtype=pos.dtype)
    dv = dv * (float(noise_std) / math.sqrt(n_vel))
    vel_noise = torch.cumsum(dv, 1)
    pos_noise = torch.cat([torch.zeros_like(vel_noise[:, :1]), torch.cumsum(vel_noise, 1)], 1)  # (N, I, dim)
    if L > I:
        pos_noise = torch.cat([pos_noise, pos_noise[:, -1:].expand(N, L - I, dim)], 1)
    return pos_noise * (~kinematic_mask(particle_type))[:, None, None].to(pos.dtype)


__all__ = ["Normalization", "domain_of", "velocities", "node_features", "num_node_features", "edge_features", "edge_features_compact",
           "target_acceleration", "integrate", "random_walk_noise"]
