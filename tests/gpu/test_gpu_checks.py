"""GPU correctness checks, run as tests (``python -m pytest -m gpu tests/gpu``, on a machine with a
CUDA device). Each test runs one of the check scripts beside this file at a small size and asserts
that it exits 0 and that the JSON record it writes says every check passed:

- ``gpu_check_fused.py``: the fused interaction kernels against the pair path and against their
  CPU build, on perturbed dam-break, hydrostatic and 3D states (relative difference <= 1e-11 in
  float64, 2e-5 in float32), for 1 and 4 threads per neighbour row;
- ``gpu_check_neighbors.py --quick``: the cuda neighbour backend against the torch backend (same
  order, counts, neighbour sets and overflow flags) on random, clustered and lattice inputs;
- ``gpu_checks.py``: the 2D dam break (H/dx = 20) on the GPU, compiled + CUDA graphs and eager,
  against the same run on the CPU (front and P1 pressure at every frame).

The scripts can also be run by hand with more cases (see their docstrings);
``scripts/benchmarks/run_gpu_suite.sh`` runs them at full size. Without a CUDA device every test here
is skipped with a reason, so the CPU suite collects and skips them.
"""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]

pytestmark = [
    pytest.mark.gpu,
    pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device (torch.cuda.is_available() is false)"),
]


def run_check(script, *args, timeout=1200):
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    p = subprocess.run([sys.executable, str(HERE / script), *args], cwd=ROOT, env=env, capture_output=True,
                       text=True, timeout=timeout)
    assert p.returncode == 0, f"{script} exited {p.returncode}:\n{p.stdout[-3000:]}\n{p.stderr[-3000:]}"
    return p


def test_fused_kernels_match_the_pair_path_and_the_cpu_build(tmp_path):
    run_check("gpu_check_fused.py", "--out", str(tmp_path), "--tpr", "1,4")
    rec = json.loads((tmp_path / "gpu_check_fused.json").read_text())
    assert rec["pass"] and rec["results"]
    assert all(r["pass"] for r in rec["results"])
    assert {r["tpr"] for r in rec["results"]} == {1, 4}


def test_cuda_neighbour_lists_match_the_torch_backend(tmp_path):
    run_check("gpu_check_neighbors.py", "--quick", "--skip-timings", "--out", str(tmp_path))
    rec = json.loads((tmp_path / "neighbors_gpu.json").read_text())
    assert rec["checks"] and rec["check_failures"] == 0 and not rec["errors"]


def test_dam_break_on_the_gpu_matches_the_cpu(tmp_path):
    run_check("gpu_checks.py", "--out", str(tmp_path), "--no-neighbors", "--t-end", "0.3", "--frames", "3",
              "--paths", "graphs,eager", "--dtypes", "float64,float32")
    rec = json.loads((tmp_path / "gpu_checks.json").read_text())
    assert len(rec["checks"]) == 4
    assert all(c["ok"] for c in rec["checks"])
