"""Output files: the HDF5 trajectory (LagrangeBench layout), its XDMF index for ParaView, and CSV
tables. Every file records the package version, the git commit and the resolved config.

trajectory.h5
  /00000/position       (frames, N, dim) float32, gzip    m
  /00000/velocity       (frames, N, dim) float32, gzip    m/s
  /00000/density        (frames, N)      float32, gzip    kg/m^3
  /00000/pressure       (frames, N)      float32, gzip    Pa
  /00000/time           (frames,)        float64          s
  /00000/particle_type  (N,)             int32            FLUID 0, SOLID_WALL 1
  attributes (file):     dx, h, dim, scene, config (YAML), version, git_commit
While a run writes, the datasets are preallocated (contiguous) to the planned number of frames
and attribute ``num_frames`` counts the complete ones (bumped after each frame's data is on disk);
a run killed mid-way leaves every complete frame readable (see TrajectoryWriter). At the end of a
run (or a stop) the file is rewritten to exactly ``num_frames`` frames, chunked and gzip-compressed.
CSV rows are appended with one write each; a torn last row (a kill mid-write) is skipped on read.
"""
from __future__ import annotations

import csv
import json
import io
import os
import subprocess
from pathlib import Path

import h5py
import numpy as np

from . import __version__
from .errors import ConfigError

GROUP = "00000"


def git_commit() -> str:
    """The git commit of the torchsph source tree ('unknown' outside a checkout)."""
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(__file__).parent, capture_output=True,
                             text=True, timeout=5)
        return out.stdout.strip() or "unknown"
    except Exception:
        return "unknown"


def provenance(config_yaml: str) -> dict:
    return {"version": __version__, "git_commit": git_commit(), "config": config_yaml}


