"""Typed configs of the dataset app, parameter distributions and the checks made before any run.

The dataset app's config is the main config (scene, solver, output, run, device, dtype, seed; see
``torchsph.config``) plus a ``dataset`` group (``conf/dataset/<recipe>.yaml``, schema
``DatasetConfig``). A recipe selects its scene (``override /scene: ...`` in its defaults list) and
sets the scene's defaults; command-line overrides of ``scene.*`` apply on top.

Parameter distributions (``dataset.params``, one mapping per drawn parameter; the command line
adds one with ``+dataset.params.KEY={dist:uniform,low:A,high:B}``):

    dist: uniform   low, high          x ~ U[low, high]
    dist: normal    mean, std, low, high   x ~ N(mean, std^2) truncated to [low, high] (redrawn)
    dist: choice    choices            x drawn uniformly from the list

A key names a scene field (``H``, ``sigma``, ``material.C1`` for a nested one) or one of the
dataset-layer parameters that act on the built state (``torchsph.dataset.generate``):

    column_aspect     dam breaks: column length / height at a fixed fluid-particle count (-)
    velocity_noise    amplitude (m/s) of a random divergence-free low-mode velocity field added to
                      the fluid at t = 0 (``dataset.noise_modes`` modes per axis)
    centre_x, centre_y  pressure_wave: the deposition centre (m) relative to the square's centre
    flow_modes        taylor_green: the initial velocity is a random periodic divergence-free field
                      with wavenumbers 1..flow_modes (replacing the Taylor-Green field), max speed U

Bounds are checked before anything runs: every corner of the parameter box (each parameter at its
low/high or each of its choices) is turned into a scene config and validated by the scene's own
``validate``, so a range that puts a column outside its tank fails at once, with one line.

Seeds: trajectory slot i (train slots first, then valid, then test; S slots in all) first tries
``dataset.seed + i``; its k-th replacement after a blow-up uses ``dataset.seed + i + k S``. A slot's
seeds thus never depend on the order in which jobs run, which is what resuming and parallel jobs need.
"""
from __future__ import annotations

import hashlib
import itertools
import json
import math
from dataclasses import dataclass, field, fields
from typing import Any, Dict, List, Optional

from omegaconf import OmegaConf

from ..config import Config, ConfigError

DISTRIBUTIONS = ("uniform", "normal", "choice")
STATE_PARAMS = {"column_aspect": ("dam_break", "dam_break_3d"), "velocity_noise": None,
                "centre_x": ("pressure_wave",), "centre_y": ("pressure_wave",), "flow_modes": ("taylor_green",)}
SPLITS = ("train", "valid", "test")
MAX_FRAMES = 100_000


@dataclass
class Distribution:
    dist: str = "uniform"  # uniform | normal | choice
    low: Optional[float] = None
    high: Optional[float] = None
    mean: Optional[float] = None
    std: Optional[float] = None
    choices: Optional[List[Any]] = None


@dataclass
class DatasetConfig:
    name: str = "custom"  # the recipe's name (folder name suffix)
    case: str = "CUS"  # three capital letters: LagrangeBench's case code (DAM, TGV, ...)
    num_train: int = 50
    num_valid: int = 25
    num_test: int = 25
    num_frames: int = 401  # stored frames per trajectory (t = 0 included)
    frame_dt: float = 0.01  # time between stored frames (s); the run ends at (num_frames - 1) frame_dt
    seed: int = 0  # the first trajectory's seed
    params: Dict[str, Any] = field(default_factory=dict)  # key -> a Distribution's fields (see distributions())
    noise_modes: int = 2  # modes per axis of the velocity_noise field
    wall_layers_kept: Optional[int] = None  # wall layers written to the files (None: all)
    max_retries: int = 5  # replacement seeds per slot after blow-ups
    batch_size: Any = 1  # members run as one particle system: an integer, or "auto" (CUDA: from free memory)
    max_batch: int = 128  # upper bound of batch_size=auto
    shard: int = 0  # this job's share of the slots: those with index % num_shards == shard
    num_shards: int = 1  # (a Hydra multirun sweeps dataset.shard=0,...,num_shards-1)
    merge: bool = True  # write the splits when every slot is done
    compression: int = 1  # gzip level of the work and split files (1: fastest)
    fields: List[str] = field(default_factory=list)  # per-frame fields written beside position: velocity, density, pressure


@dataclass
class DatasetAppConfig(Config):
    dataset: DatasetConfig = field(default_factory=DatasetConfig)


# keys that change how the work is done, not what the dataset holds: left out of the config hash
EXECUTION_KEYS = {"dataset": ("batch_size", "max_batch", "shard", "num_shards", "merge", "compression"),
                  "solver": ("neighbors", "cell_hash", "skin", "rebuild_every", "neighbor_safety", "max_neighbors",
                             "interactions", "compile", "compile_scope", "cuda_graphs", "graph_rebuild"),
                  "run": ("checkpoint_every", "checkpoint_every_steps", "resume", "sync_every", "max_steps",
                          "traceback")}
HASHED_TOP = ("dataset", "scene", "solver", "run", "dtype")


