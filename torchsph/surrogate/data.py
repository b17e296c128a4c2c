"""Reading a trajectory dataset in the LagrangeBench layout (v0.2.0) back as training windows.

A dataset is a folder ``{2D|3D}_{CASE}_{num_particles_max}_...`` holding ``train.h5``,
``valid.h5``, ``test.h5``, ``metadata.json`` and, where an external force acts (gravity),
``force.py`` defining ``force_fn(r)`` (r: (dim,) position -> (dim,) external force per unit mass,
in the dataset's units: m/s^2 for torchsph datasets; the model sees it as a node feature, as in
LagrangeBench). One HDF5 group per trajectory
(``00000``, ``00001``, ...) with ``position`` (T, N, dim) float32 and ``particle_type`` (N,) int32
(FLUID 0, SOLID_WALL 1, MOVING_WALL 2, RIGID_BODY 3, padding -1). Datasets written by torchsph
(``python -m torchsph.dataset``) and those published with LagrangeBench read the same way.

Window arithmetic (LagrangeBench's ``H5Dataset``), with input length I (6 positions, so 5 past
velocities) and E extra frames:
  train        windows of I + 1 + E consecutive frames (E = the largest pushforward unroll), one
               starting at every frame: T - (I + 1 + E) + 1 windows per trajectory;
  valid, test  windows of I + E frames (E = the rollout length), ``T // (I + E)`` per trajectory,
               back to back from frame 0; when only one fits, the whole trajectory.
A window is returned as ``position`` (N, L, dim) (particles first, as LagrangeBench) and
``particle_type`` (N,). Files are opened lazily, once per worker process, and only the window's
frames are read.
"""
from __future__ import annotations

import bisect
import hashlib
import importlib.util
import json
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional

import h5py
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, IterableDataset, get_worker_info

from ..config import ConfigError

FLUID, SOLID_WALL, MOVING_WALL, RIGID_BODY, PAD = 0, 1, 2, 3, -1
DEVICE_KEYS = ("position", "particle_type")  # what a step reads on the device; traj, start, step stay on the host
SPLITS = ("train", "valid", "test")
REQUIRED_KEYS = ("dim", "dx", "dt", "write_every", "bounds", "periodic_boundary_conditions",
                 "default_connectivity_radius", "vel_mean", "vel_std", "acc_mean", "acc_std")
CASES_WITH_FORCE = ("DAM", "RPF")  # LagrangeBench requires force.py for these cases


def kinematic_mask(particle_type: torch.Tensor) -> torch.Tensor:
    """True for particles whose motion is prescribed, not predicted: walls (solid, moving) and padding."""
    return (particle_type == SOLID_WALL) | (particle_type == MOVING_WALL) | (particle_type == PAD)


def case_name(path: Path) -> Optional[str]:
    """The LagrangeBench case from the folder name (``2D_DAM_5740_...`` -> ``DAM``), or None."""
    m = re.search(r"(?:2D|3D)_([A-Z]{3})", Path(path).resolve().name)
    return m.group(1) if m else None


@dataclass(frozen=True)
class DatasetInfo:
    """What a model needs from ``metadata.json`` (and ``force.py``)."""

    path: Path
    metadata: dict
    force_fn: Optional["ExternalForce"]  # (N, dim) positions -> (N, dim) external force
    case: Optional[str]

    @property
    def dim(self) -> int:
        return int(self.metadata["dim"])

    @property
    def radius(self) -> float:
        return float(self.metadata["default_connectivity_radius"])

    @property
    def bounds(self) -> list:
        return [list(map(float, b)) for b in self.metadata["bounds"][: self.dim]]

    @property
    def periodic(self) -> tuple:
        p = self.metadata["periodic_boundary_conditions"]
        return tuple(bool(x) for x in (p if isinstance(p, (list, tuple)) else [p] * self.dim))[: self.dim]

    @property
    def frame_dt(self) -> float:
        """Time between stored frames (s): dt x write_every."""
        return float(self.metadata["dt"]) * float(self.metadata["write_every"])

    def fingerprint(self) -> str:
        """A short hash of what a trained model depends on (geometry, radius, statistics)."""
        keys = ("dim", "bounds", "periodic_boundary_conditions", "default_connectivity_radius",
                "vel_mean", "vel_std", "acc_mean", "acc_std")
        blob = json.dumps({k: self.metadata.get(k) for k in keys}, sort_keys=True)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]


