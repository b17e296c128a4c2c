"""``python -m torchsph.surrogate.train dataset=DIR model=gns_10_128 [key=value ...]`` (Hydra app).

Trains a GNS on a dataset folder (LagrangeBench layout) and writes into ``output.dir``:
  last.ckpt            the Lightning checkpoint (model, optimiser, schedule, loop counters, the data
                       stream's step): written every ``trainer.checkpoint_every_n_steps``, at the end,
                       on ``trainer.max_time`` and on Ctrl-C, each time via a temporary file + rename
  best.ckpt            the checkpoint of the lowest validation MSE over all rollout steps
                       (``val/mse_rollout``: MSE20 with the default 20 steps), rewritten at every
                       validation that improves on it, as LagrangeBench keeps its "best" model
                       (the one its test evaluation rolls out); the record in best.json
  learning_curve.csv   step, wall_s (training wall time summed over runs), val_mse5, val_mse20,
                       val_mse_rollout, train_loss: one row per validation
  logs/                CSV (``logs/csv/version_*/metrics.csv``) and TensorBoard (``logs/tb``) logs
  config.yaml          the resolved config
``ckpt_path=RUN/last.ckpt`` (or ``ckpt_path=auto``: output.dir/last.ckpt if present) resumes
exactly: the same next batches, noise and pushforward draws as an uninterrupted run. A checkpoint
of another dataset or model config is refused with a one-line error before training starts.
"""
from __future__ import annotations

import csv
import json
import os
import sys
import time
from pathlib import Path

import torch

from ..config import ConfigError
from .config import parse_duration, register, validate_train

CHECKPOINT = "last.ckpt"
BEST = "best.ckpt"


def _callbacks():
    import lightning.pytorch as pl

    class AtomicCheckpoint(pl.Callback):
        """last.ckpt every n steps, at the end and on an exception, written atomically."""

        def __init__(self, path: Path, every: int):
            self.path, self.every = Path(path), int(every)
            self._last_saved = -1

        def save(self, trainer):
            if trainer.global_step == self._last_saved:
                return
            tmp = self.path.with_name(self.path.name + ".tmp")
            trainer.save_checkpoint(str(tmp))
            if trainer.is_global_zero:
                os.replace(tmp, self.path)
            trainer.strategy.barrier()
            self._last_saved = trainer.global_step

        def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
            if trainer.global_step % self.every == 0:
                self.save(trainer)

        def on_train_end(self, trainer, pl_module):
            self.save(trainer)

        def on_exception(self, trainer, pl_module, exception):
            if isinstance(exception, KeyboardInterrupt) and trainer.global_step > 0:
                self.save(trainer)

    class BestCheckpoint(pl.Callback):
        """best.ckpt at every validation whose ``monitor`` is below the best so far (kept across
        resumed runs), written atomically, with best.json (step, value)."""

        def __init__(self, path: Path, monitor: str = "val/mse_rollout"):
            self.path, self.monitor = Path(path), monitor
            self.best = float("inf")

        def state_dict(self):
            return {"best": self.best}

        def load_state_dict(self, state):
            self.best = float(state.get("best", float("inf")))

        def on_validation_end(self, trainer, pl_module):
            if trainer.sanity_checking or self.monitor not in trainer.callback_metrics:
                return
            value = float(trainer.callback_metrics[self.monitor])
            if not value < self.best:
                return
            self.best = value
            tmp = self.path.with_name(self.path.name + ".tmp")
            trainer.save_checkpoint(str(tmp))
            if trainer.is_global_zero:
                os.replace(tmp, self.path)
                from ..io import atomic_write_text

                atomic_write_text(self.path.with_suffix(".json"), json.dumps(
                    {"step": int(trainer.global_step), self.monitor: value}))
            trainer.strategy.barrier()

    class WallClockLimit(pl.Callback):
        """Stop this run after ``limit`` seconds of wall time (checked after every step); unlike
        Lightning's Timer, the limit is per run, so a resumed run gets its own budget."""

        def __init__(self, limit_s: float):
            self.limit_s = float(limit_s)
            self.t0 = None

        def on_train_start(self, trainer, pl_module):
            self.t0 = time.monotonic()

        def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
            over = time.monotonic() - self.t0 > self.limit_s
            if trainer.world_size > 1:
                over = trainer.strategy.reduce_boolean_decision(over, all=False)
            if over:
                trainer.should_stop = True

    class LearningCurve(pl.Callback):
        """learning_curve.csv: a row per validation; training wall time accumulates over resumed runs."""

        COLUMNS = ["step", "wall_s", "val_mse5", "val_mse20", "val_mse_rollout", "train_loss"]

        def __init__(self, path: Path):
            self.path = Path(path)
            self.wall_before = 0.0
            self.t0 = None

        def state_dict(self):
            return {"wall_s": self.wall_s()}

        def load_state_dict(self, state):
            self.wall_before = float(state.get("wall_s", 0.0))

        def wall_s(self) -> float:
            return self.wall_before + (time.monotonic() - self.t0 if self.t0 is not None else 0.0)

        def on_train_start(self, trainer, pl_module):
            self.t0 = time.monotonic()
            if trainer.is_global_zero and self.path.exists():  # drop rows past the resumed step
                with open(self.path) as f:
                    rows = [r for r in csv.DictReader(f) if r.get("step") and int(r["step"]) <= trainer.global_step]
                tmp = self.path.with_name(self.path.name + ".tmp")
                with open(tmp, "w", newline="") as f:
                    w = csv.DictWriter(f, self.COLUMNS)
                    w.writeheader()
                    w.writerows(rows)
                os.replace(tmp, self.path)

        def on_validation_end(self, trainer, pl_module):
            if trainer.sanity_checking or not trainer.is_global_zero:
                return
            m = trainer.callback_metrics
            get = lambda k: float(m[k]) if k in m else ""  # noqa: E731
            new = not self.path.exists()
            with open(self.path, "a", newline="") as f:
                w = csv.DictWriter(f, self.COLUMNS)
                if new:
                    w.writeheader()
                w.writerow({"step": trainer.global_step, "wall_s": round(self.wall_s(), 3), "val_mse5": get("val/mse5"),
                            "val_mse20": get("val/mse20"), "val_mse_rollout": get("val/mse_rollout"),
                            "train_loss": get("train/loss")})
                f.flush()

    class LossProgressBar(pl.callbacks.TQDMProgressBar):
        """Lightning's bar with the training loss, read from the device once per ``every`` steps
        (the loss is logged as a device tensor; reading it each step would synchronise each step)."""

        def __init__(self, refresh_rate: int, every: int):
            super().__init__(refresh_rate=refresh_rate)
            self.every = max(1, int(every))
            self._loss, self._interval = None, -1

        def get_metrics(self, trainer, pl_module):
            items = super().get_metrics(trainer, pl_module)
            interval = trainer.global_step // self.every
            if interval != self._interval and "train/loss" in trainer.callback_metrics:
                self._loss, self._interval = float(trainer.callback_metrics["train/loss"]), interval
            if self._loss is not None:
                items["loss"] = f"{self._loss:.3g}"
            return items

    return AtomicCheckpoint, WallClockLimit, LearningCurve, BestCheckpoint, LossProgressBar


