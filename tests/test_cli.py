"""Bad input on the command line: one line on stderr, a non-zero exit, never a traceback.

Most cases call ``torchsph.__main__.main`` in this process (the Hydra app exactly as
``python -m torchsph`` runs it, minus the interpreter start-up); a few run a real subprocess.
"""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from support import run_cli

ROOT = Path(__file__).resolve().parent.parent
SMALL = ["scene.H_over_dx=6", "scene.t_end=0.005", "output.progress=false", "output.plots=false"]


def cli(args, monkeypatch, capsys, tmp_path):
    """Run the app in-process; (exit status, stderr)."""
    code, _, err = run_cli(args, monkeypatch, capsys, tmp_path)
    return code, err


def assert_one_line(code, err, expect_code=2, contains=()):
    assert code == expect_code, (code, err)
    assert "Traceback" not in err, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith("torchsph: ")
    for c in contains:
        assert c in lines[0], (c, lines[0])
    return lines[0]


@pytest.fixture(scope="module")
def bad_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("bad")
    (d / "foreign.pt").write_text("not a checkpoint\n")
    import torch

    torch.save({"weights": torch.zeros(3)}, d / "other_torch.pt")  # a torch file, not ours
    # a truncated torchsph checkpoint: a real one cut in half
    from torchsph import checkpoint as ckpt
    from torchsph.app import build_scene, compose
    from torchsph.runner import Runner
    from torchsph.solver import Solver

    cfg = compose(SMALL)
    solver = Solver(build_scene(cfg), cfg.solver)
    runner = Runner(solver).start()
    good = ckpt.save(d / "good.pt", runner, cfg, 1, 0.0, 0)
    data = good.read_bytes()
    (d / "truncated.pt").write_bytes(data[: len(data) // 2])
    (d / "a_file").write_text("")
    return d


BAD = [
    (["scene=foo"], ["Could not find 'scene/foo'", "dam_break"]),
    (["solver.kernel=gauss"], ["unknown kernel 'gauss'"]),
    (["solver.integrator=rk45"], ["unknown integrator 'rk45'"]),
    (["scene.H_over_dx=0"], ["H_over_dx", "positive"]),
    (["scene.H_over_dx=-2"], ["H_over_dx", "positive"]),
    (["scene.H_over_dx=1e9"], ["absurdly fine"]),
    (["scene.H_over_dx=abc"], ["scene.H_over_dx=abc"]),
    (["scene.column_length=0.05"], ["no particles"]),
    (["scene.column_length=6"], ["overlap"]),
    (["scene.t_end=0"], ["t_end must be positive"]),
    (["scene.t_end=-1"], ["t_end must be positive"]),
    (["solver.dt=0.1"], ["stability limit"]),
    (["device=cuda"], ["no CUDA GPU"]),
    (["dtype=float16"], ["unknown dtype"]),
    (["scene.foo=1"], ["scene.foo"]),
    (["scene.c0=???"], ["Missing mandatory value: scene.c0"]),
    (["run.checkpoint_every=-1"], ["checkpoint_every"]),
    (["run.resume={d}/missing.pt"], ["does not exist"]),
    (["run.resume={d}/truncated.pt"], ["not a readable torchsph checkpoint"]),
    (["run.resume={d}/foreign.pt"], ["not a readable torchsph checkpoint"]),
    (["run.resume={d}/other_torch.pt"], ["not a torchsph checkpoint"]),
    (["run.resume=true"], ["no checkpoint.pt"]),
    (["run.resume={d}/good.pt", "scene.H_over_dx=9"], ["another config", "scene.H_over_dx: 6.0 -> 9.0"]),
    (["output.dir={d}/a_file"], ["cannot be written"]),
    (["output.dir=/proc/torchsph_no"], ["cannot be written"]),
]


@pytest.mark.parametrize("args,contains", BAD, ids=[" ".join(a) for a, _ in BAD])
def test_bad_input_one_line(args, contains, bad_files, tmp_path, monkeypatch, capsys):
    args = [a.format(d=bad_files) for a in args]
    if not any(a.startswith("output.dir=") for a in args):
        args.append(f"output.dir={tmp_path / 'out'}")
    code, err = cli(SMALL + args, monkeypatch, capsys, tmp_path)
    assert_one_line(code, err, 2, contains)
    # validated before any output is written
    assert not (tmp_path / "out" / "trajectory.h5").exists()


def test_traceback_flag_shows_trace(tmp_path, monkeypatch, capsys):
    with pytest.raises(Exception):
        cli(SMALL + ["solver.kernel=gauss", "run.traceback=true", f"output.dir={tmp_path}"], monkeypatch, capsys,
            tmp_path)


def test_blowup_exit_3_one_line(tmp_path, monkeypatch, capsys):
    code, err = cli(SMALL + ["scene.t_end=0.02", "scene.frame_dt=0.005", "run.density_bounds=[0.9999,1.5]", "scene.tension=true",
                             f"output.dir={tmp_path / 'out'}"], monkeypatch, capsys, tmp_path)
    line = assert_one_line(code, err, 3, ["blow-up: density out of bounds at step", "particles affected",
                                          "last_good.pt"])
    assert " t=" in line and (tmp_path / "out" / "last_good.pt").exists()


@pytest.mark.parametrize("args,contains", [
    (["scene=foo"], ["Could not find 'scene/foo'"]),
    (["scene.H_over_dx=abc"], ["could not be converted"]),
    (["run.resume=/nonexistent/ck.pt"], ["does not exist"]),
])
def test_subprocess_one_line(args, contains, tmp_path):
    """The real ``python -m torchsph``: Hydra's own multi-line reports are one line too."""
    env = {k: v for k, v in os.environ.items() if k != "HYDRA_FULL_ERROR"}
    p = subprocess.run([sys.executable, "-m", "torchsph", *SMALL, *args, f"output.dir={tmp_path / 'out'}"],
                       cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    assert_one_line(p.returncode, p.stderr, 2, contains)
