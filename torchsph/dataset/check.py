"""``python -m torchsph.dataset.check DIR``: validate a dataset folder in the LagrangeBench layout.

Checks, in order (the first failure is printed as one line, exit status 1; a folder that cannot be
read at all gives 2):
  * the folder name carries ``(?:2D|3D)_[A-Z]{3}`` and its dimension matches ``metadata.json``;
  * metadata.json has every key LagrangeBench reads (``REQUIRED``), dt * write_every > 0;
  * force.py defines ``force_fn`` when the metadata gives gravity (or the case is DAM);
  * every split file with trajectories holds groups ``00000``, ``00001``, ... (as many as the
    metadata's num_trajs_*), each with ``position`` (T, N, dim) float32 and ``particle_type`` (N,)
    int32 with values in {-1, 0, 1, 2, 3}; N = num_particles_max (or padded with -1 to it), T equal
    within a split and equal to the metadata's sequence length; positions finite;
  * the statistics recomputed from the positions (``torchsph.dataset.stats``) agree with the
    metadata's vel/acc mean and std (each trajectory read once, in parallel processes, also for
    the finite-position check).
It draws ``check.png`` meanwhile, in one more process (``--png PATH`` to put it elsewhere,
``--no-png`` to skip; written only for a valid dataset): up to three training trajectories at four
times, and histograms of the normalised velocities and accelerations.
Exit status 0 on a valid dataset, with one summary line.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import sys
from pathlib import Path

import h5py
import numpy as np

from .stats import combine, compare, default_workers, displacements, moments

REQUIRED = ("dim", "dx", "dt", "write_every", "bounds", "periodic_boundary_conditions", "default_connectivity_radius",
            "num_particles_max", "vel_mean", "vel_std", "acc_mean", "acc_std", "sequence_length_train",
            "sequence_length_test", "num_trajs_train", "num_trajs_test")
SPLITS = {"train": ("num_trajs_train", "sequence_length_train"), "valid": ("num_trajs_valid", "sequence_length_test"),
          "test": ("num_trajs_test", "sequence_length_test")}
TYPES = {-1, 0, 1, 2, 3}


class DatasetInvalid(Exception):
    """The dataset breaks the contract; the message is one line."""


def _groups(f: h5py.File) -> list[str]:
    return sorted(f.keys())


def read_group(item) -> tuple[np.ndarray, np.ndarray]:
    """(position, particle_type) of ``item`` = (split file, group)."""
    path, g = item
    with h5py.File(path, "r") as f:
        return f[g]["position"][()], f[g]["particle_type"][()]


def _inspect(args):
    """(moments (4, d), or None where a position is NaN or infinite) of one trajectory."""
    item, bounds, periodic = args
    pos, pt = read_group(item)
    if not np.isfinite(pos).all():
        return None
    return moments(pos, pt, bounds=bounds, periodic=periodic)


def _picture(args) -> Path:
    root, result, png = args
    return draw(root, result, png)


def inspect_all(items: list, bounds, periodic, workers: int = 1, picture=None) -> list:
    """The moments of every trajectory, each read once (in ``workers`` processes); a trajectory
    with a NaN or infinite position is a DatasetInvalid naming it. ``picture``: the arguments of
    ``draw`` (root, result, png), drawn meanwhile in one more process of the pool (an error of the
    drawing is raised only for data found valid)."""
    jobs = [(it, bounds, periodic) for it in items]
    drawn = None
    if workers > 1 and len(items) > 1:
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(min(workers, len(items) + (picture is not None))) as ex:
            drawn = ex.submit(_picture, picture) if picture is not None else None
            out = list(ex.map(_inspect, jobs))
            _raise_invalid(items, out)
            if drawn is not None:
                drawn.result()
        return out
    out = [_inspect(j) for j in jobs]
    _raise_invalid(items, out)
    if picture is not None:
        _picture(picture)
    return out


def _raise_invalid(items, out) -> None:
    for (path, g), mom in zip(items, out):
        if mom is None:
            raise DatasetInvalid(f"{path.name}/{g}: position holds NaN or infinite values")


def check_dataset(root: Path, png: Path | None = None) -> dict:
    """Every check of the module docstring; returns a summary dict, raises DatasetInvalid.
    ``png``: draw the picture there (``draw``, while the trajectories are inspected; written only
    for a valid dataset)."""
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"{root} is not a folder")
    m = re.search(r"(?:2D|3D)_[A-Z]{3}", root.name)
    if not m:
        raise DatasetInvalid(f"folder name {root.name!r} has no '2D_XXX' / '3D_XXX' case code (LagrangeBench reads it)")
    meta_path = root / "metadata.json"
    if not meta_path.exists():
        raise DatasetInvalid("metadata.json is missing (the merge has not run)")
    try:
        meta = json.loads(meta_path.read_text())
    except ValueError as err:
        raise DatasetInvalid(f"metadata.json is not valid JSON: {err}") from None
    missing = [k for k in REQUIRED if k not in meta]
    if missing:
        raise DatasetInvalid(f"metadata.json lacks {', '.join(missing)}")
    dim = int(meta["dim"])
    if int(root.name[m.start()]) != dim:
        raise DatasetInvalid(f"the folder name says {root.name[m.start():m.start() + 2]} but metadata.json has dim={dim}")
    for key in ("bounds", "periodic_boundary_conditions", "vel_mean", "vel_std", "acc_mean", "acc_std"):
        if len(meta[key]) != dim:
            raise DatasetInvalid(f"metadata.json {key} has {len(meta[key])} entries for dim={dim}")
    if not float(meta["dt"]) * float(meta["write_every"]) > 0:
        raise DatasetInvalid(f"metadata.json dt * write_every must be positive, got {meta['dt']} * {meta['write_every']}")
    if float(meta.get("g", 0.0) or 0.0) > 0 or root.name[m.start() + 3:m.start() + 6] == "DAM":
        fp = root / "force.py"
        if not fp.exists() or "def force_fn" not in fp.read_text():
            raise DatasetInvalid("force.py with force_fn(r) is missing (LagrangeBench needs it for cases with gravity)")
    nmax = int(meta["num_particles_max"])
    items = []
    summary = {}
    retired = 0
    for split, (count_key, len_key) in SPLITS.items():
        n_traj = int(meta.get(count_key, 0) or 0)
        path = root / f"{split}.h5"
        if n_traj == 0:
            continue
        if not path.exists():
            raise DatasetInvalid(f"{split}.h5 is missing ({count_key}={n_traj} in metadata.json)")
        with h5py.File(path, "r") as f:
            names = _groups(f)
            expect = [f"{i:05d}" for i in range(n_traj)]
            if names != expect:
                raise DatasetInvalid(f"{split}.h5 holds groups {names[:3]}{'...' if len(names) > 3 else ''} "
                                     f"({len(names)}), metadata.json says {n_traj} (00000..{n_traj - 1:05d})")
            T0 = None
            for g in names:
                where = f"{split}.h5/{g}"
                if "position" not in f[g] or "particle_type" not in f[g]:
                    raise DatasetInvalid(f"{where} lacks position or particle_type")
                pos, pt = f[g]["position"], f[g]["particle_type"]
                if pos.dtype != np.float32 or pt.dtype != np.int32:
                    raise DatasetInvalid(f"{where}: position is {pos.dtype} and particle_type {pt.dtype} "
                                         "(float32 and int32 expected)")
                if pos.ndim != 3 or pos.shape[2] != dim or pt.shape != (pos.shape[1],):
                    raise DatasetInvalid(f"{where}: position {pos.shape}, particle_type {pt.shape} (T x N x {dim}, N)")
                T, N = pos.shape[:2]
                types = set(np.unique(pt[()]).tolist())
                if not types <= TYPES:
                    raise DatasetInvalid(f"{where}: particle types {sorted(types - TYPES)} are not LagrangeBench's")
                if N > nmax or (N < nmax and -1 not in types):
                    raise DatasetInvalid(f"{where}: {N} particles, num_particles_max is {nmax} (pad with type -1)")
                if 0 not in types:
                    raise DatasetInvalid(f"{where}: no fluid particles")
                T0 = T if T0 is None else T0
                if T != T0:
                    raise DatasetInvalid(f"{split}.h5: trajectories differ in length ({T0} and {T} frames at {g})")
                if "time" in f[g]:  # torchsph's extra: frames exactly dt * write_every apart
                    gaps = np.diff(f[g]["time"][()])
                    spacing = float(meta["dt"]) * float(meta["write_every"])
                    if gaps.size and not np.allclose(gaps, spacing, rtol=1e-6, atol=0):
                        raise DatasetInvalid(f"{where}: frames are {gaps.min():.6g}..{gaps.max():.6g} s apart, "
                                             f"metadata.json dt * write_every = {spacing:.6g} s")
                items.append((path, g))
                if "retired_frame" in f[g]:
                    retired += int((f[g]["retired_frame"][()] >= 0).sum())
            if int(meta[len_key]) != T0:
                raise DatasetInvalid(f"{split}.h5 has {T0} frames per trajectory, metadata.json {len_key}={meta[len_key]}")
            if T0 < 3:
                raise DatasetInvalid(f"{split}.h5 has {T0} frames: an acceleration needs three")
            summary[split] = (n_traj, T0)
    if "train" not in summary:
        raise DatasetInvalid("no training trajectories")

    tmp = None if png is None else Path(png).with_name(f"{Path(png).stem}.tmp-{os.getpid()}{Path(png).suffix}")
    picture = None if png is None else (root, {"meta": meta, "splits": summary, "items": items}, tmp)
    try:
        found = combine(inspect_all(items, meta["bounds"], meta["periodic_boundary_conditions"], default_workers(),
                                    picture=picture))
        diff = compare(found, meta)
        if diff:
            raise DatasetInvalid(diff)
        if tmp is not None:
            os.replace(tmp, png)
    finally:
        if tmp is not None:
            tmp.unlink(missing_ok=True)
    n_traj = sum(n for n, _ in summary.values())
    replaced = meta.get("replaced_seeds", [])
    return {"meta": meta, "splits": summary, "items": items, "stats": found, "retired": retired,
            "replaced": len(replaced), "replaced_fraction": len(replaced) / max(n_traj + len(replaced), 1),
            "png": png}


def draw(root: Path, result: dict, png: Path) -> Path:
    """check.png: up to three training trajectories at four times, histograms of the normalised
    velocities and accelerations (fluid particles of those trajectories)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    meta = result["meta"]
    train = [it for it in result["items"] if it[0].name == "train.h5"]
    shown = train[:3]
    dim = int(meta["dim"])
    fig, axes = plt.subplots(len(shown) + 1, 4, figsize=(14, 3.0 * (len(shown) + 1)), squeeze=False)
    (lo0, hi0), (lo1, hi1) = meta["bounds"][0], meta["bounds"][-1]
    vs, as_ = [], []
    for r, (path, g) in enumerate(shown):
        with h5py.File(path, "r") as f:
            pos = f[g]["position"][()]
            pt = f[g]["particle_type"][()]
            seed = f[g].attrs.get("seed", "?")
        v, a = displacements(pos, pt, meta["bounds"], meta["periodic_boundary_conditions"])
        vs.append(((v - np.array(meta["vel_mean"])) / np.array(meta["vel_std"])).reshape(-1, dim))
        as_.append(((a - np.array(meta["acc_mean"])) / np.array(meta["acc_std"])).reshape(-1, dim))
        T = pos.shape[0]
        for c, k in enumerate(np.linspace(0, T - 1, 4).round().astype(int)):
            ax = axes[r, c]
            x = pos[k]
            fl = pt == 0
            ax.scatter(x[~fl & (pt >= 0), 0], x[~fl & (pt >= 0), dim - 1], s=1, c="0.5")
            sp = np.linalg.norm(pos[min(k + 1, T - 1)] - pos[max(k - 1, 0)], axis=1)[fl]
            ax.scatter(x[fl, 0], x[fl, dim - 1], s=1, c=sp, cmap="viridis")
            ax.set_xlim(lo0, hi0)
            ax.set_ylim(lo1, hi1)
            ax.set_aspect("equal")
            ax.set_title(f"{g} (seed {seed}), frame {k}", fontsize=8)
            ax.tick_params(labelsize=6)
    V, A = np.concatenate(vs), np.concatenate(as_)
    for c, (data, name) in enumerate(((V, "velocity"), (A, "acceleration"))):
        for ax_i in range(dim):
            ax = axes[-1, 2 * c + min(ax_i, 1)] if dim <= 2 else axes[-1, 2 * c + (0 if ax_i < 2 else 1)]
            ax.hist(np.clip(data[:, ax_i], -8, 8), bins=80, histtype="step", label="xyz"[ax_i], log=True)
            ax.set_title(f"normalised {name}", fontsize=8)
            ax.legend(fontsize=6)
            ax.tick_params(labelsize=6)
    fig.suptitle(f"{root.name}: {', '.join(f'{s} {n} x {T} frames' for s, (n, T) in result['splits'].items())}",
                 fontsize=9)
    fig.subplots_adjust(left=0.04, right=0.99, bottom=0.04, top=1 - 0.35 / fig.get_figheight(), wspace=0.25,
                        hspace=0.35)  # fixed margins: a tight layout costs seconds of text measurement
    fig.savefig(png, dpi=90)
    plt.close(fig)
    return png


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m torchsph.dataset.check", description=__doc__.splitlines()[0])
    ap.add_argument("dir", type=Path, help="the dataset folder (holding metadata.json)")
    ap.add_argument("--png", type=Path, default=None, help="where to draw the picture (default DIR/check.png)")
    ap.add_argument("--no-png", action="store_true", help="draw no picture")
    args = ap.parse_args(argv)
    try:
        res = check_dataset(args.dir, png=None if args.no_png else args.png or args.dir / "check.png")
    except DatasetInvalid as err:
        print(f"torchsph.dataset.check: invalid: {err}", file=sys.stderr)
        return 1
    except (OSError, KeyError, ValueError, TypeError) as err:
        print(f"torchsph.dataset.check: error: {type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''}",
              file=sys.stderr)
        return 2
    png = res["png"]
    splits = ", ".join(f"{s} {n} x {T} frames" for s, (n, T) in res["splits"].items())
    print(f"torchsph.dataset.check: ok: {args.dir} ({splits}, {res['meta']['num_particles_max']} particles; "
          f"{res['replaced']} seed(s) replaced, {100 * res['replaced_fraction']:.1f} % of those drawn; "
          f"{res['retired']} particle(s) retired)" + (f"; picture {png}" if png else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
