"""Dataset generation (torchsph.dataset): statistics, batched == solo, resume after a kill, seed
replacement, bad input, the checker. Every run is a tiny dam break (a few hundred particles, a few
frames), on the CPU."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

from torchsph.config import ConfigError
from torchsph.dataset import layout, pipeline, stats
from torchsph.dataset.batch import combine
from torchsph.dataset.check import check_dataset
from torchsph.dataset.check import main as check_main
from torchsph.dataset.generate import make_member, simulate
from torchsph.errors import SimulationError

ROOT = Path(__file__).resolve().parent.parent
# 10 x 5 fluid particles (H/dx = 5), 4 frames 4 ms apart: a few steps per trajectory
TINY = ["dataset=dam_break_2d", "dataset.num_train=3", "dataset.num_valid=1", "dataset.num_test=1",
        "dataset.num_frames=4", "dataset.frame_dt=0.004", "scene.H_over_dx=5", "solver.neighbors=cpp"]


def compose(overrides):
    from hydra import compose as hcompose
    from hydra import initialize_config_dir

    from torchsph.config import conf_dir
    from torchsph.dataset.config import register

    register()
    with initialize_config_dir(config_dir=str(conf_dir()), version_base=None):
        return hcompose(config_name="dataset_app", overrides=list(overrides))


def dataset_folder(out: Path) -> Path:
    found = [p for p in out.iterdir() if p.name[:3] in ("2D_", "3D_")]
    assert len(found) == 1, found
    return found[0]


# -- statistics on hand-made arrays --------------------------------------------------------------
def test_statistics_match_the_definition_on_hand_made_trajectories():
    T = 6
    t = np.arange(T, dtype=np.float64)[:, None, None]
    ptype = np.array([0, 0, 1])
    # fluid: x = x0 + v t + a t^2 / 2 (per frame units); the wall moves wildly and must not count
    v1, a1 = np.array([0.1, -0.2]), np.array([0.01, 0.0])
    v2, a2 = np.array([0.3, 0.0]), np.array([-0.02, 0.04])
    x0 = np.zeros((1, 3, 2))
    pos1 = x0 + t * np.stack([v1, v1 + 0.1, [50.0, 50.0]]) + 0.5 * t**2 * np.stack([a1, a1, [9.0, 9.0]])
    pos2 = x0 + t * np.stack([v2, v2, [-70.0, 3.0]]) + 0.5 * t**2 * np.stack([a2, a2 * 3, [1.0, 1.0]])
    st = stats.statistics([(pos1, ptype), (pos2, ptype)])
    # exact: velocity samples v_t = v + a (t + 1/2), t = 0..T-2; acceleration samples = a
    ts = np.arange(T - 1) + 0.5
    vel = [np.concatenate([v1 + a1 * ts[:, None], v1 + 0.1 + a1 * ts[:, None]]),
           np.concatenate([v2 + a2 * ts[:, None], v2 + 3 * a2 * ts[:, None]])]
    acc = [np.concatenate([np.tile(a1, (T - 2, 1))] * 2), np.concatenate([np.tile(a2, (T - 2, 1)),
                                                                            np.tile(3 * a2, (T - 2, 1))])]
    vm = np.mean([v.mean(0) for v in vel], 0)
    am = np.mean([a.mean(0) for a in acc], 0)
    vs = np.sqrt(np.mean([((v - vm) ** 2).mean(0) for v in vel], 0))
    as_ = np.sqrt(np.mean([((a - am) ** 2).mean(0) for a in acc], 0))
    np.testing.assert_allclose(st["vel_mean"], vm, rtol=1e-12)
    np.testing.assert_allclose(st["acc_mean"], am, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(st["vel_std"], vs, rtol=1e-12)
    np.testing.assert_allclose(st["acc_std"], as_, rtol=1e-12)
    # an axis without acceleration spread: the first trajectory alone has a constant acceleration
    one = stats.statistics([(pos1[:, :1], ptype[:1])])
    assert one["acc_std"] == [1.0, 1.0]  # std < 1e-7 -> 1
    assert stats.compare(st, st) is None
    assert "vel_std" in stats.compare({**st, "vel_std": [2.0, 2.0]}, st)


def test_statistics_use_the_minimum_image_on_periodic_axes():
    # one particle moving +0.1 per frame across the periodic boundary of [0, 1)
    x = (0.95 + 0.1 * np.arange(5)) % 1.0
    pos = np.stack([x, np.full(5, 0.5)], 1)[:, None, :]
    st = stats.statistics([(pos, np.array([0]))], bounds=[[0.0, 1.0], [0.0, 1.0]], periodic=[True, False])
    np.testing.assert_allclose(st["vel_mean"], [0.1, 0.0], atol=1e-12)
    np.testing.assert_allclose(st["acc_mean"], [0.0, 0.0], atol=1e-12)
    no_wrap = stats.statistics([(pos, np.array([0]))])
    assert abs(no_wrap["vel_mean"][0] - 0.1) > 0.1  # without the minimum image the wrap is a jump


# -- the parameters that act on the built state -------------------------------------------------
def test_state_parameters_keep_the_particle_count_and_do_what_they_say():
    cfg = compose(["dataset=dam_break_2d", "scene.H_over_dx=10"])  # reference column 20 x 10
    for aspect in (1.0, 1.7, 3.0):
        m = make_member(cfg, 0, "train", 0, 0, {"column_aspect": aspect, "velocity_noise": 0.3})
        st = m.scene.state
        fluid = st.ptype == 0
        assert int(fluid.sum()) == 200  # the reference column's count, at every aspect
        x, y = st.pos[fluid, 0], st.pos[fluid, 1]
        dx = m.scene.dx
        assert dx == pytest.approx(0.1, rel=1e-12)
        length, height = float(x.max() - x.min()) + dx, float(y.max() - y.min()) + dx
        assert length / height == pytest.approx(aspect, rel=0.25)
        speed = torch.linalg.vector_norm(st.vel[fluid], dim=1)
        assert float(speed.max()) == pytest.approx(0.3, rel=1e-9)  # velocity_noise = its max speed
        assert m.n_written == int(fluid.sum()) + int((m.keep & (st.ptype == 1).numpy()).sum())
    cfg = compose(["dataset=pressure_wave_2d", "scene.dx=0.002"])
    for pulse in (0.0, 5e-6):
        m = make_member(cfg, 0, "train", 0, 0, {"centre_x": 0.012, "centre_y": -0.008, "pulse_length": pulse})
        st = m.scene.state
        if pulse == 0.0:  # the initial energy peaks at the drawn centre, in the file's coordinates
            peak = st.pos[int(torch.argmax(st.e))].numpy() + m.shift
            np.testing.assert_allclose(peak, [0.012, -0.008], atol=0.002)
        else:  # the pulse's source sits at the scene's origin, i.e. at the centre in the file
            np.testing.assert_allclose(m.shift, [0.012, -0.008])
            assert float(st.e.abs().max()) == 0.0
        lo = np.array(m.scene.domain.lo) + m.shift
        np.testing.assert_allclose(lo, [-0.05 - (0.05 * 0.1 + 4 * 1.3 * 0.002)] * 2, rtol=1e-9)


# -- batched members equal their solo runs -----------------------------------------------------------
def test_batched_members_equal_their_solo_runs_with_a_fixed_dt():
    cfg = compose(TINY + ["dtype=float64", "solver.dt=0.0005", "dataset.frame_dt=0.002", "dataset.num_frames=3"])
    members = [make_member(cfg, k, "train", k, 10 + k) for k in range(2)]
    fluid_x = [m.scene.state.pos[m.scene.state.ptype == 0, 0].max().item() for m in members]
    assert fluid_x[0] != fluid_x[1]  # different column shapes
    T = cfg.dataset.num_frames

    def record(scene):
        frames = []
        simulate(cfg, scene, T, cfg.dataset.frame_dt, lambda k, t, s: frames.append(s.pos.clone()))
        return torch.stack(frames)

    h = cfg.solver.h_over_dx * members[0].scene.dx
    scene, lay = combine([m.scene for m in members], h)
    assert scene.state.n == sum(m.scene.state.n for m in members)
    batched = record(scene)
    for j, m in enumerate(members):
        solo = record(m.scene)
        mine = batched[:, lay.slice(j)] - torch.tensor(lay.offsets[j])
        assert (solo[-1] - solo[0]).abs().max() > 1e-4  # the fluid moved
        torch.testing.assert_close(mine, solo, rtol=0, atol=1e-12)


# -- the app: generate, kill, resume, merge, check ------------------------------------------------
def test_generate_killed_and_resumed_then_merged_and_checked(tmp_path):
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "torchsph.dataset", *TINY, f"output.dir={out}"]
    proc = subprocess.Popen(cmd, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        t0 = time.time()
        first = None
        while time.time() - t0 < 120 and proc.poll() is None:
            hits = list(out.glob("*/work/traj_*.h5")) if out.exists() else []
            if hits:
                first = hits[0]
                break
            time.sleep(0.02)
        assert first is not None, proc.communicate()
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    root = first.parent.parent
    done = sorted(p.name for p in (root / "work").glob("traj_*.h5"))
    assert 1 <= len(done) < 5, done
    assert not (root / "metadata.json").exists()
    for p in (root / "work").glob("traj_*.h5"):  # every file under a final name is complete
        with h5py.File(p) as f:
            assert f.attrs["num_frames"] == 4
    stamps = {p.name: (p.stat().st_ino, p.stat().st_mtime_ns) for p in (root / "work").glob("traj_*.h5")}
    # a stale temporary of a killed job (dead pid) is removed, never used
    stale = root / "work" / f"traj_00004.h5.tmp-{layout.HOST}-999999999"
    stale.write_bytes(b"partial")

    cfg = compose(TINY + [f"output.dir={out}"])
    assert pipeline.generate(cfg) == root  # the same command again, in-process
    assert not stale.exists()
    for name, st in stamps.items():  # finished trajectories were not recomputed
        p = root / "work" / name
        assert (p.stat().st_ino, p.stat().st_mtime_ns) == st
    assert len(list((root / "work").glob("traj_*.h5"))) == 5
    assert dataset_folder(out) == root and root.name.startswith("2D_DAM_")
    meta = json.loads((root / "metadata.json").read_text())
    assert meta["seeds"] == {"train": [0, 1, 2], "valid": [3], "test": [4]}
    assert meta["sequence_length_train"] == 4 and meta["num_trajs_train"] == 3
    assert meta["dt"] * meta["write_every"] == pytest.approx(0.004, rel=1e-12)
    assert "def force_fn" in (root / "force.py").read_text()
    with h5py.File(root / "train.h5") as f:
        assert sorted(f) == ["00000", "00001", "00002"]
        g = f["00000"]
        assert g["position"].dtype == np.float32 and g["position"].compression == "gzip"
        assert g["particle_type"].dtype == np.int32
        np.testing.assert_allclose(g["time"][()], 0.004 * np.arange(4), rtol=0, atol=1e-15)
        walls = g["particle_type"][()] == 1
        assert walls.any() and (g["particle_type"][()] == 0).any()
        assert "velocity" not in g and "pressure" not in g  # position alone unless dataset.fields names more
    with h5py.File(root / "work" / "traj_00000.h5") as f:  # the moments the merge used, of the stored positions
        np.testing.assert_allclose(f["moments"][()], stats.moments(f["position"][()], f["particle_type"][()]),
                                   rtol=1e-12, atol=1e-18)
    # the merge again: nothing rewritten (same sources)
    m0 = (root / "metadata.json").stat().st_mtime_ns
    from torchsph.dataset.merge import merge

    merge(root)
    assert (root / "metadata.json").stat().st_mtime_ns == m0
    assert check_main([str(root), "--png", str(tmp_path / "c.png")]) == 0
    assert (tmp_path / "c.png").stat().st_size > 10_000
    # the project's loader reads it: windows of input 2 + 1 target frames, gravity in m per frame^2
    from torchsph.surrogate.data import WindowDataset, load_info

    info = load_info(root)
    np.testing.assert_allclose(np.asarray(info.force_fn(torch.zeros(1, 2)))[0], [0.0, -9.81 * 0.004**2])
    windows = WindowDataset(root, "train", input_seq_length=2, info=info)
    assert len(windows) == 3 * 2
    with h5py.File(root / "train.h5") as f:
        np.testing.assert_array_equal(windows[1]["position"].numpy(), f["00000"]["position"][1:4].transpose(1, 0, 2))
    # the checker finds damage, with one line
    with h5py.File(root / "valid.h5", "a") as f:
        f["00000"]["position"][1, 0, 0] = np.nan
    with pytest.raises(Exception, match="NaN"):
        check_dataset(root)
    meta["vel_std"] = [1.0, 1.0]
    (root / "metadata.json").write_text(json.dumps(meta))
    with h5py.File(root / "valid.h5", "a") as f:
        f["00000"]["position"][1, 0, 0] = 0.0
    with pytest.raises(Exception, match="vel_std"):
        check_dataset(root)


def test_the_same_config_regenerates_the_dataset_bit_for_bit(tmp_path):
    """Two fresh folders, one config: the same folder name (the config hash) and the same arrays
    in every split, bit for bit, and the same statistics; so a training run can be continued on a
    dataset made again from its config."""
    roots = [pipeline.generate(compose(TINY + [f"output.dir={tmp_path / k}"])) for k in ("a", "b")]
    assert roots[0].name == roots[1].name
    for split in ("train", "valid", "test"):
        with h5py.File(roots[0] / f"{split}.h5") as fa, h5py.File(roots[1] / f"{split}.h5") as fb:
            assert sorted(fa) == sorted(fb)
            for key in fa:
                for name in fa[key]:
                    np.testing.assert_array_equal(fa[key][name][()], fb[key][name][()])
    ma, mb = (json.loads((r / "metadata.json").read_text()) for r in roots)
    for k in ("vel_mean", "vel_std", "acc_mean", "acc_std", "bounds", "dx"):
        assert ma[k] == mb[k]


def test_fields_beside_position_are_written_when_named(tmp_path):
    cfg = compose(TINY + [f"output.dir={tmp_path / 'out'}", "dataset.fields=[pressure,velocity]"])
    root = pipeline.generate(cfg)
    with h5py.File(root / "test.h5") as f:
        g = f["00000"]
        assert {"position", "velocity", "pressure"} <= set(g) and "density" not in g
        assert g["velocity"].shape == g["position"].shape and g["pressure"].shape == g["position"].shape[:2]
        assert np.isfinite(g["pressure"][()]).all() and np.abs(g["velocity"][()]).max() > 0
    assert check_main([str(root), "--no-png"]) == 0


def test_a_whole_system_stop_runs_its_members_alone_and_a_stop_alone_replaces_the_seed(tmp_path, monkeypatch):
    calls = []
    real = pipeline.simulate

    def flaky(cfg, scene, *a, **k):
        calls.append(scene.meta.get("batch_size", 1))
        # the first batch (slots 0, 1) as a whole; then, after batch 2 (slots 2, 3) and slot 4,
        # slot 0 alone (seed 0)
        if len(calls) in (1, 4):
            raise SimulationError("blow-up: injected")
        return real(cfg, scene, *a, **k)

    monkeypatch.setattr(pipeline, "simulate", flaky)
    cfg = compose(TINY + ["dataset.batch_size=2", f"output.dir={tmp_path}"])
    root = pipeline.generate(cfg)
    assert calls == [2, 2, 1, 1, 1, 1]  # slots 0 and 1 alone in round 2, slot 0's new seed in round 3
    meta = json.loads((root / "metadata.json").read_text())
    assert [r["seed"] for r in meta["replaced_seeds"]] == [0]
    assert "injected" in meta["replaced_seeds"][0]["error"]
    assert meta["seeds"]["train"][0] == 0 + 1 * 5  # slot 0's next seed: seed + slot + attempt * slots
    assert meta["provenance"]["batch_sizes"] == [1, 2]
    assert check_main([str(root), "--no-png"]) == 0


FIXED_DT = ["solver.dt=0.0005", "dataset.frame_dt=0.004"]


def _two_member_run(tmp_path, monkeypatch, fail_after_steps=None):
    """Slots 0 and 1 as one batch at a fixed dt; slot 1 made to fail (NaN) after a number of
    steps. Returns (slot 0's positions, steps the solver took, batch sizes run, the metadata)."""
    from torchsph import solver as solver_mod

    steps = {"n": 0}
    real_step = solver_mod.Solver.step_on_list
    real_code = solver_mod.Solver.failure_code

    def counting_step(self, *a, **k):
        steps["n"] += 1
        return real_step(self, *a, **k)

    def failing_code(self, s):
        code = real_code(self, s)
        if fail_after_steps is not None and self.groups is not None and self.groups.B == 2 \
                and steps["n"] > fail_after_steps:
            code = torch.where(self.groups.member(s) == 1, code | 1, code)  # NAN in member 1
        return code

    monkeypatch.setattr(solver_mod.Solver, "step_on_list", counting_step)
    monkeypatch.setattr(solver_mod.Solver, "failure_code", failing_code)
    sizes = []
    real_batch = pipeline.run_batch

    def recording_batch(cfg, plan, members, label="", cache=None):
        sizes.append([m.slot for m in members])
        return real_batch(cfg, plan, members, label, cache)

    monkeypatch.setattr(pipeline, "run_batch", recording_batch)
    cfg = compose(TINY + FIXED_DT + ["dataset.num_train=2", "dataset.num_valid=1", "dataset.num_test=0",
                                     "dataset.batch_size=2", f"output.dir={tmp_path}"])
    root = pipeline.generate(cfg)
    with h5py.File(root / "train.h5") as f:
        pos0 = f["00000"]["position"][()]
    return pos0, steps["n"], sizes, json.loads((root / "metadata.json").read_text())


def test_a_member_that_fails_is_frozen_and_its_batch_mate_goes_on_bit_identical(tmp_path, monkeypatch):
    ref, ref_steps, ref_sizes, _ = _two_member_run(tmp_path / "ref", monkeypatch)
    assert ref_sizes == [[0, 1], [2]]
    per_run = ref_steps // 2  # steps of one run (fixed dt: the same for the batch and for slot 2 alone)
    got, steps, sizes, meta = _two_member_run(tmp_path / "fail", monkeypatch, fail_after_steps=per_run // 2)
    np.testing.assert_array_equal(got, ref)  # slot 0 bit for bit as without the failure
    assert sizes == [[0, 1], [2], [1]]  # no restart of the batch: only slot 1's replacement runs again
    assert steps == 3 * per_run  # the batch's steps once, slot 2's, then the replacement's own
    assert [r["slot"] for r in meta["replaced_seeds"]] == [1]
    assert "frozen in a batch of 2" in meta["replaced_seeds"][0]["error"]
    assert "NaN" in meta["replaced_seeds"][0]["error"]


# -- bad input: one line, before any simulation, nothing damaged --------------------------------------
@pytest.mark.parametrize("override, match", [
    ("dataset.params.column_aspect.dist=lognormal", "unknown distribution"),
    ("dataset.num_valid=-1", "non-negative"),
    ("dataset.num_train=0", "at least 1"),
    ("dataset.params.column_aspect.high=40", "does not fit in its tank"),
    ("dataset.num_frames=2", "three frames"),
    ("dataset.num_frames=1000000", "cannot be reached"),
    ("solver.dt=0.0003", "whole number"),
    ("+dataset.params.nonsense={dist:uniform,low:0,high:1}", "no field"),
    ("+dataset.params.alpha={dist:uniform,low:0.01}", "finite 'high'"),
    ("+dataset.params.alpha={dist:uniform,lo:0.01,high:0.02}", "unknown field"),
    ("dataset.fields=[speed]", "distinct names"),
    ("dataset.fields=[velocity,velocity]", "distinct names"),
])
def test_bad_dataset_configs_fail_before_anything_is_written(tmp_path, override, match):
    cfg = compose(TINY + [override, f"output.dir={tmp_path / 'out'}"])
    with pytest.raises(ConfigError, match=match):
        pipeline.prepare(cfg)
    assert not (tmp_path / "out").exists()


def test_a_folder_holding_another_dataset_is_refused_and_left_intact(tmp_path):
    plan = pipeline.prepare(compose(TINY + [f"output.dir={tmp_path}"]))
    before = (plan.root / "dataset.json").read_text()
    with pytest.raises(ConfigError, match="holds a different dataset"):
        pipeline.prepare(compose(TINY + ["dataset.seed=7", f"output.dir={tmp_path}"]))
    assert (plan.root / "dataset.json").read_text() == before
    # execution settings do not make another dataset
    assert pipeline.prepare(compose(TINY + ["dataset.batch_size=4", f"output.dir={tmp_path}"])).root == plan.root


def test_cli_errors_are_one_line_with_exit_status_2(tmp_path, monkeypatch, capsys):
    from torchsph.dataset.__main__ import main

    monkeypatch.chdir(tmp_path)
    cases = [(["dataset=no_such_recipe"], ("no_such_recipe", "dam_break_2d")),
             (TINY + ["dataset.num_test=-2"], ("dataset.num_test", "non-negative"))]
    for args, words in cases:
        monkeypatch.setattr(sys, "argv", ["torchsph.dataset", *args, f"output.dir={tmp_path / 'out'}"])
        with pytest.raises(SystemExit) as exc:
            main()
        assert exc.value.code == 2
        lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
        assert len(lines) == 1 and all(w in lines[0] for w in words), lines
    assert list(tmp_path.iterdir()) == []  # nothing written, by torchsph or by Hydra


@pytest.mark.skipif(os.environ.get("TORCHSPH_SLOW_TESTS") != "1",
                    reason="the submitit local executor takes minutes on 2 cores; TORCHSPH_SLOW_TESTS=1 runs it")
def test_submitit_local_multirun(tmp_path):
    pytest.importorskip("hydra_plugins.hydra_submitit_launcher", reason="hydra-submitit-launcher not installed")
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "torchsph.dataset", "-m", *TINY, f"output.dir={out}",
                        "hydra/launcher=submitit_local", "dataset.num_shards=2", "dataset.shard=0,1"],
                       cwd=tmp_path, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-2000:]
    assert check_main([str(dataset_folder(out)), "--no-png"]) == 0


