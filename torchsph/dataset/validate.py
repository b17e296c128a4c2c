"""Every check on a dataset config that needs no simulation, run before anything is written
(one-line ConfigError): split sizes, frame count and spacing, batching and sharding keys, the
parameter distributions, and each corner of the parameter box built as a scene config."""
from __future__ import annotations

import math

from omegaconf import OmegaConf

from ..config import ConfigError
from ..configure import validate
from .config import MAX_FRAMES, STATE_PARAMS, check_distribution, corners, distributions, split_sizes
from .layout import OPTIONAL_FIELDS
from .generate import scene_config_for


def validate_dataset(cfg) -> None:
    """Every check on the dataset config that needs no simulation (one-line ConfigError)."""
    ds = cfg.dataset
    validate(cfg)
    for split, n in split_sizes(ds).items():
        if not isinstance(n, int) or n < 0:
            raise ConfigError(f"dataset.num_{split} must be a non-negative integer, got {n}")
    if ds.num_train < 1:
        raise ConfigError(f"dataset.num_train must be at least 1, got {ds.num_train}")
    if ds.num_valid + ds.num_test < 1:
        raise ConfigError("dataset.num_valid + dataset.num_test must be at least 1 (LagrangeBench reads valid and test)")
    if not (isinstance(ds.case, str) and len(ds.case) == 3 and ds.case.isalpha() and ds.case.isupper()):
        raise ConfigError(f"dataset.case must be three capital letters (LagrangeBench's case code), got {ds.case!r}")
    if not ds.frame_dt > 0 or not math.isfinite(ds.frame_dt):
        raise ConfigError(f"dataset.frame_dt must be a positive number of seconds, got {ds.frame_dt}")
    if not isinstance(ds.num_frames, int) or ds.num_frames < 3:
        raise ConfigError(f"dataset.num_frames must be an integer >= 3 (an acceleration needs three frames), "
                          f"got {ds.num_frames}")
    if ds.num_frames > MAX_FRAMES:
        raise ConfigError(f"dataset.num_frames={ds.num_frames} cannot be reached: over {MAX_FRAMES} frames")
    if cfg.run.max_steps is not None:
        raise ConfigError("run.max_steps would stop trajectories before their last frame; leave it null for datasets")
    if cfg.solver.dt is not None:
        ratio = ds.frame_dt / cfg.solver.dt
        if ratio < 1 - 1e-9:
            raise ConfigError(f"the frame spacing dataset.frame_dt={ds.frame_dt:g} s is shorter than solver.dt="
                              f"{cfg.solver.dt:g} s")
        if abs(ratio - round(ratio)) > 1e-6 * ratio:
            raise ConfigError(f"dataset.frame_dt={ds.frame_dt:g} s is not a whole number of solver.dt={cfg.solver.dt:g} s "
                              f"steps: frames could not be equally spaced")
    extra = list(ds.fields) if ds.fields is not None else []
    bad = [f for f in extra if f not in OPTIONAL_FIELDS]
    if bad or len(set(extra)) != len(extra):
        raise ConfigError(f"dataset.fields={extra} must list distinct names among {list(OPTIONAL_FIELDS)} "
                          "(position is always written), e.g. dataset.fields=[velocity,pressure]")
    if not isinstance(ds.noise_modes, int) or ds.noise_modes < 1:
        raise ConfigError(f"dataset.noise_modes must be an integer >= 1, got {ds.noise_modes}")
    if ds.wall_layers_kept is not None and ds.wall_layers_kept < 1:
        raise ConfigError(f"dataset.wall_layers_kept must be >= 1 (or null: all), got {ds.wall_layers_kept}")
    if ds.max_retries < 0:
        raise ConfigError(f"dataset.max_retries must be >= 0, got {ds.max_retries}")
    bs = ds.batch_size
    if not (bs == "auto" or (isinstance(bs, int) and bs >= 1)):
        raise ConfigError(f"dataset.batch_size must be an integer >= 1 or 'auto', got {bs!r}")
    if not (isinstance(ds.num_shards, int) and ds.num_shards >= 1 and isinstance(ds.shard, int)
            and 0 <= ds.shard < ds.num_shards):
        raise ConfigError(f"dataset.shard must be in [0, dataset.num_shards), got shard={ds.shard}, "
                          f"num_shards={ds.num_shards}")
    scene_fields = set(OmegaConf.to_container(cfg.scene).keys())
    for key, d in distributions(ds).items():
        check_distribution(key, d)
        if key in STATE_PARAMS:
            allowed = STATE_PARAMS[key]
            if allowed is not None and cfg.scene.name not in allowed:
                raise ConfigError(f"dataset.params.{key} applies to the scenes {', '.join(allowed)}, "
                                  f"not {cfg.scene.name}")
        elif key.split(".")[0] not in scene_fields or key in ("name",):
            raise ConfigError(f"dataset.params.{key}: scene {cfg.scene.name} has no field {key!r} "
                              f"(and it is not one of {', '.join(STATE_PARAMS)})")
    for corner in corners(ds):
        scene_config_for(cfg, corner)  # raises ConfigError for a corner outside what the scene accepts
