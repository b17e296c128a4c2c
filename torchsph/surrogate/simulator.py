"""One learned time step, and rollouts: features -> graph -> GNS -> semi-implicit Euler.

``Simulator.accelerations(pos, ptype)`` maps input positions (B, N, I, dim) to normalised
accelerations (B N, dim) and the graph it used; ``Simulator.step`` integrates them (dt = 1 frame)
and puts kinematic particles (walls, padding) where ``kinematic_next`` says (the ground truth).
``rollout`` repeats the step from the first I frames of a window; it never synchronises with the
host inside its loop: the graph's overflow flags are gathered on the device and checked once at
the end, and on an overflow the capacity grows and the whole rollout is redone. A rollout whose
positions become non-finite, or that flings particles out of the box (which then overflows any
capacity), raises ``RolloutDiverged`` with the step and the frames before it.
"""
from __future__ import annotations

import torch

from ..errors import SimulationError
from .data import DatasetInfo, kinematic_mask
from .features import Normalization, edge_features, edge_features_compact, integrate, node_features
from .graph import Graph, RadiusGraph


class Simulator:
    def __init__(self, model, info: DatasetInfo, norm: Normalization, graph: RadiusGraph, domain,
                 input_seq_length: int = 6):
        self.model, self.info, self.norm, self.graph, self.domain = model, info, norm, graph, domain
        self.input_seq_length = int(input_seq_length)

    def accelerations(self, pos: torch.Tensor, ptype: torch.Tensor) -> tuple[torch.Tensor, Graph]:
        """pos (B, N, I, dim), ptype (B, N) -> normalised accelerations (B N, dim) float32, graph."""
        B, N, I, dim = pos.shape
        flat = pos.reshape(B * N, I, dim)
        last = flat[:, -1]
        g = self.graph(pos[:, :, -1], ptype != -1)
        nodes = node_features(flat, self.norm, self.info, self.domain, self.info.force_fn)
        if g.edges is None:
            edges = edge_features(last, g.senders, g.mask, self.info.radius, self.domain)
            acc = self.model(nodes, edges, ptype.reshape(B * N), g.senders, g.mask)
        else:
            el = g.edges
            edges = edge_features_compact(last, el, self.info.radius, self.domain)
            acc = self.model(nodes, edges, ptype.reshape(B * N), el.senders, el.mask, el.receivers)
        return acc.float(), g

    def step(self, pos: torch.Tensor, ptype: torch.Tensor, kinematic_next: torch.Tensor | None = None):
        """Next positions (B, N, dim) and the graph's overflow flag."""
        B, N, I, dim = pos.shape
        acc, g = self.accelerations(pos, ptype)
        nxt = integrate(acc, pos.reshape(B * N, I, dim), self.norm, self.domain).reshape(B, N, dim)
        if kinematic_next is not None:
            nxt = torch.where(kinematic_mask(ptype)[..., None], kinematic_next, nxt)
        return nxt, g.overflow


@torch.no_grad()
def rollout(sim: Simulator, window: torch.Tensor, ptype: torch.Tensor, steps: int,
            acceleration_fn=None, max_regrows: int = 4) -> torch.Tensor:
    """Predicted positions (B, steps, N, dim) from the first I frames of ``window`` (B, N, L, dim),
    L >= I + steps; kinematic particles follow the window's frames.

    ``acceleration_fn(t) -> (B N, dim)`` replaces the model by given normalised accelerations at
    rollout step t (the oracle test feeds the true ones)."""
    I = sim.input_seq_length
    B, N, L, dim = window.shape
    if L < I + steps:
        raise ValueError(f"a window of {L} frames cannot roll out {steps} steps after {I} input frames")
    for _ in range(max_regrows + 1):
        cur = window[:, :, :I]
        out = []
        overflow = torch.zeros((), dtype=torch.bool, device=window.device)
        kin = kinematic_mask(ptype)[..., None]
        for t in range(steps):
            truth = window[:, :, I + t]
            if acceleration_fn is None:
                nxt, ov = sim.step(cur, ptype, truth)
                overflow = overflow | ov
            else:
                acc = acceleration_fn(t)
                nxt = integrate(acc, cur.reshape(B * N, I, dim), sim.norm, sim.domain).reshape(B, N, dim)
                nxt = torch.where(kin, truth, nxt)
            out.append(nxt)
            cur = torch.cat([cur[:, :, 1:], nxt[:, :, None]], 2)
        pred = torch.stack(out, 1)
        finite = torch.isfinite(pred).all()
        if not bool(finite):  # the one host synchronisation, with the overflow flag's below
            raise RolloutDiverged(_first_bad_step(pred, None), pred, "non-finite positions")
        if acceleration_fn is not None or not bool(overflow):
            return pred
        away = _first_bad_step(pred, sim)
        if away is not None:  # particles far outside the box pile into its edge cells: no capacity holds them
            raise RolloutDiverged(away, pred, "particles more than the connectivity radius outside the box")
        sim.graph.enlarge(2)
    raise RuntimeError(f"the radius graph still overflows after {max_regrows} regrows")


class RolloutDiverged(SimulationError):
    """A rollout whose positions stopped being a physical state at step ``step`` (0-based: the
    first predicted frame is 0); ``pred`` holds the frames before it (B, step, N, dim). A blow-up
    of the learned model: the apps exit with the blow-up status and one line."""

    def __init__(self, step: int, pred: torch.Tensor, what: str):
        super().__init__(f"the rollout diverged at step {step}: {what}")
        self.step, self.pred = int(step), pred[:, :int(step)]


def _first_bad_step(pred: torch.Tensor, sim) -> int | None:
    """The first step of ``pred`` (B, T, N, dim) with a non-finite position (``sim`` None) or, given
    the Simulator, with a particle more than the connectivity radius outside the box; else None."""
    if sim is None:
        bad = ~torch.isfinite(pred).all(-1)
    else:
        lo = torch.tensor(sim.domain.lo, dtype=pred.dtype, device=pred.device) - sim.info.radius
        hi = torch.tensor(sim.domain.hi, dtype=pred.dtype, device=pred.device) + sim.info.radius
        periodic = torch.tensor(sim.domain.periodic, device=pred.device)
        bad = (((pred < lo) | (pred > hi)) & ~periodic).any(-1)
    steps = torch.nonzero(bad.any(-1).any(0)).flatten()
    return int(steps[0]) if steps.numel() else None


__all__ = ["Simulator", "rollout", "RolloutDiverged"]
