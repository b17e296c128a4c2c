"""Typed (structured) configs for Hydra. Unknown keys are rejected; values are checked in
``validate`` before any particle is made. Hydra keys equal the parameter names they set.

Groups: scene (one dataclass per scene, registered by the scene module), solver, output, run.
Top-level keys: device (cpu | cuda), dtype (float32 | float64), seed.
"""
from __future__ import annotations

import dataclasses
import difflib
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

from omegaconf import MISSING

from .errors import ConfigError


@dataclass
class SolverConfig:
    kernel: str = "wendland_c2"  # cubic_spline | wendland_c2 | quintic_spline (support 3h: use h_over_dx ~ 1)
    h_over_dx: Optional[float] = None  # smoothing length h = h_over_dx * dx; null: the scene's own h_over_dx if it declares one, else 1.3
    integrator: str = "tvd_rk3"  # tvd_rk3 (3 evaluations a step) | symplectic (2) | euler (1)
    cfl: float = 0.25  # dt <= cfl * h / (c + |v|)_max
    force_cfl: float = 0.25  # dt <= force_cfl * sqrt(h / |a|_max)
    viscous_cfl: float = 0.125  # dt <= viscous_cfl * h^2 / nu (scenes with a physical viscosity)
    dt: Optional[float] = None  # fixed time step (s); None: adaptive
    neighbors: str = "auto"  # auto (cuda on GPUs, cpp on CPUs) | torch | cpp | cuda | torch_cluster
    cell_hash: str = "linear"  # linear | morton
    skin: Optional[float] = None  # neighbour-list skin, in units of h (the list is reused over RK stages); None: from the time step (execution.resolve_skin)
    rebuild_every: int = 1  # neighbour list rebuilt every n steps (skin must cover n steps)
    neighbor_safety: float = 1.5  # capacity safety factor at allocation
    max_neighbors: Optional[int] = None  # None: sized from the initial state
    interactions: str = "auto"  # auto (fused where the scene's terms allow) | fused | pairs (torchsph.fused)
    threads_per_row: int = 1  # threads of the fused CUDA kernels per neighbour row: 1, 2, 4, 8 or 16
    compile: str = "auto"  # torch.compile: auto (on for CUDA, off on CPUs) | true | false
    compile_scope: str = "auto"  # auto (step where a step is one CUDA graph on the fused kernels, rhs elsewhere) | rhs (right-hand side + stage update) | step (the whole step)
    cuda_graphs: Optional[bool] = None  # replay the compiled step as a CUDA graph (None: on when compiled on CUDA)
    graph_rebuild: bool = True  # capture the neighbour rebuild in a graph too (cuda backend)


@dataclass
class OutputConfig:
    dir: Optional[str] = None  # None: Hydra's run folder
    frame_dt: Optional[float] = None  # time between frames (s); None: the scene's default
    trajectory: bool = True  # write trajectory.h5 + trajectory.xdmf
    plots: bool = True  # write PNG pictures at the end
    progress: bool = True  # progress bar on stderr


@dataclass
class RunConfig:
    checkpoint_every: Optional[float] = None  # simulated seconds between checkpoints (at frames); None: off
    checkpoint_every_steps: Optional[int] = None  # or: time steps between checkpoints (at frames); None: off
    resume: Any = False  # false | true (latest checkpoint in output.dir) | auto (true if one exists) | path
    sync_every: int = 0  # max steps between host checks; 0: once per frame (at most runner.MAX_CHUNK_STEPS)
    sync_time: Optional[float] = None  # max simulated time between host checks (s); None: once per frame
    max_retired_fraction: float = 0.01  # more fluid retired than this fraction stops the run (torchsph.outflow)
    max_steps: Optional[int] = None  # stop after this many steps (None: run to t_end)
    density_bounds: tuple[float, float] = (0.5, 2.0)  # allowed rho/rho0 for fluid particles
    traceback: bool = False  # print full Python tracebacks on errors
    overwrite: bool = False  # allow a new run into an output folder that holds another run's results


