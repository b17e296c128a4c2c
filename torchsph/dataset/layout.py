"""The files of a dataset folder (LagrangeBench v0.2.0 layout, plus torchsph's work files).

    OUTPUT_DIR/
      {2D|3D}_{CASE}_{N}_{num_frames}f_{recipe}/     the dataset folder (LagrangeBench takes the case
        dataset.json                                  from the name's ``(?:2D|3D)_[A-Z]{3}``)
        train.h5, valid.h5, test.h5, metadata.json [, force.py]      written by the merge
        work/traj_{slot:05d}.h5                       one finished trajectory (``write_trajectory``)
        work/failed_{slot:05d}_seed{seed}.json        a seed that blew up, and why

A split file holds one group per trajectory, ``00000``, ``00001``, ... (in the split's order):

    position       (T, N, dim)  float32, gzip    m
    particle_type  (N,)         int32            FLUID 0, SOLID_WALL 1 (LagrangeBench numbering)
    velocity       (T, N, dim)  float32, gzip    m/s (the solver's, not a difference of positions)  (these three
    density        (T, N)       float32, gzip    kg/m^3                                               only when
    pressure       (T, N)       float32, gzip    Pa                                                   dataset.fields
                                                                                                      names them)
    time           (T,)         float64          s, t_k = k frame_dt exactly
    max_speed      (T,)         float64          m/s, the largest fluid speed of the frame (a member's
                                                 own diagnostic, also when it ran in a batch)
    retired_frame  (N,)         int32            the frame from which a particle is retired (it left
                                                 through a "retire" side: written at the point where
                                                 it left, with zero velocity, from that frame on;
                                                 torchsph.outflow); -1: never. Readers that do not
                                                 know it (LagrangeBench's) see N valid particles
    attributes: seed, slot, params (JSON of the drawn parameters), steps, wall_s

A work file holds the same datasets, compressed the same way (one chunk per frame, so that the
merge copies the chunks as they are), ``moments`` (4, dim) float64 (the trajectory's
normalisation moments, torchsph.dataset.stats.moments of its stored positions, so that the merge
needs not read the positions again), and attributes slot, split, index, seed, params,
replaced_seeds, steps, wall_s, batch_size, device, config_hash. Every file is written under a
temporary name (``*.tmp-<host>-<pid>``) and renamed when complete, so a killed job leaves no partial
file under a final name; temporary files are ignored and removed by the next run.

Position alone is the LagrangeBench layout, and the default (100 x 401 frames x 5,570 particles of
``dam_break_2d`` are 1.8 GB of float32 positions); ``dataset.fields=[velocity,density,pressure]``
adds the solver's own fields (3 times the volume, and the time to compress and write it).
"""
from __future__ import annotations

import json
import os
import socket
from pathlib import Path

import h5py
import numpy as np

WORK = "work"
SPLIT_FILES = {"train": "train.h5", "valid": "valid.h5", "test": "test.h5"}
DATASET_JSON = "dataset.json"
METADATA = "metadata.json"
FIELDS = ("position", "velocity", "density", "pressure")
OPTIONAL_FIELDS = FIELDS[1:]  # dataset.fields chooses among these; position is always written


def folder_name(dim: int, case: str, n: int, num_frames: int, recipe: str) -> str:
    return f"{dim}D_{case}_{n}_{num_frames}f_{recipe}"


def work_path(root: Path, slot: int) -> Path:
    return Path(root) / WORK / f"traj_{slot:05d}.h5"


def failed_path(root: Path, slot: int, seed: int) -> Path:
    return Path(root) / WORK / f"failed_{slot:05d}_seed{seed}.json"


HOST = socket.gethostname().replace("-", "_")


def tmp_name(path: Path) -> Path:
    """``<name>.tmp-<host>-<pid>``: unique per process, also across the machines of a cluster."""
    return path.with_name(f"{path.name}.tmp-{HOST}-{os.getpid()}")


def atomic_json(path: Path, obj) -> None:
    path = Path(path)
    tmp = tmp_name(path)
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=1, sort_keys=False, default=str)
        f.write("\n")
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def remove_stale_temporaries(folder: Path) -> int:
    """Delete this machine's ``*.tmp-<host>-<pid>`` files whose process is gone (a killed job's
    leftovers); another machine's are left alone (they are never read: only final names are)."""
    n = 0
    for p in Path(folder).glob("*.tmp-*"):
        try:
            host, pid = p.name.rsplit(".tmp-", 1)[1].rsplit("-", 1)
            pid = int(pid)
        except ValueError:
            continue
        if host != HOST:
            continue
        try:
            os.kill(pid, 0)
            alive = pid != os.getpid()
        except (ProcessLookupError, PermissionError):
            alive = False
        if not alive:
            p.unlink(missing_ok=True)
            n += 1
    return n