class ExternalForce:
    """The dataset's ``force_fn(r)`` (one position (dim,) -> force (dim,)) over (N, dim) tensors.

    A force that is the same at every probe point (the bounds' corners and 256 random points inside)
    is taken as constant (gravity) and kept as a device tensor: no host round trip per step. Any
    other force is evaluated with numpy on the host, vectorised where the function broadcasts
    (checked against per-particle calls), else particle by particle."""

    def __init__(self, fn: Callable, dim: int, bounds):
        self.fn, self.dim = fn, dim
        self._on_device: dict = {}
        lo = np.array([b[0] for b in bounds[:dim]], dtype=np.float64)
        hi = np.array([b[1] for b in bounds[:dim]], dtype=np.float64)
        rng = np.random.default_rng(0)
        corners = np.array([[hi[a] if (k >> a) & 1 else lo[a] for a in range(dim)] for k in range(2 ** dim)])
        probes = np.concatenate([corners, lo + (hi - lo) * rng.random((256, dim))])
        vals = self._each(probes)
        self.constant = vals[0] if np.array_equal(vals, np.broadcast_to(vals[0], vals.shape)) else None
        self.vectorised = False
        if self.constant is None:
            try:
                out = np.asarray(fn(probes.T[:, :, None]), dtype=np.float64)
                out = np.broadcast_to(out, probes.shape)
                self.vectorised = bool(np.allclose(out, vals))
            except Exception:
                self.vectorised = False

    def _each(self, x: np.ndarray) -> np.ndarray:
        return np.stack([np.broadcast_to(np.asarray(self.fn(r), dtype=np.float64), (self.dim,)) for r in x])

    def __call__(self, pos: torch.Tensor) -> torch.Tensor:
        if self.constant is not None:
            key = (pos.device, pos.dtype)
            if key not in self._on_device:  # one copy per device, not one per step
                self._on_device[key] = torch.as_tensor(self.constant, dtype=pos.dtype, device=pos.device)
            return self._on_device[key].expand(pos.shape[0], self.dim)
        x = pos.detach().cpu().double().numpy()
        out = np.broadcast_to(np.asarray(self.fn(x.T[:, :, None]), dtype=np.float64), x.shape) \
            if self.vectorised else self._each(x)
        return torch.as_tensor(np.ascontiguousarray(out), dtype=pos.dtype, device=pos.device)


def _import_force(path: Path):
    """Import ``force.py``; LagrangeBench's files use ``jax.numpy``, which numpy stands in for when
    jax is not installed (their force functions use only ``array`` / ``where`` / arithmetic)."""
    import sys
    import types

    spec = importlib.util.spec_from_file_location(f"torchsph_force_{hashlib.md5(str(path).encode()).hexdigest()}", path)
    module = importlib.util.module_from_spec(spec)
    shim = None
    if "jax" not in sys.modules:  # the force is evaluated on host positions: JAX on the CPU, so that
        os.environ.setdefault("JAX_PLATFORMS", "cpu")  # it takes no GPU memory (it preallocates 75 %)
    try:
        import jax  # noqa: F401
    except ImportError:
        shim = types.ModuleType("jax")
        shim.numpy = np
        sys.modules.setdefault("jax", shim)
        sys.modules.setdefault("jax.numpy", np)
    try:
        spec.loader.exec_module(module)
    finally:
        if shim is not None and sys.modules.get("jax") is shim:
            del sys.modules["jax"]
            if sys.modules.get("jax.numpy") is np:
                del sys.modules["jax.numpy"]
    return module