# -- a Hydra multirun over shards (joblib launcher) ---------------------------------------------------
def test_joblib_multirun_shards_the_slots_and_merges(tmp_path):
    pytest.importorskip("hydra_plugins.hydra_joblib_launcher", reason="hydra-joblib-launcher not installed")
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "torchsph.dataset", "-m", *TINY, f"output.dir={out}",
                        "hydra/launcher=joblib", "hydra.launcher.n_jobs=2", "dataset.num_shards=2",
                        "dataset.shard=0,1"], cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    root = dataset_folder(out)
    attrs = [layout.read_attrs(p) for p in sorted((root / "work").glob("traj_*.h5"))]
    assert [a["slot"] for a in attrs] == [0, 1, 2, 3, 4]
    assert check_main([str(root), "--no-png"]) == 0


def test_the_parameters_of_kept_and_replaced_seeds_are_read_and_drawn(tmp_path, monkeypatch):
    import importlib.util

    spec = importlib.util.spec_from_file_location("dataset_parameters", ROOT / "scripts/validation/dataset_parameters.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    calls = []
    real = pipeline.simulate

    def first_fails(cfg, scene, *a, **k):
        calls.append(1)
        if len(calls) == 1:  # slot 0's first seed
            raise SimulationError("blow-up: injected")
        return real(cfg, scene, *a, **k)

    monkeypatch.setattr(pipeline, "simulate", first_fails)
    root = pipeline.generate(compose(TINY + [f"output.dir={tmp_path}"]))
    kept, replaced = mod.parameters(root)
    assert set(kept) == {"column_aspect", "velocity_noise"} and len(kept["column_aspect"]) == 5
    assert len(replaced["column_aspect"]) == 1  # the injected failure, with the parameters it had drawn
    assert mod.main([str(root), "--png", str(tmp_path / "p.png")]) == 0 and (tmp_path / "p.png").stat().st_size > 5000


def test_the_dam_break_recipes_turn_the_spray_model_on_and_the_scene_leaves_it_off():
    from torchsph.scenes.dam_break import DamBreakConfig

    assert DamBreakConfig().ambient_spray is False  # its cost a step: docs/robustness.md#spray
    for recipe in ("dam_break_2d", "dam_break_2d_lb"):
        assert compose([f"dataset={recipe}"]).scene.ambient_spray is True
