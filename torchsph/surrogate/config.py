"""Typed Hydra configs of the surrogate apps (``conf/surrogate/``); unknown keys are errors.

train.yaml: dataset (folder), model (group: gns_10_128, ...), train (batch, noise, pushforward,
seed), optim (AdamW and the exponential decay), trainer (Lightning: steps, time, devices,
precision, validation and checkpoint cadence, compile), eval (validation rollouts), graph
(neighbour backend), output (run folder), ckpt_path (resume).
rollout.yaml: ckpt, dataset, split, rollout (steps, windows, metrics), graph, device, output.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from datetime import timedelta
from typing import Any, Optional

from omegaconf import MISSING

from ..config import ConfigError
from .model import GNSConfig


MATMUL_PRECISIONS = ("highest", "high", "medium")  # torch.set_float32_matmul_precision
COMPILE_CHOICES = ("auto", "true", "false", "reduce-overhead", "max-autotune-no-cudagraphs")


@dataclass
class TrainConfig:
    batch_size: int = 1  # windows per optimiser step
    noise_std: Optional[float] = None  # random-walk noise std (last input velocity); None: NOISE_TO_ACC_STD x the dataset's acc_std
    pushforward_steps: list = field(default_factory=lambda: [-1, 20000, 300000, 400000])  # step from which each unroll count is drawn
    pushforward_unrolls: list = field(default_factory=lambda: [0, 1, 2, 3])  # unrolls without gradient
    pushforward_probs: list = field(default_factory=lambda: [18.0, 2.0, 1.0, 1.0])  # relative probabilities
    pushforward_start: str = "clean"  # unrolls start from the clean window (LagrangeBench) or the noisy one
    pushforward_kinematic: str = "model"  # walls in unrolls: integrated with the model's output (LagrangeBench) or the truth
    num_workers: int = 2  # data-loader processes
    windows_on_device: bool = False  # hold the whole train split on the training device and slice batches there (no workers)
    cuda_graph: bool = False  # record the step as CUDA graphs and replay them (torchsph.surrogate.capture)
    cuda_graph_scope: str = "backward"  # what a graph holds: backward (pushforward, forward, loss, backward; AdamW eager after the overflow check) | step (AdamW too)
    seed: int = 0


@dataclass
class OptimConfig:
    lr: float = 5e-4  # initial learning rate (AdamW)
    lr_final: float = 1e-6  # floor of the decay
    lr_decay_rate: float = 0.1  # factor per lr_decay_steps
    lr_decay_steps: float = 1e5
    weight_decay: float = 1e-8
    fused: str = "auto"  # AdamW's fused kernel: auto (on for CUDA) | true | false (torch's default: for-each on CUDA)


@dataclass
class TrainerConfig:
    max_steps: int = 500000  # optimiser steps in all (a resumed run continues the count)
    max_time: Any = None  # wall-time limit of this run: minutes (a number) or "90s", "10m", "1.5h"; None: off
    accelerator: str = "auto"  # auto | cpu | gpu
    devices: Any = 1  # GPUs (DDP when > 1) or "auto"
    precision: str = "32-true"  # 32-true | bf16-mixed
    val_check_interval: int = 10000  # steps between validation rollouts
    checkpoint_every_n_steps: int = 1000  # steps between writes of last.ckpt (also at the end and on a stop)
    log_every_n_steps: int = 100
    compile: str = "auto"  # torch.compile of the model: auto (on for CUDA) | true | false | reduce-overhead (compiled, its CUDA graphs) | max-autotune-no-cudagraphs
    matmul_precision: str = "highest"  # float32 matrix products: highest (fp32) | high (TF32 on tensor cores, JAX's GPU default) | medium (bf16)
    progress: bool = True  # progress bar


@dataclass
class EvalConfig:
    rollout_steps: int = 20  # steps of each validation rollout (MSE5, MSE20)
    num_windows: Optional[int] = 50  # validation windows per validation, evenly spread over the split (None: all; LagrangeBench's n_trajs 50)


@dataclass
class GraphConfig:
    backend: str = "auto"  # auto (cuda on GPUs, cpp on CPUs) | torch | cpp | cuda
    safety: float = 2.0  # neighbour-capacity safety factor at allocation
    layout: str = "dense"  # edges for the GNS: dense rows (K + 1 slots a particle) | compact (a flat list of capacity edge_safety x the count)
    edge_safety: float = 1.25  # compact layout: edge capacity / the edge count at allocation


@dataclass
class OutputConfig:
    dir: Optional[str] = None  # run folder (last.ckpt, logs, learning_curve.csv)


@dataclass
class SurrogateTrainConfig:
    dataset: str = MISSING
    model: GNSConfig = field(default_factory=GNSConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    trainer: TrainerConfig = field(default_factory=TrainerConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    graph: GraphConfig = field(default_factory=GraphConfig)
    output: OutputConfig = field(default_factory=OutputConfig)
    ckpt_path: Optional[str] = None  # resume from this checkpoint; "auto": output.dir/last.ckpt if it exists
    traceback: bool = False


@dataclass
class RolloutOptions:
    steps: int = 20  # rollout steps per window (-1: the whole trajectory after the input frames)
    num_windows: Optional[int] = None  # windows to roll out (None: all of the split)
    sinkhorn: bool = True
    sinkhorn_stride: int = 1  # every n-th frame for the Sinkhorn divergence
    sinkhorn_definition: str = "ott"  # ott (LagrangeBench's default: eps = 0.05 x mean cost) | pot (reg 0.1)
    plots: bool = True


@dataclass
class SurrogateRolloutConfig:
    ckpt: str = MISSING
    dataset: str = MISSING
    split: str = "test"
    rollout: RolloutOptions = field(default_factory=RolloutOptions)
    graph: GraphConfig = field(default_factory=GraphConfig)
    device: str = "auto"  # auto | cpu | cuda
    output: OutputConfig = field(default_factory=OutputConfig)
    traceback: bool = False


def register() -> None:
    from hydra.core.config_store import ConfigStore

    cs = ConfigStore.instance()
    cs.store(name="surrogate_train_schema", node=SurrogateTrainConfig)
    cs.store(name="surrogate_rollout_schema", node=SurrogateRolloutConfig)
    cs.store(group="model", name="base_gns", node=GNSConfig)


def parse_duration(value) -> Optional[timedelta]:
    """trainer.max_time: a number of minutes, or a string "<x>s|m|h", or "DD:HH:MM:SS"."""
    if value is None:
        return None
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        if not value > 0 or not math.isfinite(value):
            raise ConfigError(f"trainer.max_time must be positive, got {value}")
        return timedelta(minutes=float(value))
    text = str(value).strip().lower()
    m = re.fullmatch(r"([0-9]*\.?[0-9]+)\s*(s|sec|m|min|h)?", text)
    if m:
        x = float(m.group(1))
        unit = m.group(2) or "m"
        seconds = x * {"s": 1, "sec": 1, "m": 60, "min": 60, "h": 3600}[unit]
        if seconds <= 0:
            raise ConfigError(f"trainer.max_time must be positive, got {value}")
        return timedelta(seconds=seconds)
    parts = text.split(":")
    if len(parts) == 4 and all(p.isdigit() for p in parts):
        d, h, mi, s = map(int, parts)
        return timedelta(days=d, hours=h, minutes=mi, seconds=s)
    raise ConfigError(f"trainer.max_time={value!r}: give minutes (a number) or '90s', '10m', '1.5h', 'DD:HH:MM:SS'")


def validate_train(cfg) -> None:
    t, o, tr, m = cfg.train, cfg.optim, cfg.trainer, cfg.model
    for key, v in (("model.num_mp_steps", m.num_mp_steps), ("model.latent_size", m.latent_size),
                   ("model.num_mlp_layers", m.num_mlp_layers), ("model.embedding_size", m.embedding_size),
                   ("train.batch_size", t.batch_size), ("trainer.max_steps", tr.max_steps),
                   ("trainer.val_check_interval", tr.val_check_interval),
                   ("trainer.checkpoint_every_n_steps", tr.checkpoint_every_n_steps),
                   ("eval.rollout_steps", cfg.eval.rollout_steps)):
        if not isinstance(v, int) or v < 1:
            raise ConfigError(f"{key} must be a positive integer, got {v}")
    if str(cfg.trainer.matmul_precision) not in MATMUL_PRECISIONS:
        raise ConfigError(f"trainer.matmul_precision={cfg.trainer.matmul_precision!r}; choose {' | '.join(MATMUL_PRECISIONS)}")
    if str(cfg.trainer.compile).lower() not in COMPILE_CHOICES:
        raise ConfigError(f"trainer.compile={cfg.trainer.compile!r}; choose {' | '.join(COMPILE_CHOICES)}")
    if m.input_seq_length < 2:
        raise ConfigError(f"model.input_seq_length must be >= 2, got {m.input_seq_length}")
    if t.pushforward_start not in ("clean", "noisy"):
        raise ConfigError(f"train.pushforward_start={t.pushforward_start!r}; choose clean or noisy")
    if t.pushforward_kinematic not in ("model", "truth"):
        raise ConfigError(f"train.pushforward_kinematic={t.pushforward_kinematic!r}; choose model or truth")
    if m.aggregate not in ("delta", "updated"):
        raise ConfigError(f"model.aggregate={m.aggregate!r}; choose delta or updated")
    if t.noise_std is not None and t.noise_std < 0:
        raise ConfigError(f"train.noise_std must be >= 0, got {t.noise_std}")
    if not (len(t.pushforward_steps) == len(t.pushforward_unrolls) == len(t.pushforward_probs)) or not t.pushforward_steps:
        raise ConfigError("train.pushforward_steps, _unrolls and _probs must be lists of equal, non-zero length")
    if list(t.pushforward_steps) != sorted(t.pushforward_steps):
        raise ConfigError("train.pushforward_steps must be in increasing order")
    if any(u < 0 for u in t.pushforward_unrolls) or any(p < 0 for p in t.pushforward_probs):
        raise ConfigError("train.pushforward_unrolls and _probs must be >= 0")
    if not o.lr > 0 or not o.lr_final > 0 or not 0 < o.lr_decay_rate <= 1 or not o.lr_decay_steps > 0:
        raise ConfigError("optim: lr and lr_final must be > 0, lr_decay_rate in (0, 1], lr_decay_steps > 0")
    if tr.precision not in ("32-true", "32", "bf16-mixed"):
        raise ConfigError(f"trainer.precision={tr.precision!r}; choose 32-true or bf16-mixed")
    if str(o.fused).lower() not in ("auto", "true", "false"):
        raise ConfigError(f"optim.fused={o.fused!r}; choose auto, true or false")
    if t.cuda_graph_scope not in ("backward", "step"):
        raise ConfigError(f"train.cuda_graph_scope={t.cuda_graph_scope!r}; choose backward or step")
    if t.cuda_graph:
        if tr.precision not in ("32-true", "32"):
            raise ConfigError(f"train.cuda_graph records fp32 steps: set trainer.precision=32-true, not {tr.precision}")
        if not (tr.devices == 1 or str(tr.devices) == "1"):
            raise ConfigError(f"train.cuda_graph runs on one device, not trainer.devices={tr.devices}")
    if cfg.graph.backend not in ("auto", "torch", "cpp", "cuda"):
        raise ConfigError(f"graph.backend={cfg.graph.backend!r}; choose auto, torch, cpp or cuda")
    if not cfg.graph.safety >= 1:
        raise ConfigError(f"graph.safety must be >= 1, got {cfg.graph.safety}")
    parse_duration(tr.max_time)


__all__ = ["TrainConfig", "OptimConfig", "TrainerConfig", "EvalConfig", "GraphConfig", "OutputConfig",
           "SurrogateTrainConfig", "RolloutOptions", "SurrogateRolloutConfig", "register", "parse_duration",
           "validate_train"]
