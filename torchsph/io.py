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
Frames are appended and flushed one at a time, so a run stopped mid-way leaves every complete
frame readable; the frame count is attribute ``num_frames`` (written after each frame's data).
"""
from __future__ import annotations

import csv
import os
import subprocess
from pathlib import Path

import h5py
import numpy as np

from . import __version__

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


class TrajectoryWriter:
    """Appends frames to trajectory.h5 (opened and closed around every frame, so the file is
    consistent between frames) and keeps trajectory.xdmf in step with it."""

    FIELDS = (("position", True), ("velocity", True), ("density", False), ("pressure", False))

    def __init__(self, path: Path, particle_type: np.ndarray, dim: int, attrs: dict, resume: bool = False):
        self.path = Path(path)
        self.n = int(particle_type.shape[0])
        self.dim = dim
        if resume and self.path.exists():
            with h5py.File(self.path, "r") as f:
                self.frames = int(f.attrs.get("num_frames", 0))
            return
        with h5py.File(self.path, "w") as f:
            for k, v in attrs.items():
                f.attrs[k] = v
            f.attrs["num_frames"] = 0
            g = f.create_group(GROUP)
            g.create_dataset("particle_type", data=particle_type.astype(np.int32))
            for name, vec in self.FIELDS:
                shape = (0, self.n, dim) if vec else (0, self.n)
                g.create_dataset(name, shape=shape, maxshape=(None,) + shape[1:], dtype="f4",
                                 chunks=(1,) + shape[1:], compression="gzip", compression_opts=1)
            g.create_dataset("time", shape=(0,), maxshape=(None,), dtype="f8", chunks=(1024,))
        self.frames = 0

    def append(self, t: float, pos: np.ndarray, vel: np.ndarray, rho: np.ndarray, p: np.ndarray) -> None:
        data = {"position": pos, "velocity": vel, "density": rho, "pressure": p}
        with h5py.File(self.path, "a") as f:
            g = f[GROUP]
            k = self.frames
            # drop frames beyond the recorded count (left by a run killed mid-frame, or a resume)
            for name, _ in self.FIELDS:
                ds = g[name]
                ds.resize(k + 1, axis=0)
                ds[k] = data[name].astype(np.float32)
            g["time"].resize(k + 1, axis=0)
            g["time"][k] = t
            f.attrs["num_frames"] = k + 1
        self.frames = k + 1
        self.write_xdmf()

    def truncate(self, frames: int) -> None:
        """Keep only the first ``frames`` frames (used on resume)."""
        with h5py.File(self.path, "a") as f:
            g = f[GROUP]
            for name, _ in self.FIELDS:
                g[name].resize(frames, axis=0)
            g["time"].resize(frames, axis=0)
            f.attrs["num_frames"] = frames
        self.frames = frames
        self.write_xdmf()

    def write_xdmf(self) -> None:
        with h5py.File(self.path, "r") as f:
            times = f[GROUP]["time"][: self.frames]
        write_xdmf(self.path, times, self.n, self.dim)


def write_xdmf(h5path: Path, times, n: int, dim: int) -> None:
    """XDMF 3 temporal collection pointing into trajectory.h5 (ParaView: open the .xdmf)."""
    h5name = Path(h5path).name
    geom = "XY" if dim == 2 else "XYZ"
    steps = []
    for k, t in enumerate(times):
        def slab(name, comps):
            dims = f"{n} {comps}" if comps > 1 else f"{n}"
            start = f"{k} 0 0" if comps > 1 else f"{k} 0"
            stride = "1 1 1" if comps > 1 else "1 1"
            count = f"1 {n} {comps}" if comps > 1 else f"1 {n}"
            full = f"{len(times)} {n} {comps}" if comps > 1 else f"{len(times)} {n}"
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
    """Appends rows to a CSV file (flushed per row); a header is written once."""

    def __init__(self, path: Path, columns: list[str], resume: bool = False, keep_rows: int | None = None):
        self.path = Path(path)
        self.columns = list(columns)
        if resume and self.path.exists():
            rows = read_csv_rows(self.path)
            if keep_rows is not None:
                rows = rows[:keep_rows]
            self._rewrite(rows)
        else:
            self._rewrite([])

    def _rewrite(self, rows):
        tmp = self.path.with_name(self.path.name + ".tmp")
        with open(tmp, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(self.columns)
            for r in rows:
                w.writerow([r[c] for c in self.columns])
        os.replace(tmp, self.path)

    def append(self, row: dict) -> None:
        with open(self.path, "a", newline="") as f:
            csv.writer(f).writerow([_fmt(row[c]) for c in self.columns])


def _fmt(v):
    return f"{v:.10g}" if isinstance(v, float) else v


def read_csv_rows(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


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
