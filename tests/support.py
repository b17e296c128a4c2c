"""Helpers shared by the tests (not tests themselves)."""
from __future__ import annotations

import os
import sys


def run_cli(args, monkeypatch, capsys, cwd):
    """Run ``python -m torchsph ARGS`` in-process from ``cwd``: (exit status, stdout, stderr)."""
    from torchsph.__main__ import main

    monkeypatch.chdir(cwd)
    monkeypatch.delenv("HYDRA_FULL_ERROR", raising=False)
    monkeypatch.setattr(sys, "argv", ["torchsph", *args])
    code = 0
    try:
        main()
    except SystemExit as e:
        code = e.code if isinstance(e.code, int) else 1
    out = capsys.readouterr()
    os.environ.pop("HYDRA_FULL_ERROR", None)
    return code, out.out, out.err


def replay_graphs_by_direct_calls(monkeypatch) -> None:
    """Run the CUDA-graph path (static buffers, packing, rebuild handling) without capturing
    anything, for the duration of a test: each 'graph' replays by calling its body
    (``torchsph.graphs.direct_replay``), so the path runs on a CPU."""
    from torchsph.graphs import GraphExecutor, direct_replay

    monkeypatch.setattr(GraphExecutor, "capture", staticmethod(direct_replay))
