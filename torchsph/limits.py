"""What a run can hold and where the method stops being valid, checked once a scene is built and
before the solver allocates anything on the device.

* ``size_report`` / ``check_fits``: the particle count and an estimate of the memory the run
  needs (the device's: GPU memory on CUDA, RAM on the CPU); a run that cannot fit is refused
  with the figures (ConfigError), one that can is stated in one line.
* ``physics_warnings``: settings outside the method's valid range, each warned once with its
  number: fewer neighbours inside the kernel support than ``MIN_NEIGHBOURS`` (from h/dx on the
  initial lattice), and a sound speed c0 under ``MACH_FACTOR`` times the speed the scene expects
  (``scene.meta["expected_speed"]``, e.g. sqrt(2 g H) for a dam break), where the density error
  ~ (v/c0)^2 passes 1 %.

Memory model (bytes, N particles of dimension d, K neighbour slots, S cell slots, f bytes per float):
  device  N [ F_FIELDS (2d + 5) f  +  8 (K + 1)  +  8 3^d S  +  PAIR_FLOATS (3d + 6) f K (pairs path only) ]
  host    N (2d + 5) 8                     the scene as built (float64), kept beside the device copy
with K = round_up8(neighbor_safety x lattice neighbours within (2 + skin) h) and
S = round_up4(neighbor_safety x lattice points per cell of side (2 + skin) h). F_FIELDS counts the
state, the Runge-Kutta stage copies, the rates and the sorted copy of a rebuild; 8 3^d S the int64
candidates of a neighbour rebuild; PAIR_FLOATS the (N, K) pair tensors alive at once in the pairs
path. Against the peak resident memory on the CPU (float32, the growth between two sizes, so the
fixed cost of the process drops out): the 2D dam break at H/dx = 80 and 200 (15,545 and 86,837
particles, K = 32, S = 12) takes 1.28 kB a particle on the fused path (estimate 1.38 kB) and
7.2 kB on the pairs path (estimate 7.5 kB); the 3D dam break at resolution 8 and 16 (14,982 and
60,450 particles, K = 120, S = 32, fused) 5.4 kB (estimate 8.2 kB). torch 2.13.0, 2026-12-17.
An estimate, not a bound.
"""
from __future__ import annotations

import math
import os
import sys

import torch

from .errors import ConfigError
from .execution import resolve_skin

MIN_NEIGHBOURS = {1: 4, 2: 10, 3: 30}  # fewer than this inside the support: the SPH sums are not consistent
MACH_FACTOR = 10.0  # c0 >= MACH_FACTOR x the expected speed (Mach <= 0.1: density error ~1 %)
F_FIELDS = 5  # copies of the per-particle fields alive at once (state, stage, rates, sorted)
PAIR_FLOATS = 4  # (N, K) float tensors of (3d + 6) components alive at once in the pairs path
FIT_FRACTION = 0.9  # refuse when the estimate passes this fraction of the available memory

_warned: set[str] = set()


def lattice_neighbours(dim: int, radius_over_dx: float) -> int:
    """Number of points of the unit lattice Z^dim at distance in (0, radius) from the origin:
    the neighbours of a particle inside the kernel support on the initial lattice."""
    m = int(math.floor(radius_over_dx))
    axis = torch.arange(-m, m + 1, dtype=torch.float64)
    grid = torch.cartesian_prod(*[axis] * dim).reshape(-1, dim)
    r2 = (grid**2).sum(dim=1)
    return int(((r2 > 0) & (r2 < radius_over_dx**2 * (1 - 1e-12))).sum())


def warn_once(message: str) -> None:
    """``torchsph: warning: message`` on stderr, once per process for each distinct message."""
    if message in _warned:
        return
    _warned.add(message)
    print(f"torchsph: warning: {message}", file=sys.stderr, flush=True)


def expected_speed(scene) -> float | None:
    """The flow speed (m/s) a scene declares in ``meta["expected_speed"]``, or None."""
    v = (scene.meta or {}).get("expected_speed")
    return float(v) if isinstance(v, (int, float)) and v > 0 else None


def reference_sound_speed(scene) -> float | None:
    """c0 (m/s) of the scene's equation of state where it has one (Tait, polynomial), else None."""
    c0 = getattr(scene.eos, "c0", None)
    return float(c0) if isinstance(c0, (int, float)) and c0 > 0 else None


def physics_warnings(scene, solver_cfg) -> list[str]:
    """The messages for settings outside the method's valid range (see the module docstring)."""
    out = []
    dim = scene.dim
    support = float(getattr(scene.kernel, "support", 2.0))
    ratio = scene.h / scene.dx  # solver.h_over_dx, or the scene's own (scenes.smoothing_ratio)
    n = lattice_neighbours(dim, support * ratio)
    if n < MIN_NEIGHBOURS.get(dim, 0):
        out.append(f"solver.h_over_dx={ratio:g} leaves {n} neighbours inside the kernel support "
                   f"({support:g} h = {support * ratio:.3g} dx) in {dim}D, fewer than {MIN_NEIGHBOURS[dim]}: "
                   f"the SPH sums do not converge there (particles may not interact at all); "
                   f"use about 1.2-2 (default 1.3)")
    c0, v = reference_sound_speed(scene), expected_speed(scene)
    if c0 is not None and v is not None and c0 < MACH_FACTOR * v:
        out.append(f"the sound speed c0={c0:.3g} m/s is under {MACH_FACTOR:g}x the expected flow speed "
                   f"{v:.3g} m/s (Mach {v / c0:.2f}): density errors ~(v/c0)^2 = {100 * (v / c0) ** 2:.0f} %, "
                   f"the flow is not weakly compressible; raise c0 to at least {MACH_FACTOR * v:.3g} m/s")
    return out


