"""Check a torchsph dataset folder with LagrangeBench 0.2.0 itself (its reader, case setup and neighbour list).

Run it in a venv of its own: LagrangeBench pins JAX 0.4.29 and old libraries, so it is no
dependency of torchsph or of its tests (tests/test_lagrangebench_recipe.py restates its reader
without JAX). LagrangeBench 0.2.0 declares ``Requires-Python <=3.11``, which pip reads as excluding
3.11.x patch releases; install its dependencies first, then the package itself with
``--no-deps --ignore-requires-python`` (the flag on the whole install would let pip pick numpy
releases for Python 3.12+). Working pins (Python 3.11, CPU)::

    python3.11 -m venv ~/venvs/lb && . ~/venvs/lb/bin/activate
    pip install "jax[cpu]==0.4.29" "jaxlib==0.4.29" "numpy<2" "scipy<1.14" "dm-haiku==0.0.12" \
        "ott-jax==0.4.6" "e3nn-jax==0.20.3" "jraph==0.0.6.dev0" "optax==0.1.7" jmp matscipy \
        omegaconf PyYAML cloudpickle h5py pyvista wandb wget pandas absl-py
    pip install torch --index-url https://download.pytorch.org/whl/cpu
    pip install --no-deps --ignore-requires-python lagrangebench==0.2.0 jax-sph==0.1.0

(dm-haiku 0.0.17 fails on import with JAX 0.4.29, ``jax.core`` has no ``take_current_trace``;
ott-jax 0.4.9 breaks the Sinkhorn metric. LagrangeBench asks for torch 2.3.1+cpu; it uses only
``torch.utils.data``, and any CPU torch serves.)

Usage::

    python scripts/validation/lagrangebench_check.py DATASET_DIR [--noise-std 0.001] [--reference META.json] \
        [--rollout-steps 20]

For each split it builds ``lagrangebench.data.H5Dataset`` as ``lagrangebench.runner.setup_data``
does (input_seq_length 6; train: extra = the last pushforward unroll, 3; valid/test: extra = the
rollout steps, ``--rollout-steps``, 20 by default) and reads its first and last sample; it checks the case name (from the folder
name, ``(?:2D|3D)_[A-Z]{3}``), the external force (``force.py``) and every metadata field the
library reads; it recomputes vel/acc mean and std with JAX-SPH's displacement function as
LagrangeBench's ``compute_statistics_h5`` (data_gen/lagrangebench_data/gen_dataset.py) does and
compares them with ``metadata.json``; it builds the case (``case_builder``) and compares its neighbour
list on the first valid sample with a brute-force search within ``default_connectivity_radius``.
It prints the normalised target std sqrt(acc_std^2 + noise_std^2) that LagrangeBench's
``get_dataset_stats`` gives at ``--noise-std``, and, with ``--reference`` (a LagrangeBench
dataset's metadata.json), the ratio of the two datasets' acc_std and the noise_std of the same
ratio. Exit status 0 when every check passes, 1 when one fails, 2 on bad input.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

REQUIRED = ("dim", "dx", "dt", "write_every", "bounds", "periodic_boundary_conditions", "num_particles_max",
            "default_connectivity_radius", "vel_mean", "vel_std", "acc_mean", "acc_std")
INPUT_SEQ_LENGTH, PUSHFORWARD_UNROLL, ROLLOUT_STEPS = 6, 3, 20  # LagrangeBench 0.2.0 defaults


def statistics(folder: Path, displacement=None):
    """vel/acc mean and std (fluid only, per axis; displacement per frame) as compute_statistics_h5.
    ``displacement``: JAX-SPH's displacement function (vmapped over frames and particles); None:
    the plain difference in float64 (a box without periodic sides; no JAX needed)."""
    import h5py
    import numpy as np

    if displacement is None:
        def disp(a, b):
            return a.astype(np.float64) - b
    else:
        from jax import vmap

        disp = vmap(vmap(displacement, in_axes=(0, 0)))
    vels, accs, vels_sq, accs_sq = [], [], [], []
    vel_mean = acc_mean = None
    for loop in ("mean", "std"):
        for split in ("train", "valid", "test"):
            with h5py.File(folder / f"{split}.h5", "r") as f:
                for _, g in f.items():
                    tag = g["particle_type"][:]
                    r = g["position"][:][:, tag == 0]
                    vel = np.asarray(disp(r[1:], r[:-1]), dtype=np.float64)
                    acc = vel[1:] - vel[:-1]
                    if loop == "mean":
                        vels.append(vel.mean((0, 1)))
                        accs.append(acc.mean((0, 1)))
                    else:
                        vels_sq.append(np.square(vel - vel_mean).mean((0, 1)))
                        accs_sq.append(np.square(acc - acc_mean).mean((0, 1)))
        if loop == "mean":
            vel_mean, acc_mean = np.stack(vels).mean(0), np.stack(accs).mean(0)
    vel_std, acc_std = np.stack(vels_sq).mean(0) ** 0.5, np.stack(accs_sq).mean(0) ** 0.5
    return {"vel_mean": vel_mean, "vel_std": np.where(vel_std < 1e-7, 1, vel_std),
            "acc_mean": acc_mean, "acc_std": np.where(acc_std < 1e-7, 1, acc_std)}


def brute_force_pairs(pos, n_real: int, r_cut: float, displacement) -> set:
    """Ordered pairs (i, j), i != j, |d(r_i, r_j)| < r_cut, among the first n_real particles."""
    import numpy as np
    from jax import vmap

    p = pos[:n_real]
    d = vmap(vmap(displacement, in_axes=(None, 0)), in_axes=(0, None))(p, p)
    dist = np.sqrt((np.asarray(d) ** 2).sum(-1))
    i, j = np.nonzero((dist < r_cut) & ~np.eye(n_real, dtype=bool))
    return set(zip(i.tolist(), j.tolist()))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("folder", type=Path, help="a dataset folder ({2D|3D}_{CASE}_...)")
    ap.add_argument("--noise-std", type=float, default=1e-3, help="train.noise_std to report (default: 1e-3, "
                    "LagrangeBench's dam_2d)")
    ap.add_argument("--reference", type=Path, help="metadata.json of a LagrangeBench dataset to compare acc_std with")
    ap.add_argument("--rollout-steps", type=int, default=ROLLOUT_STEPS, help="eval.n_rollout_steps: valid/test "
                    f"chunks are {INPUT_SEQ_LENGTH} + this many frames (default: {ROLLOUT_STEPS})")
    ap.add_argument("--rtol", type=float, default=1e-4, help="relative tolerance of the statistics (float32 data)")
    a = ap.parse_args(argv)
    if not (a.folder / "metadata.json").is_file():
        print(f"lagrangebench_check: {a.folder} holds no metadata.json", file=sys.stderr)
        return 2
    try:
        import jax
        import jax.numpy as jnp
        import numpy as np
        from jax_sph.jax_md import space
        from lagrangebench.case_setup import case_builder
        from lagrangebench.data import H5Dataset
        from lagrangebench.data.utils import get_dataset_stats
    except ImportError as e:
        print(f"lagrangebench_check: LagrangeBench is not importable here ({e}); install it in its own venv "
              "(see this script's docstring)", file=sys.stderr)
        return 2
    import lagrangebench

    failures = []

    def check(ok: bool, what: str) -> None:
        print(f"  [{'ok' if ok else 'FAIL'}] {what}")
        if not ok:
            failures.append(what)

    print(f"LagrangeBench {getattr(lagrangebench, '__version__', '?')}, JAX {jax.__version__}: {a.folder}")
    data = {}
    for split in ("train", "valid", "test"):
        extra = PUSHFORWARD_UNROLL if split == "train" else a.rollout_steps
        try:
            ds = H5Dataset(split, str(a.folder), input_seq_length=INPUT_SEQ_LENGTH, extra_seq_length=extra)
        except AssertionError as e:  # LagrangeBench asserts the window fits the trajectories
            print(f"lagrangebench_check: {split}: H5Dataset refused the folder: {e}", file=sys.stderr)
            return 1
        data[split] = ds
        first, last = ds[0], ds[len(ds) - 1]
        shape = first[0].shape
        print(f"{split}: name {ds.name}, {len(ds.traj_keys)} trajectories of {ds.sequence_length} frames, "
              f"{len(ds)} samples of shape {shape}")
        check(all(np.isfinite(s[0]).all() for s in (first, last)), f"{split}: first and last samples finite")
        check(shape[0] == len(first[1]) and shape[2] == ds.metadata["dim"], f"{split}: (particles, frames, dim) "
              "consistent with particle_type and metadata dim")
        check(set(np.unique(first[1]).tolist()) <= {0, 1, 2, 3}, f"{split}: particle types in FLUID..RIGID_BODY")
    meta = data["train"].metadata
    missing = [k for k in REQUIRED if k not in meta]
    check(not missing, "metadata has every field LagrangeBench reads" + (f" (missing: {missing})" if missing else ""))
    if missing:
        return 1
    name = data["train"].name
    print(f"case {name}; frame spacing dt x write_every = {meta['dt']} x {meta['write_every']} = "
          f"{meta['dt'] * meta['write_every']:.6g} s; dx {meta['dx']}; bounds {meta['bounds']}")
    force = data["train"].external_force_fn
    if name in ("dam2d", "rpf2d", "rpf3d"):
        check(force is not None, "force.py imported (required for this case)")
    if force is not None:
        f0 = np.asarray(force(jnp.zeros(meta["dim"])))
        check(f0.shape == (meta["dim"],) and np.isfinite(f0).all(), f"force_fn(0) = {f0.tolist()} (per frame^2)")
    check(meta["num_particles_max"] >= data["train"][0][0].shape[0], "num_particles_max >= particles per sample")

    bounds = np.array(meta["bounds"])
    box = bounds[:, 1] - bounds[:, 0]
    periodic = bool(np.array(meta["periodic_boundary_conditions"]).any())
    displacement, _ = space.periodic(side=jnp.array(box)) if periodic else space.free()
    st = statistics(a.folder, displacement)
    for k, v in st.items():
        ours = np.array(meta[k], dtype=np.float64)
        rel = float(np.max(np.abs(ours - v) / np.maximum(np.abs(v), 1e-30)))
        check(rel <= a.rtol, f"{k}: metadata {np.round(ours, 9).tolist()}, compute_statistics_h5 "
              f"{np.round(v, 9).tolist()} (max rel. difference {rel:.2g})")

    case = case_builder(box=tuple(box), metadata=meta, input_seq_length=INPUT_SEQ_LENGTH,
                        external_force_fn=force, dtype="float32")
    sample = data["valid"][0]
    features, neighbors = case.allocate_eval(sample)
    check(not bool(neighbors.did_buffer_overflow), "neighbour list allocated without overflow")
    pos = np.asarray(sample[0][:, INPUT_SEQ_LENGTH - 1])
    n_real = int((sample[1] != -1).sum())
    idx = np.asarray(neighbors.idx)
    keep = (idx[0] < n_real) & (idx[1] < n_real) & (idx[0] != idx[1])
    lb_pairs = set(zip(idx[1][keep].tolist(), idx[0][keep].tolist())) | set(zip(idx[0][keep].tolist(),
                                                                               idx[1][keep].tolist()))
    r_cut = meta["default_connectivity_radius"]
    bf = brute_force_pairs(pos, n_real, r_cut, displacement)
    # jax-md's list may hold pairs up to r_cut + skin; those within r_cut must all be there
    check(bf <= lb_pairs, f"neighbour list holds every pair within r_cut = {r_cut} ({len(bf)} ordered pairs; "
          f"the list has {len(lb_pairs)})")

    stats = get_dataset_stats(meta, False, a.noise_std)
    acc_std = np.array(meta["acc_std"])
    eff = np.asarray(stats["acceleration"]["std"])
    print(f"noise_std {a.noise_std:g}: LagrangeBench normalises targets by sqrt(acc_std^2 + noise_std^2) = "
          f"{np.round(eff, 9).tolist()}; the clean target's std in those units is {np.round(acc_std / eff, 3).tolist()}")
    if a.reference is not None:
        ref = json.loads(a.reference.read_text())
        ratio = float(np.sqrt(np.mean(np.square(acc_std))) / np.sqrt(np.mean(np.square(ref["acc_std"]))))
        print(f"acc_std (rms over axes) / reference's: {ratio:.3g}; noise_std {a.noise_std:g} x that = "
              f"{a.noise_std * ratio:.3g} keeps the reference's noise-to-signal ratio")
    print("all checks passed" if not failures else f"{len(failures)} check(s) failed")
    return 0 if not failures else 1


if __name__ == "__main__":
    sys.exit(main())