@dataclass
class Config:
    scene: Any = MISSING
    solver: SolverConfig = field(default_factory=SolverConfig)
    output: OutputConfig = field(default_factory=OutputConfig)
    run: RunConfig = field(default_factory=RunConfig)
    device: str = "cpu"
    dtype: str = "float32"
    seed: int = 0


def conf_dir() -> Path:
    """The folder of Hydra configs (``config.yaml`` and the groups): in a source tree (a checkout,
    an editable install: ``pyproject.toml`` beside the package) its top-level ``conf/``; in an
    installed package the copy the wheel carries, ``torchsph/conf`` (pyproject.toml maps it)."""
    pkg = Path(__file__).resolve().parent
    source = pkg.parent / "conf"
    if (pkg.parent / "pyproject.toml").is_file() and (source / "config.yaml").is_file():
        return source
    if (pkg / "conf" / "config.yaml").is_file():
        return pkg / "conf"
    raise ConfigError(f"no Hydra configs: neither {source} (source tree) nor {pkg / 'conf'} (installed package) "
                      f"holds config.yaml; reinstall torchsph")


def require_positive(c, keys, prefix: str = "scene") -> None:
    """ConfigError unless every ``c.<key>`` is > 0."""
    for k in keys:
        v = getattr(c, k)
        if not v > 0:
            raise ConfigError(f"{prefix}.{k} must be positive, got {v}")


def require_resolution(c, lo: int, hi: int, key: str = "resolution") -> None:
    """ConfigError unless ``c.<key>`` is an integer in [lo, hi] (particles across the scene's length)."""
    v = getattr(c, key)
    if not isinstance(v, int) or v < lo:
        raise ConfigError(f"scene.{key} must be an integer >= {lo}, got {v}")
    if v > hi:
        raise ConfigError(f"scene.{key}={v} is absurdly fine (over {hi})")


# the keys that set a scene's resolution: a scene has one of them, and a user who types another
# most likely means that one (``scene.resolution=20`` on the dam break: ``scene.H_over_dx``)
RESOLUTION_KEYS = ("resolution", "H_over_dx", "dx")


def unknown_key_message(full_key: str, schema: type | None) -> str:
    """One line for a key that the schema ``schema`` of its parent node lacks: the nearest existing
    key (difflib; a resolution key for a resolution key), else the keys that exist."""
    parent, _, key = full_key.rpartition(".")
    where = f"{parent}." if parent else ""
    names = [f.name for f in dataclasses.fields(schema)] if schema is not None else []
    names = [n for n in names if n != "name"] or names
    guess = difflib.get_close_matches(key, names, n=1, cutoff=0.6)
    if not guess and key in RESOLUTION_KEYS:
        guess = [n for n in names if n in RESOLUTION_KEYS][:1]
    if not guess:
        lower = {n.lower(): n for n in names}
        guess = difflib.get_close_matches(key.lower(), list(lower), n=1, cutoff=0.6)
        guess = [lower[g] for g in guess]
    what = f"the {parent} config" if parent else "the top-level config"
    if schema is not None and parent == "scene":
        what = f"the {getattr(schema, 'name', parent)} scene's config"
    hint = f"did you mean {where}{guess[0]}?" if guess else f"its keys are {', '.join(names)}"
    return f"unknown key {full_key}: not in {what}; {hint} (python -m torchsph --help lists them)"