class TrajectoryWriter:
    """Writes one trajectory frame by frame into a temporary file; ``commit`` renames it."""

    def __init__(self, path: Path, num_frames: int, particle_type: np.ndarray, dim: int, attrs: dict,
                 compression: int | None = None, fields=OPTIONAL_FIELDS):
        """``compression``: gzip level of the fields (with shuffle, one chunk per frame, the split
        files' layout, so that the merge copies the chunks as they are, compressed in the calling
        thread); None: uncompressed. ``fields``: the per-frame fields written beside position
        (among OPTIONAL_FIELDS)."""
        self.path = Path(path)
        self.tmp = tmp_name(self.path)
        self.f = h5py.File(self.tmp, "w")
        n = int(particle_type.shape[0])
        self.fluid = np.asarray(particle_type) == 0
        self.compression = compression
        self.names = ("position",) + tuple(f for f in OPTIONAL_FIELDS if f in set(fields))
        self.f.create_dataset("particle_type", data=particle_type.astype(np.int32))
        filters = {} if compression is None else {"compression": "gzip", "compression_opts": int(compression),
                                                   "shuffle": True}
        self.d = {}
        for name in self.names:
            shape = (num_frames, n, dim) if name in ("position", "velocity") else (num_frames, n)
            self.d[name] = self.f.create_dataset(name, shape, dtype=np.float32,
                                                 chunks=(1,) + shape[1:] if filters else None, **filters)
        self.time = self.f.create_dataset("time", (num_frames,), dtype=np.float64)
        self.max_speed = self.f.create_dataset("max_speed", (num_frames,), dtype=np.float64)
        for k, v in attrs.items():
            self.f.attrs[k] = v
        self.frames = 0

    def frame(self, k: int, t: float, pos, vel, rho, p) -> None:
        for name, a in zip(FIELDS, (pos, vel, rho, p)):
            if name in self.d:
                self.d[name][k] = a
        self.time[k] = t
        self.max_speed[k] = float(np.sqrt((np.asarray(vel, np.float64) ** 2).sum(-1)[self.fluid].max()))
        self.frames = k + 1

    def write_frames(self, times, pos, vel, rho, p) -> None:
        """Every frame at once: times (T,), pos and vel (T, n, dim), rho and p (T, n)."""
        self.put(0, self.encode(pos, vel, rho, p))
        self.series(times, self.max_speeds(vel))

    def encode(self, pos, vel, rho, p) -> dict:
        """Frames (t, n, ...) of the fields this file holds, as it stores them, without an HDF5 call
        (threads may encode at once): {name: [one compressed chunk per frame]}, or {name: float32
        array} uncompressed."""
        out = {}
        for name, a in zip(FIELDS, (pos, vel, rho, p)):
            if name in self.d:
                a = np.asarray(a, np.float32)
                out[name] = a if self.compression is None else [compress_chunk(f, self.compression) for f in a]
        return out

    def put(self, k0: int, encoded: dict) -> None:
        """``encode``'s frames into the file as frames k0, k0 + 1, ..."""
        for name, data in encoded.items():
            ds = self.d[name]
            if self.compression is None:
                ds[k0:k0 + len(data)] = data
                continue
            zero = (0,) * (ds.ndim - 1)
            for i, chunk in enumerate(data):
                ds.id.write_direct_chunk((k0 + i,) + zero, chunk)

    def max_speeds(self, vel) -> np.ndarray:
        """(t,) float64: the largest fluid speed of each frame of vel (t, n, dim), m/s."""
        return max_speed(vel[:, self.fluid])

    def series(self, times, max_speed) -> None:
        """time and max_speed (T,) of frames 0 .. T - 1, the frames written."""
        T = len(times)
        self.time[:T] = times
        self.max_speed[:T] = max_speed
        self.frames = T

    def commit(self, retired_frame=None, moments=None, publish: bool = True, **attrs) -> Path:
        """Close the file (``retired_frame`` (N,), ``moments`` (4, dim) and ``attrs`` added), and
        with ``publish`` make it durable under its final name; ``publish=False`` leaves that to
        ``publish()`` (so that a batch's files are synced in parallel)."""
        n = self.d["position"].shape[1]
        rf = np.full(n, -1, np.int32) if retired_frame is None else np.asarray(retired_frame, np.int32)
        self.f.create_dataset("retired_frame", data=rf)
        if moments is not None:
            self.f.create_dataset("moments", data=np.asarray(moments, np.float64))
        self.f.attrs["retired"] = int((rf >= 0).sum())
        for k, v in attrs.items():
            self.f.attrs[k] = v
        self.f.attrs["num_frames"] = self.frames
        self.f.close()
        return self.publish() if publish else self.tmp

    def publish(self) -> Path:
        """fsync the closed temporary file and rename it to its final name."""
        with open(self.tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(self.tmp, self.path)
        return self.path

    def abort(self) -> None:
        try:
            self.f.close()
        except Exception:  # pragma: no cover - already closed
            pass
        self.tmp.unlink(missing_ok=True)


def read_attrs(path: Path) -> dict:
    with h5py.File(path, "r") as f:
        return {k: (v.item() if hasattr(v, "item") else v) for k, v in f.attrs.items()}


def read_moments(path: Path) -> np.ndarray | None:
    """The ``moments`` (4, dim) a work file was written with, or None (a file without them)."""
    with h5py.File(path, "r") as f:
        return f["moments"][()] if "moments" in f else None


def read_positions(path: Path, group: str | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(position (T, N, dim), particle_type (N,)) of a work file, or of ``group`` in a split file."""
    with h5py.File(path, "r") as f:
        g = f if group is None else f[group]
        return g["position"][()], g["particle_type"][()]


def max_speed(vel_fluid) -> np.ndarray:
    """(t,) float64: the largest speed (m/s) of each frame of fluid velocities (t, n_fluid, dim)."""
    speed = np.sqrt((np.asarray(vel_fluid, np.float64) ** 2).sum(-1))
    return speed.max(1) if speed.size else np.zeros(len(vel_fluid))


def _shuffled(a: np.ndarray) -> np.ndarray:
    """The bytes of ``a`` as HDF5's shuffle filter orders them (byte 0 of every element, then byte
    1, ...), as a contiguous uint8 array (numpy copies it without the GIL)."""
    a = np.ascontiguousarray(a)
    return np.ascontiguousarray(a.view(np.uint8).reshape(-1, a.dtype.itemsize).T)


def compress_chunk(frame: np.ndarray, level: int) -> bytes:
    """One chunk as HDF5's shuffle and gzip filters (at ``level``) write it (zlib releases the GIL)."""
    import zlib

    return zlib.compress(_shuffled(frame), level)


def _write_chunks(ds, a: np.ndarray, compression: int, pool) -> None:
    """Frames ``a`` (T, ...) into ``ds`` (gzip with shuffle, one chunk per frame), the chunks
    compressed by the thread pool (None: in this thread) and written as they are: the same bytes
    h5py's filters would write."""
    zero = (0,) * (a.ndim - 1)
    chunks = (map if pool is None else pool.map)(lambda f: compress_chunk(f, compression), a)
    for k, data in enumerate(chunks):
        ds.id.write_direct_chunk((k,) + zero, data)


def _write_chunked(g, name: str, src, compression: int, pool) -> None:
    """Dataset ``name`` of group ``g`` from ``src`` (an h5py dataset of a work file): gzip level
    ``compression`` with shuffle, one chunk per frame. A source stored that way already has its
    chunks copied as they are; any other is compressed (in parallel with a thread pool)."""
    shape = src.shape
    ds = g.create_dataset(name, shape=shape, dtype=src.dtype, compression="gzip", compression_opts=compression,
                          chunks=(1,) + shape[1:], shuffle=True)
    zero = (0,) * (len(shape) - 1)
    if src.chunks == (1,) + shape[1:] and src.compression == "gzip" and src.compression_opts == compression \
            and src.shuffle:
        for k in range(shape[0]):
            mask, data = src.id.read_direct_chunk((k,) + zero)
            ds.id.write_direct_chunk((k,) + zero, data, mask)
        return
    a = src[()]
    if pool is None:
        ds[...] = a
    else:
        _write_chunks(ds, a, compression, pool)


def write_split(path: Path, sources: list[Path], compression: int = 1, workers: int = 1) -> None:
    """A split file from work files (group i = sources[i]), atomically; ``workers`` threads
    compress the chunks."""
    from concurrent.futures import ThreadPoolExecutor

    path = Path(path)
    tmp = tmp_name(path)
    pool = ThreadPoolExecutor(workers) if workers > 1 else None
    try:
        with h5py.File(tmp, "w") as out:
            for i, src in enumerate(sources):
                g = out.create_group(f"{i:05d}")
                with h5py.File(src, "r") as f:
                    for name in FIELDS:
                        if name in f:
                            _write_chunked(g, name, f[name], compression, pool)
                    g.create_dataset("particle_type", data=f["particle_type"][()].astype(np.int32))
                    for name in ("time", "max_speed", "retired_frame"):
                        if name in f:
                            g.create_dataset(name, data=f[name][()])
                    for k in ("seed", "slot", "params", "steps", "wall_s", "replaced_seeds", "retired"):
                        if k in f.attrs:
                            g.attrs[k] = f.attrs[k]
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    finally:
        if pool is not None:
            pool.shutdown()
        tmp.unlink(missing_ok=True)


FORCE_PY = '''"""External force per unit mass on a particle at r: gravity, {g} m/s^2 along -{axis}, in the
dataset's units (m per frame^2, frames {frame_dt} s apart: g frame_dt^2 = {g_frame}), the units of
the accelerations a model learns (differences of displacements per frame).

LagrangeBench imports this file for cases with gravity (``force_fn(r)``, r: one particle's position
(dim,), returning (dim,)); torchsph's loader reads it too. jax.numpy where installed, else numpy.
"""
try:
    import jax.numpy as np
except ImportError:  # pragma: no cover - without JAX
    import numpy as np


def force_fn(r):
    return np.array({vector})
'''


def force_py(dim: int, g: float, frame_dt: float) -> str:
    """force.py of a case with gravity g (m/s^2) along -(last axis), in m per frame^2."""
    vec = [0.0] * dim
    vec[-1] = -float(g) * float(frame_dt) ** 2
    return FORCE_PY.format(g=g, axis="xyz"[dim - 1], frame_dt=frame_dt, g_frame=repr(-vec[-1]), vector=repr(vec))