def register() -> None:
    """Register the app schema (``base_dataset_app``, which types the ``dataset`` recipe keys)."""
    from hydra.core.config_store import ConfigStore

    from ..configure import register_configs

    register_configs()
    cs = ConfigStore.instance()
    cs.store(name="base_dataset_app", node=DatasetAppConfig)


def config_hash(cfg) -> str:
    """sha256 (16 hex digits) of what determines the dataset's content (``HASHED_TOP`` less the
    execution keys): the same hash means the same trajectories."""
    d = OmegaConf.to_container(cfg, resolve=True)
    keep = {}
    for top in HASHED_TOP:
        v = d.get(top)
        if isinstance(v, dict):
            v = {k: x for k, x in v.items() if k not in EXECUTION_KEYS.get(top, ())}
        keep[top] = v
    return hashlib.sha256(json.dumps(keep, sort_keys=True, default=str).encode()).hexdigest()[:16]


def split_sizes(ds) -> dict[str, int]:
    return {"train": ds.num_train, "valid": ds.num_valid, "test": ds.num_test}


def slots(ds) -> list[tuple[int, str, int]]:
    """(slot index, split, index in the split) for every trajectory of the dataset."""
    out, i = [], 0
    for split, n in split_sizes(ds).items():
        for k in range(n):
            out.append((i, split, k))
            i += 1
    return out


def seed_of(ds, slot: int, attempt: int) -> int:
    return int(ds.seed) + slot + attempt * len(slots(ds))


# -- drawing -----------------------------------------------------------------------------------
def distributions(ds) -> dict[str, Distribution]:
    """``dataset.params`` as Distribution objects. The entries are plain mappings in the config
    (so that the command line can add one: ``+dataset.params.KEY={dist:uniform,low:A,high:B}``);
    unknown fields are a ConfigError."""
    names = {f.name for f in fields(Distribution)}
    out = {}
    for key, v in ds.params.items():
        d = OmegaConf.to_container(v, resolve=True) if OmegaConf.is_config(v) else v
        if not isinstance(d, dict):
            raise ConfigError(f"dataset.params.{key} must be a mapping like {{dist: uniform, low: A, high: B}}, got {d!r}")
        bad = sorted(set(d) - names)
        if bad:
            raise ConfigError(f"dataset.params.{key}: unknown field(s) {', '.join(bad)}; a distribution has "
                              f"{', '.join(sorted(names))}")
        out[key] = Distribution(**d)
    return out


def draw(ds, seed: int) -> dict[str, Any]:
    """The parameters of one trajectory, drawn with ``numpy.random.default_rng(seed)`` in key order."""
    import numpy as np

    rng = np.random.default_rng(seed)
    out = {}
    dists = distributions(ds)
    for key in sorted(dists):
        d = dists[key]
        if d.dist == "uniform":
            out[key] = float(rng.uniform(d.low, d.high))
        elif d.dist == "normal":
            for _ in range(1000):
                x = float(rng.normal(d.mean, d.std))
                if d.low <= x <= d.high:
                    break
            else:  # pragma: no cover - excluded by check_distribution
                raise ConfigError(f"dataset.params.{key}: normal draws never fall in [{d.low}, {d.high}]")
            out[key] = x
        else:
            c = list(d.choices)
            out[key] = c[int(rng.integers(len(c)))]
    return out


def corners(ds) -> list[dict[str, Any]]:
    """Every corner of the parameter box (low/high, or each choice), at most 256 of them."""
    dists = distributions(ds)
    keys = sorted(dists)
    vals = []
    for k in keys:
        d = dists[k]
        vals.append(list(d.choices) if d.dist == "choice" else [float(d.low), float(d.high)])
    combos = list(itertools.islice(itertools.product(*vals), 256))
    return [dict(zip(keys, c)) for c in combos] or [{}]


# -- checks --------------------------------------------------------------------------------------
def check_distribution(key: str, d) -> None:
    where = f"dataset.params.{key}"
    if d.dist not in DISTRIBUTIONS:
        raise ConfigError(f"{where}: unknown distribution {d.dist!r}; choose one of {', '.join(DISTRIBUTIONS)}")
    if d.dist == "choice":
        if not d.choices:
            raise ConfigError(f"{where}: a choice needs a non-empty list 'choices'")
        return
    for name in ("low", "high") + (("mean", "std") if d.dist == "normal" else ()):
        v = getattr(d, name)
        if v is None or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ConfigError(f"{where}: a {d.dist} distribution needs a finite '{name}', got {v}")
    if not d.low <= d.high:
        raise ConfigError(f"{where}: low={d.low} is above high={d.high}")
    if d.dist == "normal":
        if not d.std > 0:
            raise ConfigError(f"{where}: std must be positive, got {d.std}")
        z_lo, z_hi = (d.low - d.mean) / d.std, (d.high - d.mean) / d.std
        mass = 0.5 * (math.erf(z_hi / math.sqrt(2)) - math.erf(z_lo / math.sqrt(2)))
        if mass < 1e-3:
            raise ConfigError(f"{where}: [low, high] = [{d.low}, {d.high}] holds almost none of N({d.mean}, {d.std}^2)")