def load_info(path) -> DatasetInfo:
    """Read and check ``metadata.json`` and ``force.py``; ConfigError (one line) when unusable."""
    path = Path(path)
    if not path.is_dir():
        raise ConfigError(f"dataset folder {path} does not exist")
    meta_path = path / "metadata.json"
    if not meta_path.is_file():
        raise ConfigError(f"dataset {path} has no metadata.json")
    try:
        meta = json.loads(meta_path.read_text())
    except json.JSONDecodeError as err:
        raise ConfigError(f"{meta_path} is not valid JSON: {err}") from err
    missing = [k for k in REQUIRED_KEYS if k not in meta]
    if missing:
        raise ConfigError(f"{meta_path} lacks the keys {', '.join(missing)}")
    dim = int(meta["dim"])
    for k in ("vel_mean", "vel_std", "acc_mean", "acc_std"):
        if len(meta[k]) != dim:
            raise ConfigError(f"{meta_path}: {k} has {len(meta[k])} values for dim={dim}")
    if len(meta["bounds"]) < dim:
        raise ConfigError(f"{meta_path}: bounds has {len(meta['bounds'])} axes for dim={dim}")
    case = case_name(path)
    force_fn = None
    force_path = path / "force.py"
    needs_force = case in CASES_WITH_FORCE or bool(meta.get("external_force", False))
    if force_path.is_file():
        try:
            module = _import_force(force_path)
        except Exception as err:
            raise ConfigError(f"{force_path} cannot be imported: {type(err).__name__}: {err}") from err
        if not hasattr(module, "force_fn"):
            raise ConfigError(f"{force_path} defines no force_fn(r)")
        try:
            force_fn = ExternalForce(module.force_fn, dim, meta["bounds"])
        except Exception as err:
            raise ConfigError(f"{force_path}: force_fn(r) fails on a position: {type(err).__name__}: {err}") from err
    elif needs_force:
        raise ConfigError(f"dataset {path} (case {case or 'with external_force'}) needs force.py "
                          f"with force_fn(r) for the external force (gravity), and has none")
    return DatasetInfo(path, meta, force_fn, case)


def split_shape(path: Path, split: str) -> tuple[list[str], int, int, int]:
    """Trajectory keys, frames T, particles N and dim of one split; ConfigError on unequal shapes."""
    f5 = Path(path) / f"{split}.h5"
    if not f5.is_file():
        raise ConfigError(f"dataset {path} has no {split}.h5")
    with h5py.File(f5, "r") as f:
        keys = sorted(k for k in f.keys() if isinstance(f[k], h5py.Group))
        if not keys:
            raise ConfigError(f"{f5} holds no trajectory groups")
        shapes = {}
        for k in keys:
            if "position" not in f[k] or "particle_type" not in f[k]:
                raise ConfigError(f"{f5}: group {k} lacks position or particle_type")
            shapes[k] = f[k]["position"].shape
            if f[k]["particle_type"].shape != (shapes[k][1],):
                raise ConfigError(f"{f5}: group {k} has {f[k]['particle_type'].shape[0]} particle types "
                                  f"for {shapes[k][1]} particles")
    T, N, dim = shapes[keys[0]]
    for k, s in shapes.items():
        if s[0] != T:
            raise ConfigError(f"{f5}: trajectories have unequal frame counts ({keys[0]}: {T}, {k}: {s[0]}); "
                              f"every trajectory of a split must have the same T")
        if s[1:] != (N, dim):
            raise ConfigError(f"{f5}: trajectories have unequal particle counts or dims "
                              f"({keys[0]}: {(N, dim)}, {k}: {s[1:]}); pad to num_particles_max with type -1")
    return keys, T, N, dim


