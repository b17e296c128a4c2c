"""The GNS training step as CUDA graphs (``train.cuda_graph``, ``train.cuda_graph_scope``).

Scope ``backward`` (the default): the graph holds the pushforward, forward, loss and backward
into gradient buffers that live as long as the model; the overflow flag is read after the replay
(the step's one synchronisation), and then the AdamW step runs eagerly (fused on CUDA: a few
launches), or, on an overflow, the graph grows and the step is recorded anew and replayed, with
nothing to undo. No ``capturable`` optimiser is needed. Scope ``step``, described below, also
records the AdamW step.

An eager training step launches some thousand kernels (10 message-passing layers x edge MLP,
aggregation, node MLP and layer norms, forward and backward, and AdamW over ~90 parameter
tensors), each from Python: on a GPU the step waits on the host. ``GraphedTrainStep`` records
the step once per pushforward unroll count u and window shape and then replays it, one launch:

  host     the step's random-walk noise is drawn from its generator (``GNSModule.noisy_windows``,
           the eager path's draw: the same values) and copied, with the clean windows and the
           particle types, into the static input buffers of graph (u, shape)
  graph    1. copy (parameters, Adam moments, step counts) into a snapshot
           2. pushforward (u unrolls), forward, loss (``GNSModule.loss_on_windows``, no host
              synchronisation), backward into the recorded gradient buffers
           3. AdamW (``capturable``: step counts and bias corrections on the device; fused on CUDA
              by default), its learning rate a device tensor that the scheduler fills between steps
           4. loss and graph-overflow flag into static outputs
  host     the overflow flag is read (the one synchronisation of a step, as in the eager step).
           On an overflow the snapshot is copied back (the step is undone: parameters and optimiser
           state exactly as before), the radius graph's capacity doubles, every graph is recorded
           anew at the new shapes, and the step is replayed on the same inputs.

Recording (``cuda_graph_capture``) first runs the body twice on a side stream (lazy initialisation,
compiled kernels, the graph's first allocation) and copies the snapshot taken before back, so that
recording changes nothing; all graphs share one memory pool (nothing a replay writes there is read
after another graph's replay: parameters, optimiser state, snapshot and static buffers live
outside it). An optimiser without state (the first step of a run) takes that step eagerly, since
Adam creates its moments on its first step. The result equals the eager step (the same operations
on the same values; fused and for-each AdamW differ in rounding only): ``surrogate_step_time.py
--check`` measures the difference on a GPU, and ``direct_replay`` (a "graph" whose replay calls the
body; ``set_capture(direct_replay)``) runs the same buffers, snapshot and rollback on a CPU for the tests.

Restrictions (one-line ``ConfigError``s): a CUDA device, fp32 (``trainer.precision=32-true``), one
device, the "cuda" neighbour backend (the capturable one), a constant external force (others are
evaluated on the host).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch

from ..config import ConfigError
from ..graphs import record_graph

SCOPES = ("backward", "step")  # train.cuda_graph_scope: what a recorded graph holds (module docstring)


@dataclass
class StaticStep:
    """The buffers of one recorded step: inputs (pos, noisy (B, N, L, dim) float32, ptype (B, N)
    int64) and outputs (loss () float32, overflow () bool)."""
    pos: torch.Tensor
    noisy: torch.Tensor
    ptype: torch.Tensor
    loss: torch.Tensor
    overflow: torch.Tensor
    graph: object = None


def cuda_graph_capture(step: "GraphedTrainStep", body: Callable[[], None], warmup: int = 2):
    """Record ``body`` as a CUDA graph after ``warmup`` calls on a side stream; the optimiser's
    state and the parameters (scope step) or the gradient buffers (scope backward) are restored to
    their values before the warm-up (torchsph.graphs.record_graph). Scope step: thread_local (a
    data loader's pin-memory thread may allocate page-locked memory meanwhile), its last warm-up
    under the sync check. Scope backward: relaxed, the plain recording."""
    if step.scope == "backward":
        return record_graph(step, body, step.grads(), warmup, capture_error_mode="relaxed")
    return record_graph(step, body, step.state_tensors(), warmup, capture_error_mode="thread_local", check_sync=True)


class DirectReplay:
    """Stands in for a recorded graph: replaying it calls the body (CPU tests, profiling)."""

    def __init__(self, body: Callable[[], None]):
        self.replay = body


def direct_replay(step: "GraphedTrainStep", body: Callable[[], None], warmup: int = 2) -> DirectReplay:
    """A capture that records nothing: each replay runs ``body`` eagerly, on the same buffers."""
    return DirectReplay(body)


_CAPTURE = [cuda_graph_capture]


def set_capture(fn):
    """Set the capture hook of GraphedTrainStep (``cuda_graph_capture``, the default, or
    ``direct_replay``: the whole path but the recording, on any device); returns the previous one."""
    prev = _CAPTURE[0]
    _CAPTURE[0] = fn
    return prev


def records() -> bool:
    """Whether GraphedTrainStep records CUDA graphs (the default hook), so needs a CUDA device."""
    return _CAPTURE[0] is cuda_graph_capture


def check_capturable(module, device) -> None:
    """ConfigError unless the module's training step can be recorded as a CUDA graph on ``device``."""
    if torch.device(device).type != "cuda":
        raise ConfigError("train.cuda_graph needs a CUDA device")
    backend = module.hparams.graph.get("backend", "auto")
    if backend not in ("auto", "cuda"):
        raise ConfigError(f"train.cuda_graph needs graph.backend=auto or cuda (the capturable search), got {backend}")
    force = module.info.force_fn
    if force is not None and getattr(force, "constant", None) is None:
        raise ConfigError("train.cuda_graph needs a constant external force (this dataset's force_fn is "
                          "evaluated on the host every step)")


class GraphedTrainStep:
    """``step(batch, step_index) -> loss`` (a detached copy): one optimiser step of ``module``
    (a GNSModule) with ``optimizer`` (its AdamW), replayed from a recorded graph (module docstring).

    ``capture`` makes the replayable object from the body (``cuda_graph_capture`` on CUDA, which
    needs ``capturable`` AdamW; ``direct_replay`` runs everything but the recording, on any device)."""

    def __init__(self, module, optimizer: torch.optim.Optimizer, capture=None, max_regrows: int = 4,
                 scope: str = "step"):
        if scope not in SCOPES:
            raise ConfigError(f"train.cuda_graph_scope={scope!r}; choose {' or '.join(SCOPES)}")
        self.scope = scope
        device = next(module.model.parameters()).device
        capture = _CAPTURE[0] if capture is None else capture
        if capture is cuda_graph_capture:
            check_capturable(module, device)
        if capture is cuda_graph_capture and scope == "step":
            if not all(g.get("capturable", False) for g in optimizer.param_groups):
                raise ConfigError("train.cuda_graph needs AdamW(capturable=True)")
            for g in optimizer.param_groups:  # a float learning rate would be recorded as a constant
                if not torch.is_tensor(g["lr"]):
                    g["lr"] = torch.tensor(float(g["lr"]), dtype=torch.float32, device=device)
        self.module, self.opt, self.capture = module, optimizer, capture
        self.device = device
        self.max_regrows = int(max_regrows)
        self.pool = None
        self.steps: dict = {}  # (u, shape) -> StaticStep
        self._live: list[torch.Tensor] | None = None
        self._snapshot: list[torch.Tensor] | None = None
        self._ready = False  # the optimiser has its state (then it keeps it)
        self.eager_steps = 0  # steps taken without a graph (the first one of a run)
        self.captures = 0  # graphs recorded (for tests and the benchmark)

    # -- optimiser state and its snapshot -----------------------------------------------------
    def params(self) -> list[torch.Tensor]:
        return [p for g in self.opt.param_groups for p in g["params"]]

    def has_state(self) -> bool:
        if not self._ready:
            self._ready = all(len(self.opt.state.get(p, {})) > 0 for p in self.params())
        return self._ready

    def grads(self) -> list[torch.Tensor]:
        """The gradient buffers (scope backward): allocated once, zeroed and filled by each replay."""
        out = []
        for p in self.params():
            if p.grad is None:
                p.grad = torch.zeros_like(p)
            out.append(p.grad)
        return out

    def state_tensors(self) -> list[torch.Tensor]:
        """Parameters, then every tensor of the optimiser's state (moments, step counts): what a
        step changes."""
        out = list(self.params())
        for p in self.params():
            out += [v for _, v in sorted(self.opt.state[p].items()) if torch.is_tensor(v)]
        return out

    def _buffers(self):
        if self._live is None:
            self._live = self.state_tensors()
            self._snapshot = [t.detach().clone() for t in self._live]
        return self._live, self._snapshot

    def rollback(self) -> None:
        """Parameters and optimiser state as before the last replay."""
        live, snap = self._buffers()
        with torch.no_grad():
            torch._foreach_copy_(live, snap)

    def reset(self) -> None:
        """Forget every recorded graph (after the radius graph grew: new shapes)."""
        self.steps.clear()

    # -- the step -----------------------------------------------------------------------------
    def _body(self, s: StaticStep, u: int) -> Callable[[], None]:
        module, opt = self.module, self.opt
        if self.scope == "backward":
            grads = self.grads()

            def backward_body():
                torch._foreach_zero_(grads)
                loss, overflow = module.loss_on_windows(s.pos, s.noisy, s.ptype, u)
                loss.backward()  # accumulated into the zeroed buffers, in place
                with torch.no_grad():
                    s.loss.copy_(loss.detach())
                    s.overflow.copy_(overflow)
            return backward_body
        live, snap = self._buffers()

        def body():
            with torch.no_grad():
                torch._foreach_copy_(snap, live)
            opt.zero_grad(set_to_none=True)
            loss, overflow = module.loss_on_windows(s.pos, s.noisy, s.ptype, u)
            loss.backward()
            opt.step()
            with torch.no_grad():
                s.loss.copy_(loss.detach())
                s.overflow.copy_(overflow)
        return body

    def _static(self, u: int, pos: torch.Tensor, noisy: torch.Tensor, ptype: torch.Tensor) -> StaticStep:
        key = (u, tuple(pos.shape), tuple(ptype.shape))
        s = self.steps.get(key)
        if s is None:
            dev = self.device
            s = StaticStep(pos.detach().clone(), noisy.detach().clone(), ptype.detach().clone(),
                           torch.zeros((), dtype=torch.float32, device=dev), torch.zeros((), dtype=torch.bool, device=dev))
            s.graph = self.capture(self, self._body(s, u))
            self.captures += 1
            self.steps[key] = s
        return s

    def eager_step(self, batch: dict, step: int) -> torch.Tensor:
        """The module's eager step (loss, backward, overflow check, AdamW), as Lightning runs it."""
        module = self.module
        for _attempt in range(self.max_regrows + 1):
            loss, overflow = module.loss_and_overflow(batch, step)
            self.opt.zero_grad(set_to_none=True)
            loss.backward()
            if not bool(overflow):
                self.opt.step()
                self.eager_steps += 1
                return loss.detach()
            module.grow_graph()
        raise RuntimeError(f"the radius graph still overflows after {self.max_regrows} enlargements")

    def __call__(self, batch: dict, step: int) -> torch.Tensor:
        if self.scope == "step" and not self.has_state():  # Adam makes its moments on its first step: that one runs eagerly
            return self.eager_step(batch, step)
        module = self.module
        pos = batch["position"].to(self.device).float()
        ptype = batch["particle_type"].to(self.device).long()
        u = module.unrolls(step, pos.shape[2])
        noisy = module.noisy_windows(pos, ptype, step)
        for _attempt in range(self.max_regrows + 1):
            fresh = (u, tuple(pos.shape), tuple(ptype.shape)) not in self.steps
            s = self._static(u, pos, noisy, ptype)
            if not fresh:
                s.pos.copy_(pos)
                s.noisy.copy_(noisy)
                s.ptype.copy_(ptype)
            s.graph.replay()
            if not bool(s.overflow):
                if self.scope == "backward":
                    self.opt.step()
                return s.loss.clone()
            if self.scope == "step":
                self.rollback()
            module.grow_graph()
            self.reset()
        raise RuntimeError(f"the radius graph still overflows after {self.max_regrows} enlargements")


def graphed_train_step(module, optimizer: torch.optim.Optimizer, capture=None, scope: str = "step") -> GraphedTrainStep:
    """The recorded training step of ``module`` with ``optimizer`` (see GraphedTrainStep)."""
    return GraphedTrainStep(module, optimizer, capture, scope=scope)


__all__ = ["SCOPES", "GraphedTrainStep", "StaticStep", "graphed_train_step", "cuda_graph_capture", "direct_replay",
           "DirectReplay", "check_capturable", "set_capture", "records"]
