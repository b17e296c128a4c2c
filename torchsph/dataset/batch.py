"""B trajectories as one particle system: members side by side in space, never neighbours.

``combine(scenes)`` places member k's particles and domain box on a grid in the first two axes,
centred on the origin, with a gap of ``GAP_H`` smoothing lengths between neighbouring boxes (more than the kernel support 2 h plus
any neighbour skin the solver grows), and returns one Scene (``dataclasses.replace`` of the first
member's, so every field a scene carries is kept) whose domain is the union box. A member's box
side whose exit policy is "open" (a tank's open top) is moved out by ``OPEN_HEADROOM`` times the
box's length on that axis and becomes a "retire" side there: spray flies as high as in a solo run
up to that height (twice as high as any seen in the dam break), and never into another member's box. The neighbour
search then never pairs particles of different members: they do not interact, and each member
evolves as it would alone, on a common time step (the smallest of the members' stable steps
unless ``solver.dt`` is fixed; with a fixed dt a member equals its solo run to round-off, the
order of the neighbour sums being the only difference).

What can batch: members with equal terms, boundary and EOS (``batch_key``) and a scene with no
periodic axis and no term tied to absolute positions (a deposition centre): parameters that change
only geometry or the initial state batch (column aspect, velocity noise, obstacle position); those
that change the terms (the pressure-wave amplitude, sigma, pulse length; c0) run solo or in batches
of equal terms; periodic scenes (Taylor-Green) run solo.

Per-member checks at every step, on the device (``torchsph.outflow.Groups``, made by
``groups``): a member whose fluid turns non-finite, leaves its density bounds, crosses a "stop"
side of its own box or retires too many particles is frozen where it stands; its batch mates go
on (``torchsph.dataset.pipeline``).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import torch

from ..domain import Domain
from ..outflow import Groups
from ..state import ParticleState

GAP_H = 8.0  # gap between member boxes, in smoothing lengths
OPEN_HEADROOM = 0.5  # an "open" side of a member's box moves out by this many box lengths in a batch


@dataclass
class Layout:
    """Where each member sits in the combined system: particle slices and position offsets (m)."""

    starts: list[int]
    counts: list[int]
    offsets: list[np.ndarray]  # (dim,) added to the member's positions
    boxes: list[tuple[np.ndarray, np.ndarray]]  # each member's domain box in combined coordinates

    def slice(self, k: int) -> slice:
        return slice(self.starts[k], self.starts[k] + self.counts[k])


def batch_key(scene):
    """Members with equal keys may share one system (None: the scene cannot batch)."""
    if scene.domain.any_periodic:
        return None
    if any(hasattr(t, "centre") for t in scene.terms):
        return None
    # dx (and h) to 12 digits: members whose dx differs by round-off (column_aspect sets H = n_y dx,
    # H_over_dx = n_y) are the same system
    return (repr(scene.terms), repr(scene.boundary), repr(scene.eos), scene.dim, f"{scene.dx:.12g}",
            f"{getattr(scene, 'h', 0.0):.12g}", repr(getattr(scene, "kernel", None)), scene.nu, scene.rho0)


def grid_shape(B: int, pitch: tuple[float, float]) -> tuple[int, int]:
    """(columns, rows) of the member grid: the layout whose larger side is shortest."""
    best = None
    for ncol in range(1, B + 1):
        nrow = -(-B // ncol)
        side = max(ncol * pitch[0], nrow * pitch[1])
        if best is None or side < best[0] - 1e-12:
            best = (side, ncol, nrow)
    return best[1], best[2]


def combine(scenes, h: float) -> tuple[object, Layout]:
    """One scene holding every member of ``scenes`` (which share a batch_key), and the layout.

    The members' boxes sit on a grid in the first two axes (pitch = the largest box plus the gap),
    centred on the origin: the largest coordinate grows like sqrt(B) box sizes, which keeps the
    float32 position resolution (its ulp at that coordinate) close to a solo run's. A single
    scene is returned unchanged."""
    first = scenes[0]
    if len(scenes) == 1:
        n = first.state.n
        return first, Layout([0], [n], [np.zeros(first.dim)],
                             [(np.array(first.domain.lo, float), np.array(first.domain.hi, float))])
    if batch_key(first) is None or any(batch_key(s) != batch_key(first) for s in scenes):
        raise ValueError("these scenes cannot run as one batch (periodic, position-dependent or unequal terms)")
    gap = GAP_H * h
    dim = first.dim
    boxes0 = [member_box(s.domain) for s in scenes]
    size = np.max([hi - lo for lo, hi in boxes0], axis=0)
    pitch = (size[0] + gap, size[1] + gap)
    ncol, nrow = grid_shape(len(scenes), pitch)
    centre = (0.5 * (ncol * pitch[0] - gap), 0.5 * (nrow * pitch[1] - gap))
    starts, counts, offsets, boxes, states = [], [], [], [], []
    start = 0
    for k, s in enumerate(scenes):
        i, j = k % ncol, k // ncol
        off = np.zeros(dim)
        off[0] = i * pitch[0] - centre[0] - boxes0[k][0][0]
        off[1] = j * pitch[1] - centre[1] - boxes0[k][0][1]
        lo = boxes0[k][0] + off
        hi = boxes0[k][1] + off
        st = s.state
        states.append(st.replace(pos=st.pos + torch.tensor(off, dtype=st.pos.dtype)))
        starts.append(start)
        counts.append(st.n)
        offsets.append(off)
        boxes.append((lo, hi))
        start += st.n
    parts = {}
    for f in dataclasses.fields(ParticleState):
        vals = [getattr(s, f.name) for s in states]
        parts[f.name] = None if vals[0] is None else torch.cat(vals)
    parts["pid"] = torch.arange(start)
    lo = tuple(float(min(b[0][a] for b in boxes)) for a in range(dim))
    hi = tuple(float(max(b[1][a] for b in boxes)) for a in range(dim))
    # each member is held to its own box (Groups); "open" sides are "retire" sides at the headroom
    exits = tuple("retire" if e == "open" else e for e in first.domain.exits)
    scene = dataclasses.replace(first, state=ParticleState(**parts), domain=Domain(lo, hi, first.domain.periodic,
                                                                                    exits=exits),
                                diagnostics=None, plots=None, probes=(), probe_every=0,
                                meta={**first.meta, "batch_size": len(scenes)})
    return scene, Layout(starts, counts, offsets, boxes)


def member_box(domain: Domain) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) of a member's box in a batch: its domain with each "open" side moved out by
    OPEN_HEADROOM box lengths (the module docstring)."""
    lo, hi = np.array(domain.lo, float), np.array(domain.hi, float)
    L = hi - lo
    for a in range(domain.dim):
        if domain.exits[2 * a] == "open":
            lo[a] -= OPEN_HEADROOM * L[a]
        if domain.exits[2 * a + 1] == "open":
            hi[a] += OPEN_HEADROOM * L[a]
    return lo, hi


def groups(layout: Layout, ptype, device, dtype) -> Groups:
    """The members of a combined system on the device (torchsph.outflow.Groups)."""
    member_of = np.concatenate([np.full(c, k) for k, c in enumerate(layout.counts)])
    return Groups.make(member_of, layout.boxes, np.asarray(ptype), device, dtype)


def auto_batch_size(n_particles: int, device, pending: int, max_batch: int, num_frames: int = 0, dim: int = 2) -> int:
    """batch_size=auto: on CUDA, as many members as fit in half the free memory at an estimated
    4 KiB per particle (neighbour list, pair buffers, RK stages) plus (2 dim + 2) float32 per
    particle and frame of the trajectory (a margin: the frames wait on the device only in the
    ring of ``stream.WorkFileStream``, a few frames long), at most
    ``max_batch`` and the pending count; on CPUs 1 (a CPU step is compute-bound: batching gains
    nothing there)."""
    dev = torch.device(device)
    if dev.type != "cuda":
        return 1
    free, _ = torch.cuda.mem_get_info(dev)
    per_particle = 4096 + 4 * (2 * dim + 2) * num_frames
    fit = int(0.5 * free // (per_particle * max(n_particles, 1)))
    return max(1, min(max_batch, pending, fit))