class WindowDataset(Dataset):
    """Windows of one split (see the module docstring for the arithmetic); ``evaluation`` (default:
    split != "train") chooses the rollout windows.

    Item: {"position": (N, L, dim) float32, "particle_type": (N,) int64, "traj": int, "start": int}.
    """

    def __init__(self, path, split: str, input_seq_length: int = 6, extra_seq_length: int = 0,
                 info: Optional[DatasetInfo] = None, evaluation: Optional[bool] = None):
        if split not in SPLITS:
            raise ConfigError(f"unknown split {split!r}; choose one of {', '.join(SPLITS)}")
        if input_seq_length < 2:
            raise ConfigError("input_seq_length must be >= 2 (one past velocity at least)")
        self.path = Path(path)
        self.info = info or load_info(self.path)
        self.split = split
        self.file = self.path / f"{split}.h5"
        self.keys, self.T, self.N, dim = split_shape(self.path, split)
        if dim != self.info.dim:
            raise ConfigError(f"{self.file}: positions have dim {dim}, metadata.json says {self.info.dim}")
        self.input_seq_length = int(input_seq_length)
        self.extra_seq_length = int(extra_seq_length)
        self.evaluation = split != "train" if evaluation is None else bool(evaluation)
        if not self.evaluation:
            self.window = self.input_seq_length + 1 + self.extra_seq_length
            per_traj = self.T - self.window + 1
            self.starts_per_traj = max(per_traj, 0)
        else:
            if self.extra_seq_length < 1:
                raise ConfigError("evaluation windows need at least one rollout step")
            self.window = self.input_seq_length + self.extra_seq_length
            self.starts_per_traj = self.T // self.window
        if self.starts_per_traj < 1:
            raise ConfigError(f"{self.file}: trajectories of {self.T} frames are shorter than a window of "
                              f"{self.window} frames (input {self.input_seq_length} + "
                              f"{'' if self.evaluation else '1 target + '}{self.extra_seq_length} extra)")
        self._cumulative = np.cumsum([self.starts_per_traj] * len(self.keys)).tolist()
        self._h5 = None

    def __len__(self) -> int:
        return self._cumulative[-1]

    def locate(self, idx: int) -> tuple[int, int, int]:
        """(trajectory number, first frame, frames) of window ``idx``."""
        if not 0 <= idx < len(self):
            raise IndexError(idx)
        traj = bisect.bisect_right(self._cumulative, idx)
        j = idx - (self._cumulative[traj - 1] if traj else 0)
        if not self.evaluation:
            return traj, j, self.window
        if self.starts_per_traj == 1:
            return traj, 0, self.T
        return traj, j * self.window, self.window

    def _file(self) -> h5py.File:
        if self._h5 is None:  # one handle per process (workers open their own after the fork)
            self._h5 = h5py.File(self.file, "r")
        return self._h5

    def __getitem__(self, idx: int) -> dict:
        traj, start, length = self.locate(int(idx))
        g = self._file()[self.keys[traj]]
        pos = np.asarray(g["position"][start:start + length], dtype=np.float32)  # (L, N, dim)
        ptype = np.asarray(g["particle_type"][:], dtype=np.int64)
        return {"position": torch.from_numpy(np.ascontiguousarray(pos.transpose(1, 0, 2))),
                "particle_type": torch.from_numpy(ptype), "traj": traj, "start": start}

    def __getstate__(self):  # h5py handles do not pickle; each worker reopens
        d = dict(self.__dict__)
        d["_h5"] = None
        return d


def collate(items: list[dict]) -> dict:
    """Stack windows of equal particle count: position (B, N, L, dim), particle_type (B, N)."""
    return {"position": torch.stack([it["position"] for it in items]),
            "particle_type": torch.stack([it["particle_type"] for it in items]),
            "traj": torch.tensor([it["traj"] for it in items]), "start": torch.tensor([it["start"] for it in items])}


