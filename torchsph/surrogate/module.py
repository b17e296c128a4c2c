"""Training the GNS with Lightning: the ``LightningModule`` (model, noise, pushforward, loss,
optimiser) apart from the data (torchsph.surrogate.data) and the rollouts / metrics.

One training step (batch of windows (B, N, I + 1 + E, dim) drawn for optimiser step s):
  1. random-walk noise (features.random_walk_noise, std ``noise_std``) on every non-kinematic
     particle, from a generator seeded by (seed, s);
  2. pushforward (Brandstetter et al. 2022, LagrangeBench's schedule): u unrolls drawn with the
     relative probabilities ``pushforward_probs`` among the ``pushforward_unrolls`` whose start step
     ``pushforward_steps`` is below s; the model is run u times without gradient. As LagrangeBench
     (``train/trainer.py``, ``push_forward_build`` in ``train/strats.py``), by default
     (``pushforward_start="clean"``, ``pushforward_kinematic="model"``) the first unroll predicts
     from the noisy inputs and integrates onto the clean positions, later unrolls predict from
     their own positions, and every particle, walls included, is integrated with the model's
     output; ``"noisy"`` starts from the noisy positions, ``"truth"`` keeps kinematic particles on
     the window's frames;
  3. loss = sum over non-kinematic particles of |a_hat_pred - a_hat_target|^2 (summed over axes) /
     their number, a_hat_target the normalised acceleration of frames I - 2 + u .. I + u of the
     noisy window (its last input velocity carries the noise, its later frames the same offset, so
     the target corrects the perturbation).
Optimiser: AdamW (weight decay 1e-8), lr = max(lr_final, lr x rate^(s / decay_steps)) per step.
A graph that overflows grows and the step is redone: never a truncated neighbour list. Under
Lightning the overflow flag (a device tensor) is read once per step, after the backward is
queued and before the optimiser step (``optimizer_step``), so the host does not wait for the
forward before it launches the backward; the loss is logged as a detached device tensor, which
Lightning converts only every ``log_every_n_steps``: no other host synchronisation in a step.

With ``train.cuda_graph`` the whole step (2-3, backward and the AdamW step) is replayed from CUDA
graphs inside ``training_step`` (torchsph.surrogate.capture.GraphedTrainStep: the same operations,
noise drawn as here; on an overflow the step is undone and redone), and Lightning's backward,
zero-grad and optimiser calls do nothing. AdamW is fused on CUDA (``optim.fused``).

Stages carry ``torch.profiler.record_function`` labels (``surrogate/...``: noise, pushforward,
forward, loss, backward, overflow_check, optimizer here, graph in torchsph.surrogate.graph,
data_handoff in the data module; ``profiling.stage_labels`` adds encoder, processor and decoder inside
the GNS); outside a profiler they cost nothing (torchsph.surrogate.profiling).
"""
from __future__ import annotations

from dataclasses import asdict, is_dataclass
from typing import Optional

import lightning.pytorch as pl
import numpy as np
import torch

from ..config import ConfigError
from .config import TrainConfig
from .data import kinematic_mask, load_info
from .features import (Normalization, domain_of, integrate, num_node_features, random_walk_noise,
                       target_acceleration)
from .graph import RadiusGraph, default_backend
from .metrics import mse_per_step
from .model import GNS, GNSConfig
from .profiling import stage
from .simulator import RolloutDiverged, Simulator, rollout


def _plain(x):
    if is_dataclass(x):
        return asdict(x)
    try:
        from omegaconf import OmegaConf

        if OmegaConf.is_config(x):
            return OmegaConf.to_container(x, resolve=True)
    except ImportError:  # pragma: no cover
        pass
    return dict(x)


# LagrangeBench's DAM 2D trains with noise_std = 1e-3 (configs/dam_2d/gns.yaml) on accelerations of
# std about 2.7e-3 per frame^2 (frames 0.03 s apart); the same ratio sets our default noise.
NOISE_TO_ACC_STD = 0.37


def default_noise_std(metadata: dict) -> float:
    """The random-walk noise std that fits a dataset: ``NOISE_TO_ACC_STD`` x its acceleration std
    (the mean over axes of metadata ``acc_std``, displacement per frame^2), the ratio of
    LagrangeBench's DAM 2D noise to its acceleration std."""
    acc_std = [float(a) for a in metadata["acc_std"]]
    return NOISE_TO_ACC_STD * float(np.mean(acc_std))