def neighbour_slots(scene, solver_cfg) -> int:
    """K: neighbour-list slots per particle as the solver sizes them (safety x lattice count)."""
    skin = resolve_skin(solver_cfg, scene)
    support = float(getattr(scene.kernel, "support", 2.0))
    n = lattice_neighbours(scene.dim, (support + skin) * scene.h / scene.dx)
    if getattr(solver_cfg, "max_neighbors", None):
        return int(solver_cfg.max_neighbors)
    return int(math.ceil(float(getattr(solver_cfg, "neighbor_safety", 1.5)) * max(n, 1) / 8) * 8)


def cell_slots(scene, solver_cfg) -> int:
    """S: particle slots per cell of the neighbour grid (cell side (2 + skin) h), with the safety."""
    side = (float(getattr(scene.kernel, "support", 2.0)) + resolve_skin(solver_cfg, scene)) \
        * scene.h / scene.dx
    per_cell = max(side, 1.0) ** scene.dim
    return int(math.ceil(float(getattr(solver_cfg, "neighbor_safety", 1.5)) * per_cell / 4) * 4)


def memory_estimate(n: int, dim: int, k: int, float_bytes: int, pairs: bool, s: int = 0) -> tuple[int, int]:
    """(device bytes, host bytes) of the memory model in the module docstring."""
    fields = 2 * dim + 5
    device = n * (F_FIELDS * fields * float_bytes + 8 * (k + 1) + 8 * 3**dim * s
                  + (PAIR_FLOATS * (3 * dim + 6) * float_bytes * k if pairs else 0))
    host = n * fields * 8
    return int(device), int(host)


def available_memory(device) -> tuple[int | None, str]:
    """(bytes free now, what) on ``device``: CUDA free memory, else the RAM the OS offers
    (MemAvailable, capped by a cgroup limit). None when it cannot be read."""
    dev = torch.device(device)
    if dev.type == "cuda":
        try:
            free, _ = torch.cuda.mem_get_info(dev)
            return int(free), f"free on {torch.cuda.get_device_name(dev)}"
        except Exception:  # noqa: BLE001 - no figure rather than a crash
            return None, "GPU memory"
    avail = None
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    avail = int(line.split()[1]) * 1024
    except OSError:
        try:
            avail = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        except (ValueError, OSError, AttributeError):
            avail = None
    try:
        with open("/sys/fs/cgroup/memory.max") as f:
            cap = f.read().strip()
        with open("/sys/fs/cgroup/memory.current") as f:
            used = int(f.read().strip())
        if cap != "max":
            avail = min(avail, int(cap) - used) if avail is not None else int(cap) - used
    except (OSError, ValueError):
        pass
    return avail, "available RAM"


def _fmt(nbytes: float) -> str:
    for unit, scale in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if nbytes >= scale:
            return f"{nbytes / scale:.3g} {unit}"
    return f"{int(nbytes)} B"


def uses_pairs(scene, solver_cfg) -> bool:
    """Whether the run takes the pairs path (solver.interactions=pairs, or auto on a scene whose
    terms the fused kernel does not cover), decided without building the extension."""
    mode = str(getattr(solver_cfg, "interactions", "auto"))
    if mode != "auto":
        return mode == "pairs"
    from .fused import FusedWCSPH, UnsupportedScene

    try:
        FusedWCSPH.from_scene(scene, str(solver_cfg.kernel), scene.h)
    except UnsupportedScene:
        return True
    return False


def check_fits(scene, cfg, pairs: bool | None = None) -> str:
    """The one-line statement of the run's size, or ConfigError with the figures when the
    estimate does not fit the device's memory (on the CPU the host copy counts as well)."""
    from .state import FLUID

    n = int(scene.state.n)
    n_fluid = int((scene.state.ptype == FLUID).sum())
    float_bytes = 8 if str(cfg.dtype) == "float64" else 4
    k = neighbour_slots(scene, cfg.solver)
    if pairs is None:
        pairs = uses_pairs(scene, cfg.solver)
    device, host = memory_estimate(n, scene.dim, k, float_bytes, pairs, cell_slots(scene, cfg.solver))
    dev = torch.device(cfg.device)
    need = device + (host if dev.type == "cpu" else 0)
    avail, what = available_memory(dev)
    line = (f"{scene.name}: {n:,} particles ({n_fluid:,} fluid), {k} neighbour slots each; "
            f"memory estimate {_fmt(need)} on {dev.type}" + (f" ({_fmt(avail)} {what})" if avail else ""))
    if avail is not None and need > FIT_FRACTION * avail:
        raise ConfigError(f"the run does not fit: {n:,} particles need about {_fmt(need)} on {dev.type}, "
                          f"{_fmt(avail)} {what}; lower the scene's resolution or use a larger device")
    return line


def check_run(scene, cfg, pairs: bool | None = None, out=None) -> None:
    """Before the solver allocates: state the size (``out``, default stdout), refuse what does not
    fit, warn once about settings outside the valid range (stderr)."""
    line = check_fits(scene, cfg, pairs)
    print(f"torchsph: {line}", file=out if out is not None else sys.stdout, flush=True)
    for msg in physics_warnings(scene, cfg.solver):
        warn_once(msg)
