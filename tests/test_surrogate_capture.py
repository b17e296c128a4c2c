"""The recorded training step (train.cuda_graph, torchsph.surrogate.capture) on a CPU: its static
buffers, snapshot, rollback and Lightning hooks run with ``direct_replay`` (the body called at each
replay, nothing recorded) and give the eager step's losses and weights; on a CPU the option itself
is a one-line error; the AdamW options leave the CPU step as it was."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from test_surrogate import _cfg, _Losses, make_dataset
from torchsph.config import ConfigError

ROOT = Path(__file__).resolve().parent.parent
MODEL = {"name": "gns", "num_mp_steps": 2, "latent_size": 16, "num_mlp_layers": 2, "embedding_size": 16,
         "input_seq_length": 6, "aggregate": "delta"}
OPTIM = {"lr": 1e-3, "lr_final": 1e-6, "lr_decay_rate": 0.1, "lr_decay_steps": 1e5, "weight_decay": 1e-8}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return make_dataset(tmp_path_factory.mktemp("capture"), T=30, splits=(2, 1, 1))


def _module(dataset, unrolls=1, **train):
    from torchsph.surrogate.module import GNSModule

    torch.manual_seed(0)
    t = {"noise_std": None, "pushforward_steps": [-1, 0], "pushforward_unrolls": [0, unrolls],
         "pushforward_probs": [1.0, 1.0], "seed": 3, **train}
    return GNSModule(MODEL, t, OPTIM, {"rollout_steps": 5}, {"backend": "torch", "safety": 2.0}, str(dataset))


def _batches(dataset, n=4, unrolls=1, batch=2):
    from torchsph.surrogate.data import StepBatches, WindowDataset

    it = iter(StepBatches(WindowDataset(dataset, "train", 6, unrolls), batch, seed=1))
    return [next(it) for _ in range(n)]


def _eager_run(module, opt, batches, steps):
    losses = []
    for i in range(steps):
        loss = module.training_loss(batches[i % len(batches)], i)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    return losses


@pytest.mark.parametrize("scope", ["backward", "step"])
def test_recorded_step_replayed_directly_equals_the_eager_step(dataset, scope):
    """6 steps with unrolls 0 and 1 (two recorded bodies), through GraphedTrainStep's static
    buffers (direct replay) and through the eager step: the same losses and weights, with AdamW
    after the replay (scope backward) or inside it (scope step)."""
    from torchsph.surrogate.capture import GraphedTrainStep, direct_replay
    from torchsph.surrogate.module import adamw

    batches = _batches(dataset)
    ref = _module(dataset)
    ref_losses = _eager_run(ref, adamw(ref.model.parameters(), OPTIM, "cpu"), batches, 6)
    mod = _module(dataset)
    step = GraphedTrainStep(mod, adamw(mod.model.parameters(), OPTIM, "cpu"), capture=direct_replay, scope=scope)
    losses = [float(step(batches[i % len(batches)], i)) for i in range(6)]
    drawn = [mod.unrolls(i, batches[0]["position"].shape[2]) for i in range(6)]
    assert sorted(set(drawn)) == [0, 1]
    if scope == "step":  # the first step eagerly (Adam makes its state)
        assert step.eager_steps == 1 and step.captures == len(set(drawn[1:]))
    else:
        assert step.eager_steps == 0 and step.captures == len(set(drawn))
    assert losses == pytest.approx(ref_losses, rel=1e-6, abs=0)
    for a, b in zip(ref.model.parameters(), mod.model.parameters()):
        torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize("scope", ["backward", "step"])
def test_an_overflow_in_a_recorded_step_is_undone_and_redone(dataset, scope):
    """The graph's capacity is cut to 2 neighbours after the first step: the replay overflows, the
    snapshot is copied back (parameters and Adam state as before), the graph grows, the body is
    recorded anew and replayed, and the losses and weights equal those of steps that never
    overflowed."""
    from torchsph.surrogate.capture import GraphedTrainStep, direct_replay
    from torchsph.surrogate.module import adamw

    batches = _batches(dataset, unrolls=0)
    ref = _module(dataset, unrolls=0)
    ref_losses = _eager_run(ref, adamw(ref.model.parameters(), OPTIM, "cpu"), batches, 3)
    mod = _module(dataset, unrolls=0)
    opt = adamw(mod.model.parameters(), OPTIM, "cpu")
    step = GraphedTrainStep(mod, opt, capture=direct_replay, scope=scope)
    losses = [float(step(batches[0], 0))]
    graph = mod.simulator("cpu").graph
    graph._nbrs = {k: replace(n, max_neighbors=2) for k, n in graph._nbrs.items()}
    losses += [float(step(batches[i], i)) for i in (1, 2)]
    assert all(n.max_neighbors > 2 for n in graph._nbrs.values())  # it grew
    assert step.captures >= 2  # recorded again at the grown capacity
    assert losses == pytest.approx(ref_losses, rel=1e-6, abs=0)
    for a, b in zip(ref.model.parameters(), mod.model.parameters()):
        torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-9)
    assert all(float(opt.state[p]["step"]) == 3 for p in mod.model.parameters())  # the undone step did not count


@pytest.mark.parametrize("scope", ["backward", "step"])
def test_lightning_with_recorded_steps_trains_the_eager_losses(dataset, tmp_path, scope):
    """train.cuda_graph=true under Lightning (manual step inside training_step, backward, zero_grad
    and optimiser hooks skipped, scheduler and step count as usual), direct replay: the same losses,
    step count and weights as the eager run, and a checkpoint that resumes either way."""
    from torchsph.surrogate.capture import direct_replay, set_capture
    from torchsph.surrogate.train import fit

    over = ("trainer.max_steps=5", "trainer.val_check_interval=1000", "trainer.checkpoint_every_n_steps=1000",
            "train.pushforward_steps=[-1,1]", "train.pushforward_unrolls=[0,1]", "train.pushforward_probs=[1,1]")
    ref, rec = _Losses(), _Losses()
    tr_ref, m_ref = fit(_cfg(dataset, tmp_path / "ref", *over), callbacks=[ref])
    more = tuple(o.replace("max_steps=5", "max_steps=6") for o in over)
    prev = set_capture(direct_replay)
    try:
        tr, m = fit(_cfg(dataset, tmp_path / "graph", *over, "train.cuda_graph=true", f"train.cuda_graph_scope={scope}"),
                    callbacks=[rec])
        assert m._graph_step is not None and m._graph_step.captures >= 1
        assert m._graph_step.eager_steps == (1 if scope == "step" else 0)
        assert tr.global_step == tr_ref.global_step == 5
        assert sorted(rec.losses) == sorted(ref.losses) == [0, 1, 2, 3, 4]
        for s in ref.losses:
            assert rec.losses[s] == pytest.approx(ref.losses[s], rel=1e-6, abs=0)
        for a, b in zip(m_ref.model.parameters(), m.model.parameters()):
            torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-9)
        # resume the recorded run from its checkpoint, and the eager run from it too
        tr2, _ = fit(_cfg(dataset, tmp_path / "graph", *more, "train.cuda_graph=true", f"train.cuda_graph_scope={scope}",
                          "ckpt_path=auto"))
        assert tr2.global_step == 6
    finally:
        set_capture(prev)
    tr3, _ = fit(_cfg(dataset, tmp_path / "graph", *more, "ckpt_path=auto"))
    assert tr3.global_step == 6


def test_cuda_graph_on_a_cpu_is_a_one_line_config_error(dataset, tmp_path):
    from torchsph.surrogate.capture import GraphedTrainStep
    from torchsph.surrogate.module import adamw
    from torchsph.surrogate.train import fit

    with pytest.raises(ConfigError, match="^train.cuda_graph needs a CUDA device$"):
        fit(_cfg(dataset, tmp_path / "cpu", "trainer.max_steps=2", "train.cuda_graph=true"))
    assert not (tmp_path / "cpu" / "last.ckpt").exists()
    mod = _module(dataset)
    with pytest.raises(ConfigError, match="^train.cuda_graph needs a CUDA device$"):
        GraphedTrainStep(mod, adamw(mod.model.parameters(), OPTIM, "cpu"))
    with pytest.raises(ConfigError, match="trainer.precision=32-true"):
        fit(_cfg(dataset, tmp_path / "bf", "train.cuda_graph=true", "trainer.precision=bf16-mixed"))
    with pytest.raises(ConfigError, match="optim.fused"):
        fit(_cfg(dataset, tmp_path / "fu", "optim.fused=maybe"))


def test_adamw_options_and_checkpoint_learning_rates(dataset):
    """optim.fused=auto keeps torch's default AdamW on a CPU (the eager step as before: identical
    weights), true takes the fused kernel; a recorded step's device-tensor learning rates are
    written to checkpoints as floats."""
    from torchsph.surrogate.module import adamw

    batches = _batches(dataset, unrolls=0)
    old = _module(dataset, unrolls=0)
    _eager_run(old, torch.optim.AdamW(old.model.parameters(), lr=OPTIM["lr"], weight_decay=OPTIM["weight_decay"]),
               batches, 3)
    new = _module(dataset, unrolls=0)
    opt = adamw(new.model.parameters(), OPTIM, "cpu")
    assert not opt.param_groups[0].get("fused") and not opt.param_groups[0]["capturable"]
    _eager_run(new, opt, batches, 3)
    for a, b in zip(old.model.parameters(), new.model.parameters()):
        assert torch.equal(a, b)
    assert adamw(new.model.parameters(), {**OPTIM, "fused": "true"}, "cpu").param_groups[0]["fused"]
    with pytest.raises(ConfigError, match="optim.fused"):
        adamw(new.model.parameters(), {**OPTIM, "fused": "yes"}, "cpu")
    ck = {"optimizer_states": [{"param_groups": [{"lr": torch.tensor(2e-4), "initial_lr": 5e-4}]}],
          "lr_schedulers": [{"base_lrs": [torch.tensor(5e-4)], "_last_lr": [torch.tensor(2e-4)]}]}
    new.on_save_checkpoint(ck)
    g, sch = ck["optimizer_states"][0]["param_groups"][0], ck["lr_schedulers"][0]
    assert type(g["lr"]) is float and g["lr"] == pytest.approx(2e-4) and g["initial_lr"] == 5e-4
    assert all(type(v) is float for v in sch["base_lrs"] + sch["_last_lr"])


def test_step_time_script_times_every_variant_and_checks_the_recorded_step(dataset, tmp_path):
    out = tmp_path / "st.json"
    p = subprocess.run([sys.executable, str(ROOT / "scripts" / "benchmarks" / "surrogate_step_time.py"), "--dataset",
                        str(dataset), "--device", "cpu", "--steps", "2", "--warmup", "1", "--num-mp-steps", "2",
                        "--latent-size", "16", "--compile", "off", "--precision", "32", "--capture", "direct",
                        "--check", "--check-steps", "4", "--out", str(out)],
                       capture_output=True, text=True, timeout=300, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert p.returncode == 0, p.stderr[-2000:]
    res = json.loads(out.read_text())
    assert [r["variant"] for r in res["rows"]] == ["eager", "graph"]
    assert all("error" not in r and r["step_ms"] > 0 and r["forward_ms"] > 0 for r in res["rows"]), res["rows"]
    assert res["rows"][0]["slots"] > 1 and res["rows"][0]["edges"] > res["rows"][0]["particles"]
    (c,) = res["checks"]
    assert c["variant"] == "check graph" and sorted(set(c["unrolls"])) == [0, 1]
    assert c["loss_max_rel"] <= 1e-6 and c["param_max_rel"] <= 1e-6
    assert res["device"].startswith("cpu") and res["gpu"] is None and "| graph | 32 |" in p.stdout


def test_a_step_that_cannot_be_recorded_is_named_where_it_waits():
    """record_graph(check_sync=True) turns the sync-debug error of an operation that waits for the
    host into a message with the package's innermost frame (the frame finder, on the CPU)."""
    from types import SimpleNamespace

    from torchsph.config import ConfigError, require_positive
    from torchsph.graphs import _where_in_package

    try:
        require_positive(SimpleNamespace(dx=0.0), ["dx"])
    except ConfigError as err:
        where = _where_in_package(err)
    assert where.startswith("config.py:") and where.endswith("in require_positive")