def atomic_write_text(path: Path, text: str) -> None:
    """Write a text file via a temporary name and an atomic rename."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def write_report(report, text: str, records) -> Path:
    """A benchmark or validation report: print ``text`` and write it to ``report``.md and
    ``records`` to ``report``.json (atomically, folders made); returns the report path."""
    print(text)
    rep = Path(report)
    rep.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(rep.with_suffix(".md"), text)
    atomic_write_text(rep.with_suffix(".json"), json.dumps(records, indent=1))
    return rep


def fsync_path(path: Path) -> None:
    """fsync a file (and its folder, so that a rename is durable too)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
    try:
        dfd = os.open(Path(path).parent, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(dfd)
    except OSError:
        pass
    finally:
        os.close(dfd)


class TrajectoryError(ConfigError):
    """A trajectory file that cannot be continued (one line for the user)."""


class TrajectoryWriter:
    """Appends frames to trajectory.h5 and keeps trajectory.xdmf in step with it.

    Crash safety (a SIGKILL at any moment leaves every complete frame readable): while the run
    goes, the datasets are *contiguous and preallocated* to ``capacity`` frames, so writing frame k
    only writes the bytes of frame k into space reserved at creation; no chunk index, dataspace or
    free-space metadata ever changes. The file is opened and closed around each frame; the frame
    count (attribute ``num_frames``, modified in place) is bumped in a second open/close after the
    frame's data is on disk. Readers use ``num_frames`` (``read_trajectory`` does). Every step that
    does change the layout (creation, continuing a file on resume, and ``finalize`` which shrinks the
    datasets to exactly ``num_frames`` frames, chunked and gzip-compressed) writes a new file under a
    temporary name, fsyncs it and renames it over the old one.
    """

    FIELDS = (("position", True), ("velocity", True), ("density", False), ("pressure", False))

    def __init__(self, path: Path, particle_type: np.ndarray, dim: int, attrs: dict, capacity: int = 1,
                 keep_frames: int | None = None, source: Path | None = None):
        """New file (``keep_frames`` None), or continue ``source`` (default ``path``) keeping its first
        ``keep_frames`` frames (resume)."""
        self.path = Path(path)
        self.n = int(particle_type.shape[0])
        self.dim = dim
        self.attrs = dict(attrs)
        self.particle_type = particle_type.astype(np.int32)
        self.capacity = max(int(capacity), 1, keep_frames or 0)
        self.frames = 0
        if keep_frames is None:
            self._rebuild(None, 0, self.capacity, compact=False)
        else:
            self._rebuild(Path(source or path), keep_frames, self.capacity, compact=False)
        self.write_xdmf()

    # -- layout changes: always a new file, fsync, rename -----------------------------------
    def _rebuild(self, source: Path | None, frames: int, capacity: int, compact: bool) -> None:
        tmp = self.path.with_name(self.path.name + ".tmp")
        src = None
        if source is not None:
            try:
                src = h5py.File(source, "r")
                have = int(src.attrs.get("num_frames", src[GROUP]["time"].shape[0]))
                sg = src[GROUP]
                if sg["position"].shape[1:] != (self.n, self.dim):
                    raise TrajectoryError(f"{source} holds {sg['position'].shape[1]} particles in "
                                          f"{sg['position'].shape[2]}D, this run has {self.n} in {self.dim}D")
            except TrajectoryError:
                if src is not None:
                    src.close()
                raise
            except (OSError, KeyError, IndexError, ValueError) as err:
                if src is not None:
                    src.close()
                raise TrajectoryError(f"cannot continue {source}: not a readable torchsph trajectory ({err})") from err
            if have < frames:
                src.close()
                raise TrajectoryError(f"{source} holds {have} frame(s), fewer than the {frames} of the checkpoint")
        try:
            with h5py.File(tmp, "w") as f:
                for k, v in self.attrs.items():
                    f.attrs[k] = v
                f.attrs["num_frames"] = np.int64(frames)
                g = f.create_group(GROUP)
                g.create_dataset("particle_type", data=self.particle_type)
                rows = frames if compact else capacity
                for name, vec in self.FIELDS:
                    shape = (rows, self.n, self.dim) if vec else (rows, self.n)
                    if compact:
                        g.create_dataset(name, shape=shape, dtype="f4", chunks=(1,) + shape[1:] if rows else None,
                                         compression="gzip" if rows else None, compression_opts=1 if rows else None)
                    else:
                        self._contiguous(g, name, shape, "f4")
                if compact:
                    g.create_dataset("time", shape=(rows,), dtype="f8")
                else:
                    self._contiguous(g, "time", (rows,), "f8")
                if src is not None:
                    sg = src[GROUP]
                    for k in range(frames):
                        for name, _ in self.FIELDS:
                            g[name][k] = sg[name][k]
                    if frames:
                        g["time"][:frames] = sg["time"][:frames]
        finally:
            if src is not None:
                src.close()
        fsync_path(tmp)
        os.replace(tmp, self.path)
        fsync_path(self.path)
        self.frames = frames
        self.capacity = rows

    @staticmethod
    def _contiguous(g, name, shape, dtype):
        """A contiguous dataset with all its space allocated now and never written as fill."""
        tid = h5py.h5t.py_create(np.dtype(dtype))
        space = h5py.h5s.create_simple(shape)
        dcpl = h5py.h5p.create(h5py.h5p.DATASET_CREATE)
        dcpl.set_layout(h5py.h5d.CONTIGUOUS)
        dcpl.set_alloc_time(h5py.h5d.ALLOC_TIME_EARLY)
        dcpl.set_fill_time(h5py.h5d.FILL_TIME_NEVER)
        h5py.h5d.create(g.id, name.encode(), tid, space, dcpl=dcpl)

    # -- frames ------------------------------------------------------------------------------
    def append(self, t: float, pos: np.ndarray, vel: np.ndarray, rho: np.ndarray, p: np.ndarray) -> None:
        k = self.frames
        if k >= self.capacity:  # more frames than planned (rare): a larger copy first
            self._rebuild(self.path, k, max(2 * self.capacity, k + 1), compact=False)
        data = {"position": pos, "velocity": vel, "density": rho, "pressure": p}
        # no HDF5 file lock: a reader (ParaView, h5py) holding the file open must not stop the run;
        # appends change no metadata, so a reader sees every counted frame consistently
        with h5py.File(self.path, "r+", locking=False) as f:  # 1: the frame's bytes, in reserved space
            g = f[GROUP]
            for name, _ in self.FIELDS:
                g[name][k] = np.asarray(data[name], dtype=np.float32)
            g["time"][k] = t
        with h5py.File(self.path, "r+", locking=False) as f:  # 2: then the count, modified in place
            f.attrs.modify("num_frames", np.int64(k + 1))
        self.frames = k + 1
        self.write_xdmf()

    def truncate(self, frames: int) -> None:
        """Keep only the first ``frames`` frames."""
        self._rebuild(self.path, frames, self.capacity, compact=False)
        self.write_xdmf()

    def finalize(self) -> None:
        """Shrink the file to exactly ``num_frames`` frames (chunked, gzip), via copy and rename."""
        if self.capacity != self.frames:
            self._rebuild(self.path, self.frames, self.frames, compact=True)
            self.write_xdmf()

    def write_xdmf(self) -> None:
        with h5py.File(self.path, "r", locking=False) as f:
            times = f[GROUP]["time"][: self.frames]
        write_xdmf(self.path, times, self.n, self.dim, rows=self.capacity)


def write_xdmf(h5path: Path, times, n: int, dim: int, rows: int | None = None) -> None:
    """XDMF 3 temporal collection pointing into trajectory.h5 (ParaView: open the .xdmf);
    ``rows``: the datasets' length in frames (>= len(times) while a run writes)."""
    rows = len(times) if rows is None else rows
    h5name = Path(h5path).name
    geom = "XY" if dim == 2 else "XYZ"
    steps = []
    for k, t in enumerate(times):
        def slab(name, comps):
            dims = f"{n} {comps}" if comps > 1 else f"{n}"
            start = f"{k} 0 0" if comps > 1 else f"{k} 0"
            stride = "1 1 1" if comps > 1 else "1 1"
            count = f"1 {n} {comps}" if comps > 1 else f"1 {n}"
            full = f"{rows} {n} {comps}" if comps > 1 else f"{rows} {n}"
            return (f'<DataItem ItemType="HyperSlab" Dimensions="{dims}" Type="HyperSlab">'
                    f'<DataItem Dimensions="3 {3 if comps > 1 else 2}" Format="XML">{start} {stride} {count}</DataItem>'
                    f'<DataItem Dimensions="{full}" NumberType="Float" Precision="4" Format="HDF">'
                    f'{h5name}:/{GROUP}/{name}</DataItem></DataItem>')

        attrs = "".join(
            f'<Attribute Name="{name}" AttributeType="{"Vector" if c > 1 else "Scalar"}" Center="Node">{slab(name, c)}</Attribute>'
            for name, c in (("velocity", dim), ("density", 1), ("pressure", 1)))
        ptype = (f'<Attribute Name="particle_type" AttributeType="Scalar" Center="Node">'
                 f'<DataItem Dimensions="{n}" NumberType="Int" Format="HDF">{h5name}:/{GROUP}/particle_type</DataItem></Attribute>')
        steps.append(f'<Grid Name="frame{k}" GridType="Uniform"><Time Value="{t:.9g}"/>'
                     f'<Topology TopologyType="Polyvertex" NumberOfElements="{n}"/>'
                     f'<Geometry GeometryType="{geom}">{slab("position", dim)}</Geometry>{attrs}{ptype}</Grid>')
    text = ('<?xml version="1.0" ?>\n<Xdmf Version="3.0"><Domain>'
            '<Grid Name="trajectory" GridType="Collection" CollectionType="Temporal">'
            + "\n".join(steps) + "</Grid></Domain></Xdmf>\n")
    atomic_write_text(Path(h5path).with_suffix(".xdmf"), text)


class CSVWriter:
    """Appends rows to a CSV file, each row one ``write`` to a file opened for appending; a header
    is written once. On resume the existing rows are kept (the first ``keep_rows`` of them, and /
    or those for which ``keep(row)`` is true), rewritten under a temporary name and renamed."""

    def __init__(self, path: Path, columns: list[str], resume: bool = False, keep_rows: int | None = None,
                 keep=None, source: Path | None = None):
        self.path = Path(path)
        self.columns = list(columns)
        if resume:
            src = Path(source or path)
            rows = read_csv_rows(src) if src.exists() else []
            if keep_rows is not None:
                if len(rows) < keep_rows:
                    raise TrajectoryError(f"{src} holds {len(rows)} row(s), fewer than the {keep_rows} of the checkpoint")
                rows = rows[:keep_rows]
            if keep is not None:
                rows = [r for r in rows if keep(r)]
            self._rewrite(rows)
        else:
            self._rewrite([])

    def _rewrite(self, rows):
        tmp = self.path.with_name(self.path.name + ".tmp")
        with open(tmp, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(self.columns)
            for r in rows:
                w.writerow([r.get(c, "") for c in self.columns])
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, self.path)

    def append(self, row: dict) -> None:
        buf = io.StringIO()
        csv.writer(buf).writerow([_fmt(row[c]) for c in self.columns])
        fd = os.open(self.path, os.O_WRONLY | os.O_APPEND)
        try:
            os.write(fd, buf.getvalue().encode())
        finally:
            os.close(fd)


def _fmt(v):
    return f"{v:.10g}" if isinstance(v, float) else v


def read_csv_rows(path: Path) -> list[dict]:
    """The complete rows of a CSV (a torn last row, left by a kill mid-write, is dropped)."""
    with open(path, newline="") as f:
        text = f.read()
    if text and not text.endswith("\n"):
        text = text[: text.rfind("\n") + 1]
    rows = list(csv.DictReader(text.splitlines()))
    return [r for r in rows if None not in r and None not in r.values()]


def read_table(path: Path) -> dict[str, np.ndarray]:
    """A CSV written by torchsph as a dict of float arrays."""
    rows = read_csv_rows(path)
    if not rows:
        return {}
    return {k: np.array([float(r[k]) for r in rows]) for k in rows[0]}


def read_trajectory(path: Path) -> dict:
    """The trajectory as numpy arrays (frames recorded in ``num_frames`` only)."""
    with h5py.File(path, "r") as f:
        n = int(f.attrs.get("num_frames", f[GROUP]["time"].shape[0]))
        g = f[GROUP]
        out = {k: g[k][:n] for k in ("position", "velocity", "density", "pressure", "time")}
        out["particle_type"] = g["particle_type"][:]
        out["attrs"] = dict(f.attrs)
    return out
