"""The surrogate apps as outside checks call them: train, roll out, refuse bad input in one line."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import h5py
import pytest

from test_surrogate import make_dataset

ENV = {**os.environ, "OMP_NUM_THREADS": "1"}


def _run(module, *args, timeout=300):
    return subprocess.run([sys.executable, "-m", module, *args], capture_output=True, text=True, timeout=timeout, env=ENV)


@pytest.mark.slow  # two app processes (Lightning, Hydra and torch imports each): ~30 s on a small idle CPU
def test_train_then_rollout_interface(tmp_path):
    data = make_dataset(tmp_path)
    run, roll = tmp_path / "RUN", tmp_path / "ROLL"
    r = _run("torchsph.surrogate.train", f"dataset={data}", "model=gns_10_128", "trainer.max_steps=50",
             f"output.dir={run}", "model.num_mp_steps=2", "model.latent_size=16", "train.num_workers=0",
             "trainer.accelerator=cpu")
    assert r.returncode == 0, r.stderr[-2000:]
    assert (run / "last.ckpt").is_file()
    r = _run("torchsph.surrogate.rollout", f"ckpt={run / 'last.ckpt'}", f"dataset={data}", "split=test",
             "rollout.steps=20", f"output.dir={roll}")
    assert r.returncode == 0, r.stderr[-2000:]
    m = json.loads((roll / "metrics.json").read_text())
    assert {"mse5", "mse20", "mse_rollout", "e_kin_mse", "sinkhorn"} <= set(m)
    assert all(isinstance(m[k], float) and m[k] >= 0 for k in ("mse5", "mse20", "mse_rollout", "e_kin_mse", "sinkhorn"))
    assert m["num_windows"] == 40 // 26 and len(m["mse_per_step"]) == 20
    with h5py.File(roll / "rollout.h5") as f:
        g = f["00000"]
        assert g["position"].shape == g["position_true"].shape == (26, 216, 2)
        assert (g["position"][:6] == g["position_true"][:6]).all()


def test_train_refuses_a_dataset_without_force_py_in_one_line(tmp_path):
    """A dam break (case DAM) without force.py: one line, exit 2 (the other bad datasets raise the
    same ConfigError in-process, tests/test_surrogate.py)."""
    data = make_dataset(tmp_path, T=20, force=None)
    r = _run("torchsph.surrogate.train", f"dataset={data}", "trainer.max_steps=5", f"output.dir={tmp_path / 'RUN'}")
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "force.py" in lines[0], r.stderr
    assert not (tmp_path / "RUN" / "last.ckpt").exists()


@pytest.mark.slow  # three processes (the launcher and two DDP ranks): ~40 s on a small idle CPU
def test_train_on_two_cpu_processes_with_ddp(tmp_path):
    """Lightning DDP over two CPU processes (the gloo backend): both ranks train, one checkpoint
    and one learning curve are written, and the run can be rolled out."""
    data = make_dataset(tmp_path)
    run = tmp_path / "RUN"
    r = _run("torchsph.surrogate.train", f"dataset={data}", "trainer.max_steps=6", f"output.dir={run}",
             "model.num_mp_steps=2", "model.latent_size=16", "train.num_workers=0", "trainer.accelerator=cpu",
             "trainer.devices=2", timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    log = r.stdout + r.stderr
    assert "GLOBAL_RANK: 1" in log or "Initializing distributed: GLOBAL_RANK: 1" in log or "MEMBER: 2/2" in log, log[-3000:]
    assert (run / "last.ckpt").is_file()
    import torch

    ck = torch.load(run / "last.ckpt", map_location="cpu", weights_only=False)
    assert ck["global_step"] == 6
