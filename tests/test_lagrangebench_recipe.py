"""The LagrangeBench-matched dam break (conf/dataset/dam_break_2d_lb.yaml) and a dataset read the way
LagrangeBench 0.2.0 reads one.

``LagrangeBenchReader`` below restates what ``lagrangebench.data.H5Dataset`` (lagrangebench/data/data.py,
v0.2.0) and ``lagrangebench.case_setup.case_builder`` take from a dataset folder, without JAX:

* the case name from the folder: ``re.search(r"(?:2D|3D)_[A-Z]{3}", basename)`` -> ``"2D_DAM"`` ->
  ``"dam2d"``; ``force.py`` is imported when present and is required for dam2d, rpf2d, rpf3d;
* ``metadata.json``: ``bounds`` (box = hi - lo), ``periodic_boundary_conditions``,
  ``default_connectivity_radius``, ``num_particles_max`` (matscipy padding), ``dim``, ``dt`` x
  ``write_every`` (the frame spacing of the metrics), ``dx``, ``vel_mean/std``, ``acc_mean/std``
  (normalisation, with the noise added in quadrature: sqrt(std^2 + noise_std^2));
* ``{split}.h5``: trajectory keys ``list(f.keys())``; the sequence length T from
  ``f["00000/position"].shape[0]`` (every trajectory is assumed that long); ``particle_type``;
* train windows: subseq = input_seq_length + 1 + extra_seq_length (extra = the last pushforward
  unroll), T - subseq + 1 windows per trajectory, found with ``bisect`` over the cumulative counts,
  each ``position[i:i + subseq].transpose(1, 0, 2)``; valid/test: subseq = input_seq_length +
  extra_seq_length (extra = the rollout steps, > 0), T // subseq chunks per trajectory, chunk c
  being ``position[c subseq:(c + 1) subseq]``; T >= subseq is asserted.

The statistics are recomputed as LagrangeBench's ``compute_statistics_h5``
(data_gen/lagrangebench_data/gen_dataset.py) does: fluid particles only, velocity = displacement per
frame, mean of per-trajectory means over the three splits, std about it in a second pass.
scripts/validation/lagrangebench_check.py runs the real LagrangeBench on a folder (in its own venv).
"""
from __future__ import annotations

import bisect
import importlib.util
import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
NEEDS_FORCE = ("dam2d", "rpf2d", "rpf3d")  # H5Dataset raises without force.py for these
LB_FRAME_DT = 0.0003 * 100  # JAX-SPH cases/db.yaml: solver.dt x io.write_every (s)
# tiny: 10 x 5 fluid particles (H/dx = 5), 21 frames 0.03 s apart: two valid/test chunks of 6 + 4 frames
TINY = ["dataset=dam_break_2d_lb", "dataset.num_train=2", "dataset.num_valid=1", "dataset.num_test=1",
        "dataset.num_frames=21", "scene.H_over_dx=5",
        "solver.neighbors=torch", "solver.interactions=pairs"]  # the pure-torch path: no compiled extension


class LagrangeBenchReader:
    """What LagrangeBench 0.2.0's H5Dataset takes from a dataset folder (see the module docstring)."""

    def __init__(self, split: str, path: Path, input_seq_length: int = 6, extra_seq_length: int = 0):
        path = Path(os.path.normpath(path))
        m = re.search(r"(?:2D|3D)_[A-Z]{3}", path.name)
        self.name = f"{m.group(0).split('_')[1]}{m.group(0).split('_')[0]}".lower() if m else path.name
        assert split in ("train", "valid", "test") and input_seq_length > 1
        force = path / "force.py"
        if force.exists():
            spec = importlib.util.spec_from_file_location("force_module", force)
            mod = importlib.util.module_from_spec(spec)
            spec.loader.exec_module(mod)
            self.external_force_fn = mod.force_fn
        else:
            assert self.name not in NEEDS_FORCE, f"{self.name} needs force.py"
            self.external_force_fn = None
        self.metadata = json.loads((path / "metadata.json").read_text())
        self.file = path / f"{split}.h5"
        with h5py.File(self.file, "r") as f:
            self.traj_keys = list(f.keys())
            self.sequence_length = f["00000/position"].shape[0]
        if split == "train":
            self.subseq_length = input_seq_length + 1 + extra_seq_length
            per_traj = self.sequence_length - self.subseq_length + 1
            self._cumulative = np.cumsum([per_traj] * len(self.traj_keys)).tolist()
            self.num_samples = per_traj * len(self.traj_keys)
            self.getter = self.get_window
        else:
            assert extra_seq_length > 0
            self.subseq_length = input_seq_length + extra_seq_length
            self.split_n = self.sequence_length // self.subseq_length
            self.num_samples = self.split_n * len(self.traj_keys)
            self.getter = self.get_trajectory
        assert self.sequence_length >= self.subseq_length

    def _pad(self, pos, ptype):  # the matscipy backend's padding to num_particles_max
        n = self.metadata["num_particles_max"] - pos.shape[0]
        return (np.pad(pos, ((0, n), (0, 0), (0, 0))), np.pad(ptype, (0, n), constant_values=-1))

    def get_window(self, idx: int):
        traj = bisect.bisect(self._cumulative, idx)
        el = idx - (self._cumulative[traj - 1] if traj else 0)
        with h5py.File(self.file, "r") as f:
            g = f[self.traj_keys[traj]]
            return g["position"][el:el + self.subseq_length].transpose(1, 0, 2), g["particle_type"][:]

    def get_trajectory(self, idx: int):
        if self.split_n > 1:
            traj, lo = idx // self.split_n, (idx % self.split_n) * self.subseq_length
            hi = lo + self.subseq_length
        else:
            traj, lo, hi = idx, 0, self.sequence_length
        with h5py.File(self.file, "r") as f:
            g = f[self.traj_keys[traj]]
            return g["position"][lo:hi].transpose(1, 0, 2), g["particle_type"][:]

    def __len__(self):
        return self.num_samples

    def __getitem__(self, idx):
        return self.getter(idx)