def resolve_resume(ckpt_path, outdir: Path):
    """The checkpoint to resume from (None: a fresh run)."""
    if ckpt_path in (None, "", "none", "null"):
        return None
    if str(ckpt_path) == "auto":
        p = outdir / CHECKPOINT
        return p if p.exists() else None
    p = Path(ckpt_path)
    if not p.is_file():
        raise ConfigError(f"ckpt_path={ckpt_path}: no such checkpoint file")
    return p


def check_checkpoint(path: Path, fingerprint: str, model: dict) -> dict:
    """The checkpoint's hyper-parameters; ConfigError when it is not of this dataset and model."""
    try:
        ck = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as err:
        raise ConfigError(f"{path} is not a readable checkpoint: {type(err).__name__}: {err}") from err
    hp = ck.get("hyper_parameters") if isinstance(ck, dict) else None
    if not hp or "fingerprint" not in hp or "model" not in hp:
        raise ConfigError(f"{path} is not a torchsph surrogate checkpoint (no dataset fingerprint / model config)")
    if hp["fingerprint"] != fingerprint:
        raise ConfigError(f"{path} was trained on another dataset (metadata fingerprint {hp['fingerprint']} != "
                          f"{fingerprint}, trained on {hp.get('dataset')})")
    if model is not None and dict(hp["model"]) != dict(model):
        diff = sorted(k for k in set(hp["model"]) | set(model) if hp["model"].get(k) != model.get(k))
        what = ", ".join(f"{k}: {hp['model'].get(k)} != {model.get(k)}" for k in diff)
        raise ConfigError(f"{path} has another model config ({what})")
    return hp