class StepBatches(IterableDataset):
    """Training batches indexed by optimiser step: the batch of step s holds ``batch_size`` windows
    drawn uniformly (with replacement across steps, without within a batch) by a generator seeded
    with (seed, s, rank). The stream is endless; ``start_step`` makes a resumed run see exactly the
    batches it would have seen without the stop. Worker w of W yields the steps s = w (mod W), which
    the DataLoader interleaves back in step order."""

    def __init__(self, windows: WindowDataset, batch_size: int, seed: int, start_step: int = 0,
                 rank: int = 0, world_size: int = 1):
        self.windows, self.batch_size, self.seed = windows, int(batch_size), int(seed)
        self.start_step, self.rank, self.world_size = int(start_step), int(rank), int(world_size)

    def batch_indices(self, step: int) -> np.ndarray:
        rng = np.random.default_rng([self.seed, step, self.rank])
        n = len(self.windows)
        return rng.choice(n, size=self.batch_size, replace=self.batch_size > n)

    def __iter__(self):
        wi = get_worker_info()
        wid, nw = (wi.id, wi.num_workers) if wi is not None else (0, 1)
        step = self.start_step + wid
        while True:
            batch = collate([self.windows[int(i)] for i in self.batch_indices(step)])
            batch["step"] = step
            yield batch
            step += nw


class DeviceWindows:
    """Every frame of one split held on one device, windows sliced there: the batches of a
    ``StepBatches`` stream without h5py reads, worker processes or host-to-device copies per step.

    ``position`` (trajectories, N, T, dim) float32 and ``particle_type`` (trajectories, N) int64,
    read once (the train split of the ``dam_break_2d`` recipe, 50 x 401 x 5,570 x 2 float32, is 0.9 GB);
    ``batch(indices)`` returns what ``collate`` of the same ``WindowDataset`` items returns, position
    and particle_type on the device (traj and start, bookkeeping, on the host)."""

    def __init__(self, windows: WindowDataset, device):
        self.windows = windows
        self.device = torch.device(device)
        with h5py.File(windows.file, "r") as f:
            pos = np.stack([np.asarray(f[k]["position"], dtype=np.float32) for k in windows.keys])  # (n, T, N, dim)
            ptype = np.stack([np.asarray(f[k]["particle_type"], dtype=np.int64) for k in windows.keys])
        self.position = torch.from_numpy(np.ascontiguousarray(pos.transpose(0, 2, 1, 3))).to(self.device)
        self.particle_type = torch.from_numpy(ptype).to(self.device)

    def __len__(self) -> int:
        return len(self.windows)

    def batch(self, indices) -> dict:
        """The batch of windows ``indices``: position (B, N, L, dim), particle_type (B, N), traj, start (B,)."""
        located = [self.windows.locate(int(i)) for i in indices]
        return {"position": torch.stack([self.position[t, :, s:s + n] for t, s, n in located]),
                "particle_type": torch.stack([self.particle_type[t] for t, _, _ in located]),
                "traj": torch.tensor([t for t, _, _ in located]),  # bookkeeping: kept on the host
                "start": torch.tensor([s for _, s, _ in located])}


class DeviceStepBatches:
    """``StepBatches`` over ``DeviceWindows``: the same windows for every step (the draws of
    ``StepBatches.batch_indices``), sliced on the device in the training process."""

    def __init__(self, windows: DeviceWindows, batch_size: int, seed: int, start_step: int = 0,
                 rank: int = 0, world_size: int = 1):
        self.windows = windows
        self.draws = StepBatches(windows.windows, batch_size, seed, start_step, rank, world_size)

    def __iter__(self):
        step = self.draws.start_step
        while True:
            batch = self.windows.batch(self.draws.batch_indices(step))
            batch["step"] = step
            yield batch
            step += 1