def lagrangebench_statistics(path: Path) -> dict:
    """vel/acc mean and std as LagrangeBench's compute_statistics_h5 computes them (non-periodic):
    the two-pass restatement of scripts/validation/lagrangebench_check.py, without JAX."""
    spec = importlib.util.spec_from_file_location("lagrangebench_check", ROOT / "scripts" / "validation" /
                                                  "lagrangebench_check.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.statistics(path)


def compose(overrides):
    from hydra import compose as hcompose
    from hydra import initialize_config_dir

    from torchsph.config import conf_dir
    from torchsph.dataset.config import register

    register()
    with initialize_config_dir(config_dir=str(conf_dir()), version_base=None):
        return hcompose(config_name="dataset_app", overrides=list(overrides))


@pytest.fixture(scope="module")
def tiny_lb(tmp_path_factory):
    out = tmp_path_factory.mktemp("lb")
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    p = subprocess.run([sys.executable, "-m", "torchsph.dataset", *TINY, f"output.dir={out}"], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    (folder,) = [q for q in out.iterdir() if q.name[:3] in ("2D_", "3D_")]
    return folder


# -- the recipe ------------------------------------------------------------------------------------
def test_recipe_is_lagrangebench_dam_2d_in_geometry_gravity_and_frames():
    cfg = compose(["dataset=dam_break_2d_lb"])
    d, s = cfg.dataset, cfg.scene
    assert d.case == "DAM" and d.wall_layers_kept == 1
    assert d.frame_dt == pytest.approx(LB_FRAME_DT, rel=1e-12)
    assert d.num_frames == 401 and (d.num_frames - 1) * d.frame_dt == pytest.approx(12.0, rel=1e-12)
    assert (d.num_train, d.num_valid, d.num_test) == (50, 25, 25)  # 100 trajectories split 2:1:1
    assert (s.column_length, s.H, s.tank_length, s.tank_height) == (2.0, 1.0, 5.366, 2.0)
    assert s.H / s.H_over_dx == pytest.approx(0.02)  # their dx
    assert s.g == 1.0  # their g_ext_magnitude
    assert s.c0 == pytest.approx(10 * math.sqrt(2 * s.g * s.H), rel=1e-4)  # c_ref = 10 u_ref, u_ref = sqrt(2 g H)
    assert "column_aspect" not in d.params  # their column, every trajectory


def test_recipe_writes_their_5000_fluid_particles_and_one_wall_layer():
    from torchsph.dataset.generate import make_member
    from torchsph.state import FLUID

    cfg = compose(["dataset=dam_break_2d_lb"])
    m = make_member(cfg, slot=0, split="train", index=0, seed=0)
    ptype = m.scene.state.ptype.cpu().numpy()
    fluid = int((ptype == FLUID).sum())
    assert fluid == 100 * 50
    walls = m.n_written - int((ptype[m.keep] == FLUID).sum())
    # one layer on the floor (268 + 2 corners) and up both side walls to 2 m (2 x 100); their lid adds 270
    assert walls == 470, walls
    assert m.n_written == 5740 - 270


def test_tiny_lb_recipe_has_their_frame_spacing(tiny_lb):
    meta = json.loads((tiny_lb / "metadata.json").read_text())
    assert meta["dt"] * meta["write_every"] == pytest.approx(LB_FRAME_DT, rel=1e-9)
    assert meta["frame_dt"] == pytest.approx(LB_FRAME_DT, rel=1e-12)
    assert meta["g"] == 1.0 and meta["case"] == "DAM" and tiny_lb.name.startswith("2D_DAM_")
    with h5py.File(tiny_lb / "train.h5", "r") as f:
        t = f["00000/time"][:]
    assert len(t) == 21 and np.allclose(np.diff(t), LB_FRAME_DT, rtol=0, atol=1e-9)


# -- read as LagrangeBench reads ----------------------------------------------------------------------
def test_lagrangebench_reader_takes_every_split(tiny_lb):
    # LagrangeBench's input_seq_length and last pushforward unroll (its defaults); 4 rollout steps (its
    # default 20 needs trajectories of 26 frames or more)
    isl, unroll, rollout = 6, 3, 4
    train = LagrangeBenchReader("train", tiny_lb, isl, unroll)
    assert train.name == "dam2d" and train.external_force_fn is not None
    f = np.asarray(train.external_force_fn(np.zeros(2)))
    assert f.shape == (2,) and f[0] == 0 and f[1] == pytest.approx(-1.0 * LB_FRAME_DT**2)  # g frame_dt^2
    T = train.sequence_length
    assert len(train) == 2 * (T - (isl + 1 + unroll) + 1)
    meta = train.metadata
    for idx in (0, len(train) // 2 + 1, len(train) - 1):
        pos, ptype = train[idx]
        assert pos.shape == (meta["num_particles_max"], isl + 1 + unroll, meta["dim"]) and pos.dtype == np.float32
        assert np.isfinite(pos).all() and set(np.unique(ptype)) <= {0, 1, 2, 3}
    # window arithmetic: the second trajectory's first window is its frames 0..subseq-1
    pos, _ = train[T - (isl + 1 + unroll) + 1]
    with h5py.File(tiny_lb / "train.h5", "r") as h:
        np.testing.assert_array_equal(pos, h["00001/position"][: isl + 1 + unroll].transpose(1, 0, 2))
    for split in ("valid", "test"):
        ev = LagrangeBenchReader(split, tiny_lb, isl, rollout)
        assert ev.split_n == T // (isl + rollout) == 2 and len(ev) == ev.split_n
        pos, ptype = ev[0]
        assert pos.shape[1] == isl + rollout and np.isfinite(pos).all()
        with h5py.File(ev.file, "r") as h:  # every trajectory as long as 00000 (LagrangeBench assumes it)
            assert {h[k]["position"].shape[0] for k in h} == {T}
            # chunk 1 is frames subseq..2 subseq - 1
            np.testing.assert_array_equal(ev[1][0], h["00000/position"][isl + rollout:2 * (isl + rollout)]
                                          .transpose(1, 0, 2))
    # with a single chunk per trajectory, the whole trajectory is returned
    whole = LagrangeBenchReader("valid", tiny_lb, isl, 12)
    assert whole.split_n == 1 and whole[0][0].shape[1] == T
    # the matscipy backend pads to num_particles_max with PAD = -1
    padded, pt = train._pad(*train[0])
    assert padded.shape[0] == meta["num_particles_max"] and (pt >= 0).all()


def test_metadata_has_every_field_lagrangebench_reads(tiny_lb):
    meta = json.loads((tiny_lb / "metadata.json").read_text())
    for key in ("dim", "dx", "dt", "write_every", "bounds", "periodic_boundary_conditions", "num_particles_max",
                "default_connectivity_radius", "vel_mean", "vel_std", "acc_mean", "acc_std"):
        assert key in meta, key
    assert meta["dim"] == 2 and np.array(meta["bounds"]).shape == (2, 2)
    assert len(meta["periodic_boundary_conditions"]) == 2 and not any(meta["periodic_boundary_conditions"])
    assert meta["default_connectivity_radius"] == pytest.approx(1.45 * meta["dx"], rel=0.01)
    lo, hi = np.array(meta["bounds"]).T
    with h5py.File(tiny_lb / "train.h5", "r") as f:
        pos = f["00000/position"][:]
    assert (pos.min((0, 1)) >= lo).all() and (pos.max((0, 1)) <= hi).all()  # inside the box at every frame
    for k in ("vel_mean", "vel_std", "acc_mean", "acc_std"):
        assert len(meta[k]) == 2


def test_statistics_equal_lagrangebench_compute_statistics(tiny_lb):
    meta = json.loads((tiny_lb / "metadata.json").read_text())
    ref = lagrangebench_statistics(tiny_lb)
    for k, v in ref.items():
        np.testing.assert_allclose(meta[k], v, rtol=1e-5, atol=1e-12, err_msg=k)


# -- the documented check ------------------------------------------------------------------------------
def test_check_script_and_readme_give_the_same_pins():
    script = (ROOT / "scripts" / "validation" / "lagrangebench_check.py").read_text()
    readme = (ROOT / "datasets" / "README.md").read_text()
    compile(script, "lagrangebench_check.py", "exec")
    doc = script.split('"""')[1]
    for pin in ("lagrangebench==0.2.0", "dm-haiku==0.0.12", "ott-jax==0.4.6", "jax[cpu]==0.4.29",
                "--ignore-requires-python", "--no-deps"):
        assert pin in doc, pin
        assert pin in readme, pin
    assert "`dataset.src`" in readme and "point its `dataset_path`" not in readme