def fit(cfg, callbacks=(), progress: bool | None = None):
    """Train from a resolved config; returns (trainer, module). The Python entry point of the app."""
    from omegaconf import OmegaConf

    from .data import SPLITS, load_info, split_shape

    validate_train(cfg)
    if cfg.train.cuda_graph:
        from .capture import records

        if records() and not (cfg.trainer.accelerator in ("gpu", "cuda", "auto") and torch.cuda.is_available()):
            raise ConfigError("train.cuda_graph needs a CUDA device")
    info = load_info(cfg.dataset)  # the dataset's and the checkpoint's checks before Lightning loads
    if cfg.train.cuda_graph and info.force_fn is not None and info.force_fn.constant is None:
        raise ConfigError("train.cuda_graph needs a constant external force (this dataset's force_fn is "
                          "evaluated on the host every step)")
    shapes = {s: split_shape(Path(cfg.dataset), s)[2:] for s in SPLITS}
    if len(set(shapes.values())) != 1:
        raise ConfigError(f"dataset {cfg.dataset}: splits differ in (particles, dim): {shapes}")
    model_cfg = OmegaConf.to_container(cfg.model, resolve=True)
    outdir = Path(cfg.output.dir)
    resume = resolve_resume(cfg.ckpt_path, outdir)
    if resume is not None:
        check_checkpoint(resume, info.fingerprint(), model_cfg)
    outdir.mkdir(parents=True, exist_ok=True)

    import lightning.pytorch as pl
    from lightning.pytorch.loggers import CSVLogger, TensorBoardLogger

    from .data import WindowDataModule
    from .module import GNSModule

    data = WindowDataModule(cfg.dataset, batch_size=cfg.train.batch_size, input_seq_length=cfg.model.input_seq_length,
                            max_unroll=max(cfg.train.pushforward_unrolls), rollout_steps=cfg.eval.rollout_steps,
                            num_eval_windows=cfg.eval.num_windows, num_workers=cfg.train.num_workers,
                            seed=cfg.train.seed, windows_on_device=cfg.train.windows_on_device)
    accel = cfg.trainer.accelerator
    on_gpu = accel in ("gpu", "cuda") or (accel == "auto" and torch.cuda.is_available())
    comp = str(cfg.trainer.compile).lower()
    compile_model = on_gpu if comp == "auto" else (comp if comp not in ("true", "false") else comp == "true")
    torch.set_float32_matmul_precision(str(cfg.trainer.matmul_precision))
    pl.seed_everything(cfg.train.seed, workers=True, verbose=False)
    module = GNSModule(model_cfg, OmegaConf.to_container(cfg.train, resolve=True),
                       OmegaConf.to_container(cfg.optim, resolve=True), OmegaConf.to_container(cfg.eval, resolve=True),
                       OmegaConf.to_container(cfg.graph, resolve=True), str(cfg.dataset), data.info.fingerprint(),
                       compile_model)
    from ..io import atomic_write_text

    atomic_write_text(outdir / "config.yaml", OmegaConf.to_yaml(cfg))
    AtomicCheckpoint, WallClockLimit, LearningCurve, BestCheckpoint, LossProgressBar = _callbacks()
    cbs = [AtomicCheckpoint(outdir / CHECKPOINT, cfg.trainer.checkpoint_every_n_steps), LearningCurve(outdir / "learning_curve.csv"),
           BestCheckpoint(outdir / BEST),
           pl.callbacks.LearningRateMonitor(logging_interval="step")]
    limit = parse_duration(cfg.trainer.max_time)
    if limit is not None:
        cbs.append(WallClockLimit(limit.total_seconds()))
    show = cfg.trainer.progress if progress is None else progress
    if show:
        cbs.append(LossProgressBar(1 if sys.stderr.isatty() else 50, cfg.trainer.log_every_n_steps))
    cbs += list(callbacks)
    loggers = [CSVLogger(str(outdir / "logs"), name="csv"), TensorBoardLogger(str(outdir / "logs"), name="tb")]
    devices = cfg.trainer.devices
    trainer = pl.Trainer(
        max_steps=cfg.trainer.max_steps, max_epochs=-1, accelerator=accel, devices=devices,
        strategy="ddp" if isinstance(devices, int) and devices > 1 else "auto",
        precision=cfg.trainer.precision, val_check_interval=cfg.trainer.val_check_interval,
        check_val_every_n_epoch=None, log_every_n_steps=cfg.trainer.log_every_n_steps, logger=loggers,
        callbacks=cbs, enable_checkpointing=False, enable_progress_bar=bool(show), enable_model_summary=False,
        num_sanity_val_steps=0, default_root_dir=str(outdir), use_distributed_sampler=True,
        inference_mode=False)  # validation under no_grad: no inference tensors cached for the training steps
    trainer.fit(module, datamodule=data, ckpt_path=str(resume) if resume is not None else None)
    return trainer, module


def _app(cfg) -> None:
    from hydra.core.hydra_config import HydraConfig

    from ..cli import report

    if cfg.output.dir is None:
        cfg.output.dir = HydraConfig.get().runtime.output_dir
    try:
        trainer, _ = fit(cfg)
    except KeyboardInterrupt:
        print(f"torchsph.surrogate.train: interrupted; resume with ckpt_path={Path(cfg.output.dir) / CHECKPOINT}",
              file=sys.stderr)
        sys.exit(130)
    except Exception as err:
        if cfg.traceback:
            raise
        sys.exit(report(err))
    best = Path(cfg.output.dir) / BEST
    print(f"torchsph.surrogate.train: {trainer.global_step} steps -> {Path(cfg.output.dir) / CHECKPOINT}"
          + (f" (best on validation: {best})" if best.exists() else ""))


def main(config_name: str = "train", app=_app) -> None:
    from ..cli import run_hydra_app
    from ..config import conf_dir

    run_hydra_app(app, str(conf_dir() / "surrogate"), config_name, prepare=register)


if __name__ == "__main__":
    main()