def _datamodule_class():
    """WindowDataModule, made on first use (importing Lightning takes seconds)."""
    import lightning.pytorch as pl

    global WindowDataModule

    class WindowDataModule(pl.LightningDataModule):
        """Train / valid / test loaders of one dataset folder.

        train: ``StepBatches`` (endless, resumable by step); valid, test: evaluation windows of
        ``input_seq_length + rollout_steps`` frames, one per batch, ``num_eval_windows`` of them evenly
        spread over the split (all where None). ``windows_on_device``: the train split is read once
        onto the trainer's device (``DeviceWindows``) and the same batches are sliced there, with
        no DataLoader workers."""

        def __init__(self, path, batch_size: int = 1, input_seq_length: int = 6, max_unroll: int = 3,
                     rollout_steps: int = 20, num_eval_windows: Optional[int] = None, num_workers: int = 0,
                     seed: int = 0, windows_on_device: bool = False):
            super().__init__()
            self.path = Path(path)
            self.info = load_info(self.path)
            self.batch_size, self.input_seq_length = int(batch_size), int(input_seq_length)
            self.max_unroll, self.rollout_steps = int(max_unroll), int(rollout_steps)
            self.num_eval_windows, self.num_workers, self.seed = num_eval_windows, int(num_workers), int(seed)
            self.start_step = 0
            self.windows_on_device = bool(windows_on_device)
            self._device_windows: Optional[DeviceWindows] = None
            self.train_windows = WindowDataset(self.path, "train", self.input_seq_length, self.max_unroll, self.info)
            self.valid_windows = WindowDataset(self.path, "valid", self.input_seq_length, self.rollout_steps, self.info)

        def state_dict(self) -> dict:
            step = self.trainer.global_step if getattr(self, "trainer", None) is not None else self.start_step
            return {"step": int(step), "seed": self.seed}

        def load_state_dict(self, state: dict) -> None:
            self.start_step = int(state.get("step", 0))

        def transfer_batch_to_device(self, batch, device, dataloader_idx):
            """Only ``DEVICE_KEYS`` go to the device (non-blocking from pinned memory on CUDA)."""
            from .profiling import stage

            with stage("data_handoff"):
                if isinstance(batch, dict):
                    return {k: (pl.LightningDataModule.transfer_batch_to_device(self, v, device, dataloader_idx)
                                if k in DEVICE_KEYS else v) for k, v in batch.items()}
                return super().transfer_batch_to_device(batch, device, dataloader_idx)

        def train_dataloader(self, device=None):
            """The training stream; ``device`` (default: the trainer's) only for ``windows_on_device``."""
            rank, world = 0, 1
            if getattr(self, "trainer", None) is not None:
                rank, world = self.trainer.global_rank, self.trainer.world_size
                self.start_step = max(self.start_step, self.trainer.global_step)
                device = self.trainer.strategy.root_device if device is None else device
            if self.windows_on_device:
                device = torch.device("cpu" if device is None else device)
                if self._device_windows is None or self._device_windows.device != device:
                    self._device_windows = DeviceWindows(self.train_windows, device)
                return DeviceStepBatches(self._device_windows, self.batch_size, self.seed, self.start_step, rank, world)
            stream = StepBatches(self.train_windows, self.batch_size, self.seed, self.start_step, rank, world)
            return DataLoader(stream, batch_size=None, num_workers=self.num_workers,
                              persistent_workers=self.num_workers > 0, pin_memory=torch.cuda.is_available())

        def _eval_loader(self, windows: WindowDataset):
            n = len(windows) if self.num_eval_windows is None else min(len(windows), int(self.num_eval_windows))
            picks = np.unique(np.round(np.linspace(0, len(windows) - 1, n)).astype(int)).tolist()  # spread over the split
            subset = torch.utils.data.Subset(windows, picks)
            return DataLoader(subset, batch_size=1, collate_fn=collate, num_workers=0)

        def val_dataloader(self):
            return self._eval_loader(self.valid_windows)

        def test_dataloader(self):
            return self._eval_loader(WindowDataset(self.path, "test", self.input_seq_length, self.rollout_steps, self.info))

    globals()["WindowDataModule"] = WindowDataModule
    return WindowDataModule


def __getattr__(name):
    if name == "WindowDataModule":
        return _datamodule_class()
    raise AttributeError(name)


__all__ = ["FLUID", "SOLID_WALL", "MOVING_WALL", "RIGID_BODY", "PAD", "DEVICE_KEYS", "DatasetInfo", "load_info", "split_shape",
           "ExternalForce", "WindowDataset", "StepBatches", "DeviceWindows", "DeviceStepBatches", "WindowDataModule", "collate", "kinematic_mask", "case_name"]