def _walk(node, prefix: str):
    """(full key, value) for every leaf below ``node``; ConfigError at the first key that the
    typed schema of its parent node lacks (a key added with ``+key=`` included)."""
    from omegaconf import DictConfig, ListConfig, OmegaConf

    if isinstance(node, DictConfig):
        schema = OmegaConf.get_type(node)
        schema = schema if dataclasses.is_dataclass(schema) else None
        allowed = {f.name for f in dataclasses.fields(schema)} if schema is not None else None
        for k in node.keys():
            full = f"{prefix}{k}"
            if allowed is not None and k not in allowed:
                raise ConfigError(unknown_key_message(full, schema))
            if OmegaConf.is_missing(node, k):
                continue
            yield from _walk(node._get_node(k), full + ".")
    elif isinstance(node, ListConfig):
        for i in range(len(node)):
            if not OmegaConf.is_missing(node, i):
                yield from _walk(node._get_node(i), f"{prefix[:-1]}[{i}].")
    else:
        yield prefix[:-1], node._value() if hasattr(node, "_value") else node


# scene coefficients that are magnitudes or switches by strength, wherever a scene has them:
# negative values have no meaning (gravity is the magnitude g along -y / -z)
NON_NEGATIVE_SCENE_KEYS = ("alpha", "beta", "alpha_u", "delta", "g", "smooth", "freeboard", "pulse_length",
                           "tensile_epsilon", "damp_t_star", "damp_rate", "shifting", "p_background")
MAX_FRAMES = 1_000_000  # output frames of one run: more is a mistyped t_end or frame_dt


def check_keys_and_numbers(cfg) -> None:
    """ConfigError for a key outside the typed schema (also one added with ``+key=``) and for a
    number that is not finite (nan, inf), anywhere in the config: scene (material included),
    solver, output, run and the top level."""
    from omegaconf import OmegaConf

    if not OmegaConf.is_config(cfg):
        return
    for key, value in _walk(cfg, ""):
        if isinstance(value, float) and not math.isfinite(value):
            raise ConfigError(f"{key} must be a finite number, got {value}")
    scene = cfg.get("scene")
    if scene is None or OmegaConf.is_missing(cfg, "scene"):
        return
    for k in NON_NEGATIVE_SCENE_KEYS:
        v = scene.get(k) if k in scene and not OmegaConf.is_missing(scene, k) else None
        if isinstance(v, (int, float)) and not isinstance(v, bool) and v < 0:
            raise ConfigError(f"scene.{k} must be >= 0, got {v}")
    for k in ("tank", "obstacle_size"):
        v = scene.get(k)
        if v is not None and not all(isinstance(x, (int, float)) and x > 0 for x in v):
            raise ConfigError(f"scene.{k} must be positive lengths (m), got {list(v)}")
    t_end = scene.get("t_end")
    frame_dt = cfg.output.get("frame_dt") or scene.get("frame_dt")
    if isinstance(t_end, (int, float)) and isinstance(frame_dt, (int, float)) and t_end > 0 and frame_dt > 0:
        if t_end / frame_dt > MAX_FRAMES:
            raise ConfigError(f"scene.t_end={t_end} s with a frame every {frame_dt} s makes {t_end / frame_dt:.3g} "
                              f"frames (over {MAX_FRAMES:,}): raise output.frame_dt or lower scene.t_end")