def adamw(params, optim: dict, device, capturable: bool = False) -> torch.optim.AdamW:
    """AdamW with the ``optim`` config's lr and weight decay. ``optim["fused"]``: "auto" (default)
    takes the fused kernel (one launch for every parameter) on CUDA and torch's default elsewhere
    (for-each on CUDA, a loop on the CPU), "true" / "false" force it on / off. ``capturable``
    keeps the step count and the update on the device, as a CUDA graph needs."""
    choice = str(optim.get("fused", "auto")).lower()
    if choice not in ("auto", "true", "false"):
        raise ConfigError(f"optim.fused={optim.get('fused')!r}; choose auto, true or false")
    fused = torch.device(device).type == "cuda" if choice == "auto" else choice == "true"
    kw = {"fused": True} if fused else {}
    if capturable:
        kw["capturable"] = True
    return torch.optim.AdamW(params, lr=float(optim["lr"]), weight_decay=float(optim["weight_decay"]), **kw)


class GNSModule(pl.LightningModule):
    """GNS + training recipe for one dataset. Hyper-parameters (saved in every checkpoint):
    model, train, optim, eval, graph (dicts of the config groups), dataset (folder), fingerprint
    (of its metadata: a checkpoint only rolls out on the dataset it was trained for), compile."""

    def __init__(self, model: dict, train: dict, optim: dict, eval: dict, graph: dict, dataset: str,
                 fingerprint: Optional[str] = None, compile: bool = False):
        super().__init__()
        model, train, optim, eval, graph = map(_plain, (model, train, optim, eval, graph))
        self.info = load_info(dataset)
        fingerprint = fingerprint or self.info.fingerprint()
        self.save_hyperparameters({"model": model, "train": train, "optim": optim, "eval": eval, "graph": graph,
                                   "dataset": str(dataset), "fingerprint": fingerprint,
                                   "compile": compile if isinstance(compile, str) else bool(compile)})
        self.model_cfg = GNSConfig(**model)
        self.I = self.model_cfg.input_seq_length
        noise = train.get("noise_std")
        self.noise_std = float(default_noise_std(self.info.metadata) if noise is None else noise)
        self.domain = domain_of(self.info)
        self.norm_cpu = Normalization.from_metadata(self.info.metadata, self.noise_std)
        dim = self.info.dim
        self.model = GNS(num_node_features(self.info, self.I), dim + 1, dim, self.model_cfg)
        self._sim: Optional[Simulator] = None
        self._val: list[torch.Tensor] = []
        self._overflow: Optional[torch.Tensor] = None  # the last training step's graph overflow flag
        self.cuda_graph = bool(train.get("cuda_graph", False))  # recorded steps (torchsph.surrogate.capture)
        self.graph_scope = str(train.get("cuda_graph_scope", TrainConfig.cuda_graph_scope))
        self._graph_step = None  # the GraphedTrainStep, made at the first training step

    # -- the learned step, on the module's device ----------------------------------------------
    def simulator(self, device) -> Simulator:
        device = torch.device(device)
        if self._sim is None or self._sim.norm.acc_std.device != device:
            g = self.hparams.graph
            backend = default_backend(device) if g.get("backend", "auto") == "auto" else g["backend"]
            graph = RadiusGraph(self.domain, self.info.radius, backend, float(g.get("safety", 2.0)),
                                g.get("layout", "dense"), float(g.get("edge_safety", 1.25)))
            fn = self.model
            mode = self.hparams.compile
            if mode:  # True, or a torch.compile mode (trainer.compile)
                fn = torch.compile(self.model, dynamic=False, **({"mode": mode} if isinstance(mode, str) else {}))
            self._sim = Simulator(fn, self.info, self.norm_cpu.to(device), graph, self.domain, self.I)
        return self._sim

    # -- training ---------------------------------------------------------------------------
    def unrolls_at(self, step: int) -> int:
        t = self.hparams.train
        steps = t["pushforward_steps"]
        k = max(1, sum(step > s for s in steps))
        p = np.asarray(t["pushforward_probs"][:k], dtype=np.float64)
        rng = np.random.default_rng([int(t.get("seed", 0)), int(step), 7])
        return int(t["pushforward_unrolls"][int(rng.choice(k, p=p / p.sum()))])

    def _generator(self, device, step: int) -> torch.Generator:
        g = torch.Generator(device=device)
        g.manual_seed(int(self.hparams.train.get("seed", 0)) * 1_000_003 + int(step) + 1)
        return g

    def unrolls(self, step: int, window_length: int) -> int:
        """The pushforward unrolls of optimiser step ``step`` on windows of ``window_length`` frames."""
        return min(self.unrolls_at(step), window_length - self.I - 1)

    def noisy_windows(self, pos: torch.Tensor, ptype: torch.Tensor, step: int) -> torch.Tensor:
        """The windows (B, N, L, dim) with step ``step``'s random-walk noise (module docstring, 1),
        wrapped into the box."""
        B, N, L, dim = pos.shape
        with stage("noise"):
            noise = random_walk_noise(pos.reshape(B * N, L, dim), ptype.reshape(-1), self.I, self.noise_std,
                                      self._generator(pos.device, step)).reshape(B, N, L, dim)
            return self.domain.wrap((pos + noise).reshape(-1, dim)).reshape(B, N, L, dim)

    def loss_on_windows(self, pos: torch.Tensor, noisy: torch.Tensor, ptype: torch.Tensor,
                        u: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Pushforward (``u`` unrolls), forward and loss (module docstring, 2-3) on clean and noisy
        windows (B, N, L, dim): the loss and the graphs' overflow flag, with no host synchronisation
        and no randomness (what a CUDA graph of the step records; torchsph.surrogate.capture)."""
        B, N, L, dim = pos.shape
        sim = self.simulator(pos.device)
        t = self.hparams.train
        clean_start = t.get("pushforward_start", "clean") == "clean"
        walls_truth = t.get("pushforward_kinematic", "model") == "truth"
        kin = kinematic_mask(ptype)[..., None]
        cur = noisy[:, :, :self.I]  # the model's input
        base = pos[:, :, :self.I] if clean_start else cur  # the positions its output is integrated onto
        overflow = torch.zeros((), dtype=torch.bool, device=pos.device)
        with torch.no_grad(), stage("pushforward"):
            for k in range(u):
                a, gk = sim.accelerations(cur, ptype)
                overflow = overflow | gk.overflow
                nxt = integrate(a, base.reshape(B * N, self.I, dim), sim.norm, self.domain).reshape(B, N, dim)
                if walls_truth:
                    nxt = torch.where(kin, noisy[:, :, self.I + k], nxt)
                base = torch.cat([base[:, :, 1:], nxt[:, :, None]], 2)
                cur = base
        with stage("forward"):
            acc, g = sim.accelerations(cur, ptype)
        with stage("loss"):
            three = noisy[:, :, self.I - 2 + u:self.I + 1 + u].reshape(B * N, 3, dim)
            target = target_acceleration(three, sim.norm, self.domain)
            live = (~kinematic_mask(ptype)).reshape(-1).to(acc.dtype)
            loss = (((acc - target) ** 2).sum(-1) * live).sum() / live.sum().clamp(min=1.0)
        return loss, overflow | g.overflow

    def loss_and_overflow(self, batch: dict, step: int) -> tuple[torch.Tensor, torch.Tensor]:
        """The loss of one batch at optimiser step ``step`` (see the module docstring) and the
        graphs' overflow flag (a bool device tensor), without synchronising with the host."""
        pos = batch["position"].float()
        ptype = batch["particle_type"].long()
        u = self.unrolls(step, pos.shape[2])
        return self.loss_on_windows(pos, self.noisy_windows(pos, ptype, step), ptype, u)

    def grow_graph(self) -> None:
        """Double the graph's capacities (after an overflow); the step is then redone."""
        if self._sim is not None:
            self._sim.graph.enlarge(2)

    def training_loss(self, batch: dict, step: int) -> torch.Tensor:
        """The loss of one batch at optimiser step ``step``, its graph grown and the loss redone
        until nothing overflows (one host sync per attempt)."""
        for _attempt in range(5):
            loss, overflow = self.loss_and_overflow(batch, step)
            with stage("overflow_check"):
                if not bool(overflow):
                    return loss
            self.grow_graph()
        raise RuntimeError("the radius graph still overflows after 4 enlargements")

    def training_step(self, batch, batch_idx):
        step = int(batch["step"]) if "step" in batch else int(self.global_step)
        if self.cuda_graph:  # the whole step, optimiser included, replayed; the hooks below then do nothing
            if self._graph_step is None:
                from .capture import GraphedTrainStep

                self._graph_step = GraphedTrainStep(self, self.optimizers(use_pl_optimizer=False), scope=self.graph_scope)
            loss = self._graph_step(batch, step)
            self.log("train/loss", loss, on_step=True, batch_size=batch["position"].shape[0])
            return loss
        loss, self._overflow = self.loss_and_overflow(batch, step)
        # a detached device tensor: Lightning reads it only when it writes the logs (no .item() per step)
        self.log("train/loss", loss.detach(), on_step=True, batch_size=batch["position"].shape[0])
        return loss

    def on_train_start(self):
        self._graph_step = None  # recorded anew on the (restored) parameters and optimiser state

    def backward(self, loss, *args, **kwargs):
        if self.cuda_graph:  # done inside the recorded step
            return
        with stage("backward"):
            super().backward(loss, *args, **kwargs)

    def optimizer_step(self, epoch, batch_idx, optimizer, optimizer_closure=None):
        """Lightning's step, with the overflow flag read after the backward is queued: on an
        overflow the graph grows and the closure (training step, zero_grad, backward) runs again
        on the same batch and step before the optimiser steps."""
        if optimizer_closure is None:  # pragma: no cover (automatic optimisation always passes one)
            return optimizer.step()
        if self.cuda_graph:  # training_step has stepped the optimiser inside the recorded step
            optimizer_closure()
            return None

        def checked():
            for _attempt in range(5):
                out = optimizer_closure()
                flag = getattr(self, "_overflow", None)
                with stage("overflow_check"):
                    if flag is None or not bool(flag):
                        return out
                self.grow_graph()
            raise RuntimeError("the radius graph still overflows after 4 enlargements")

        with stage("optimizer"):
            optimizer.step(closure=checked)

    def optimizer_zero_grad(self, epoch, batch_idx, optimizer):
        if not self.cuda_graph:  # a recorded step keeps its gradient buffers
            optimizer.zero_grad(set_to_none=True)

    def configure_optimizers(self):
        o = self.hparams.optim
        device = next(self.model.parameters()).device
        opt = adamw(self.model.parameters(), o, device,
                    capturable=self.cuda_graph and self.graph_scope == "step" and device.type == "cuda")
        lr0, floor = float(o["lr"]), float(o["lr_final"])
        rate, every = float(o["lr_decay_rate"]), float(o["lr_decay_steps"])
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: max(floor / lr0, rate ** (s / every)))
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step", "frequency": 1}}

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        """Learning rates as floats in the checkpoint (a recorded step keeps them as device tensors),
        so that any optimiser implementation resumes from it."""
        for state in checkpoint.get("optimizer_states", []):
            for group in state.get("param_groups", []):
                for key in ("lr", "initial_lr"):
                    if torch.is_tensor(group.get(key)):
                        group[key] = float(group[key])
        for state in checkpoint.get("lr_schedulers", []):
            for key in ("base_lrs", "_last_lr"):
                if isinstance(state.get(key), list):
                    state[key] = [float(v) if torch.is_tensor(v) else v for v in state[key]]

    # -- validation rollouts -------------------------------------------------------------------
    def validation_step(self, batch, batch_idx):
        steps = int(self.hparams.eval["rollout_steps"])
        pos = batch["position"].float()
        ptype = batch["particle_type"].long()
        try:
            pred = rollout(self.simulator(pos.device), pos, ptype, steps)
        except RolloutDiverged:  # an early model can fling particles away: that window's error is infinite
            self._val.append(torch.full((steps,), float("inf"), device=pos.device))
            return
        true = pos[:, :, self.I:self.I + steps].permute(0, 2, 1, 3)
        self._val.append(mse_per_step(pred, true, self.domain).mean(0))

    def on_validation_epoch_end(self):
        if not self._val:
            return
        per = torch.stack(self._val).mean(0).float()
        self._val.clear()
        n = per.shape[0]
        for k in (5, 20):  # MSE-k only where the rollouts reach step k
            if n >= k:
                self.log(f"val/mse{k}", per[:k].mean(), sync_dist=True)
        self.log("val/mse_rollout", per.mean(), sync_dist=True)



__all__ = ["GNSModule", "adamw", "default_noise_std", "NOISE_TO_ACC_STD"]