def validate(cfg) -> None:
    """Check the config's settings (all but the scene's own checks, which need the scene registry:
    ``torchsph.configure.validate`` checks the whole) before any particle is made; raises
    ConfigError with one line."""
    import torch

    check_keys_and_numbers(cfg)

    from .integrators import INTEGRATORS
    from .kernels import KERNELS

    s = cfg.solver
    if s.kernel not in KERNELS:
        raise ConfigError(f"unknown kernel {s.kernel!r}; choose one of {sorted(KERNELS)}")
    if s.integrator not in INTEGRATORS:
        raise ConfigError(f"unknown integrator {s.integrator!r}; choose one of {sorted(INTEGRATORS)}")
    if s.neighbors not in ("auto", "torch", "cpp", "cuda", "torch_cluster"):
        raise ConfigError(f"unknown neighbour backend {s.neighbors!r}; choose auto, torch, cpp, cuda or torch_cluster")
    if s.cell_hash not in ("linear", "morton"):
        raise ConfigError(f"unknown cell hash {s.cell_hash!r}; choose linear or morton")
    for key in ("h_over_dx", "cfl", "force_cfl", "viscous_cfl", "neighbor_safety"):
        if getattr(s, key) is not None and not getattr(s, key) > 0:
            raise ConfigError(f"solver.{key} must be positive, got {getattr(s, key)}")
    if s.cfl > 1.0:
        raise ConfigError(f"solver.cfl={s.cfl} is above 1: the explicit scheme is unstable there")
    if s.skin is not None and s.skin < 0:
        raise ConfigError(f"solver.skin must be >= 0, got {s.skin}")
    if s.rebuild_every < 1:
        raise ConfigError(f"solver.rebuild_every must be >= 1, got {s.rebuild_every}")
    if s.max_neighbors is not None and not s.max_neighbors >= 1:
        raise ConfigError(f"solver.max_neighbors must be at least 1 (or null: sized from the initial state), "
                          f"got {s.max_neighbors}")
    if s.dt is not None and not s.dt > 0:
        raise ConfigError(f"solver.dt must be positive (or null for adaptive), got {s.dt}")
    if cfg.dtype not in ("float32", "float64"):
        raise ConfigError(f"unknown dtype {cfg.dtype!r}; choose float32 or float64")
    if cfg.device not in ("cpu", "cuda") and not str(cfg.device).startswith("cuda:"):
        raise ConfigError(f"unknown device {cfg.device!r}; choose cpu or cuda")
    if str(cfg.device).startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(f"device={cfg.device} asked for, but no CUDA GPU is available here (use device=cpu)")
    if s.neighbors == "cuda" and not str(cfg.device).startswith("cuda"):
        raise ConfigError("solver.neighbors=cuda needs device=cuda")
    if s.neighbors == "cpp" and str(cfg.device) != "cpu":
        raise ConfigError("solver.neighbors=cpp (the CUDA kernels compiled for the CPU) needs device=cpu")
    if not cfg.scene.t_end > 0:
        raise ConfigError(f"scene.t_end must be positive, got {cfg.scene.t_end}")
    if cfg.output.frame_dt is not None and not cfg.output.frame_dt > 0:
        raise ConfigError(f"output.frame_dt must be positive, got {cfg.output.frame_dt}")
    lo, hi = cfg.run.density_bounds
    if not 0 < lo < 1 < hi:
        raise ConfigError(f"run.density_bounds must satisfy 0 < lo < 1 < hi, got {list(cfg.run.density_bounds)}")
    if cfg.run.checkpoint_every is not None and not cfg.run.checkpoint_every > 0:
        raise ConfigError(f"run.checkpoint_every must be positive, got {cfg.run.checkpoint_every}")
    every_n = getattr(cfg.run, "checkpoint_every_steps", None)
    if every_n is not None and not every_n >= 1:
        raise ConfigError(f"run.checkpoint_every_steps must be at least 1, got {every_n}")
    if cfg.run.sync_every < 0:
        raise ConfigError(f"run.sync_every must be >= 0 (0: once per frame), got {cfg.run.sync_every}")
    sync_time = getattr(cfg.run, "sync_time", None)
    if sync_time is not None and not sync_time > 0:
        raise ConfigError(f"run.sync_time must be positive (or null: once per frame), got {sync_time}")
    frac = getattr(cfg.run, "max_retired_fraction", 0.01)
    if not 0 <= frac <= 1:
        raise ConfigError(f"run.max_retired_fraction must be in [0, 1], got {frac}")
    if cfg.run.max_steps is not None and not cfg.run.max_steps >= 1:
        raise ConfigError(f"run.max_steps must be at least 1 (or null), got {cfg.run.max_steps}")
    if not isinstance(cfg.run.resume, (bool, str)) or (isinstance(cfg.run.resume, str) and not cfg.run.resume.strip()):
        raise ConfigError(f"run.resume must be false, true, auto or a checkpoint path, got {cfg.run.resume!r}")
