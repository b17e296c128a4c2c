"""The dataset job: plan the slots, run the missing trajectories (solo or batched), merge.

``generate(cfg)`` is what ``python -m torchsph.dataset`` runs (and each job of a Hydra multirun):

1. ``prepare``: every check that needs no simulation (``validate.validate_dataset``; the members of
   the parameter box's corners are built and must write equal particle counts); the dataset
   folder inside ``output.dir`` is named from the first member; a folder there that holds another
   dataset (a different ``config_hash``) is a one-line error; ``dataset.json`` records the hash,
   the resolved config and the geometry (bounds, periodicity, dx, N) on first use.
2. The slots of this shard (``slot % dataset.num_shards == dataset.shard``) without a work file
   are built and run in batches of ``dataset.batch_size`` members with equal ``batch_key``; each
   member's work file is written under a temporary name while the batch steps (``stream``: frames
   go to the host in chunks, a writer thread compresses and writes them) and renamed after its
   last frame, so a rerun of the same command after a kill skips the finished ones and recomputes
   only the rest.
3. A batch never restarts. A member that fails (NaN, density out of bounds, fluid through a
   "stop" side of its box, more than ``run.max_retired_fraction`` of its fluid retired) is frozen
   on the device in the step where it fails (torchsph.outflow.Groups); its batch mates go on from
   where they are, and their frames are kept. At the next frame the host sees it, drops its
   unfinished work file, records its seed and the reason in
   ``work/failed_<slot>_seed<seed>.json``, and queues the slot's next seed (``config.seed_of``);
   the replacements run as a batch of their own after the first round, up to
   ``dataset.max_retries`` replacements a slot. A batch whose members have all finished or
   frozen ends at once. Solo members (batch size 1) run the same way.
4. Particles that retire (leave through a "retire" side: spray over a tank's side wall) stay in
   the trajectory, written at the point where they left with zero velocity; ``retired_frame``
   (N,) in each work file gives the frame of each one's retirement (-1: never).
5. Setup is paid once per system: the Solver (compiled step, CUDA graphs, neighbour capacities)
   is reused for every batch of equal terms, particle count and layout (``generate.SolverCache``).
6. When every slot of the dataset has its work file, ``merge.merge`` writes the splits (any job may
   do it; it is idempotent).
"""
from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from omegaconf import OmegaConf

from ..config import ConfigError
from ..errors import SimulationError, flag_names
from ..outflow import ExitRecord, frozen_flags, park_distance
from . import layout
from .batch import auto_batch_size, batch_key, combine, groups
from .config import config_hash, corners, seed_of, slots
from .generate import Member, SolverCache, make_member, simulate
from .merge import merge
from .validate import validate_dataset


@dataclass
class Plan:
    root: Path  # the dataset folder
    hash: str
    info: dict  # dataset.json


def log(msg: str) -> None:
    print(f"torchsph.dataset: {msg}", file=sys.stderr, flush=True)


def bounds(m: Member) -> list[list[float]]:
    """metadata ``bounds`` (m, in the files' frame), as LagrangeBench's DAM 2D sets them: the box of
    the simulated wall particles widened by dx/2 (the outer faces of the walls), so that a
    particle's distance-to-boundary feature is its distance to the walls; a scene without walls
    gives its domain box (periodic boxes included)."""
    sc = m.scene
    walls = (sc.state.ptype != 0).numpy()
    if walls.any() and not sc.domain.any_periodic:
        pos = sc.state.pos.numpy()[walls]
        lo, hi = pos.min(0) - 0.5 * sc.dx, pos.max(0) + 0.5 * sc.dx
    else:
        lo, hi = np.array(sc.domain.lo, float), np.array(sc.domain.hi, float)
    return [[float(a + s), float(b + s)] for a, b, s in zip(lo, hi, m.shift)]


def _geometry(m: Member) -> dict:
    sc = m.scene
    return {"dim": sc.dim, "dx": sc.dx, "num_particles": m.n_written,
            "bounds": bounds(m),
            "periodic_boundary_conditions": [bool(p) for p in sc.domain.periodic],
            "gravity": float(sc.meta.get("g", 0.0)) if "g" in sc.meta else 0.0,
            "scene": sc.name}


def existing_datasets(out: Path) -> list[Path]:
    return sorted(p for p in Path(out).iterdir() if p.is_dir() and p.name[:3] in ("2D_", "3D_")) \
        if Path(out).is_dir() else []


def prepare(cfg) -> Plan:
    """Checks, the dataset folder and its dataset.json (see the module docstring)."""
    validate_dataset(cfg)
    ds = cfg.dataset
    if cfg.output.dir in (None, ""):
        raise ConfigError("output.dir must name the folder that receives the dataset")
    h = config_hash(cfg)
    out = Path(cfg.output.dir)
    counts = {}
    first = None
    for corner in corners(ds):
        try:
            m = make_member(cfg, 0, "train", 0, seed_of(ds, 0, 0), {**corner})
        except ValueError as err:
            raise ConfigError(f"the parameter corner {corner} cannot be built: {err}") from err
        counts[json.dumps(corner, default=str)] = m.n_written
    first = make_member(cfg, 0, "train", 0, seed_of(ds, 0, 0))
    counts["slot 0"] = first.n_written
    if len(set(counts.values())) > 1:
        raise ConfigError(f"the drawn parameters change the written particle count ({sorted(set(counts.values()))}); "
                          "a dataset needs equal counts: draw only parameters that keep it")
    geo = _geometry(first)
    name = layout.folder_name(geo["dim"], ds.case, geo["num_particles"], ds.num_frames, ds.name)
    for other in existing_datasets(out):
        if other.name == name and not (other / layout.DATASET_JSON).exists():
            continue  # this dataset's folder, made by a job of the same sweep an instant ago
        try:
            theirs = json.loads((other / layout.DATASET_JSON).read_text())["config_hash"]
        except (OSError, ValueError, KeyError):
            raise ConfigError(f"output folder {out} holds {other.name}, which is not a torchsph dataset folder; "
                              "choose another output.dir") from None
        if theirs != h:
            raise ConfigError(f"output folder {out} holds a different dataset ({other.name}, config hash {theirs}, "
                              f"this config's is {h}); choose another output.dir")
    root = out / name
    try:
        (root / layout.WORK).mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ConfigError(f"output folder {out} cannot be written: {err.strerror or err}") from err
    info_path = root / layout.DATASET_JSON
    if info_path.exists():
        info = json.loads(info_path.read_text())
    else:
        info = {"config_hash": h, "name": name, "recipe": ds.name, "case": ds.case, **geo,
                "num_frames": ds.num_frames, "frame_dt": ds.frame_dt,
                "splits": {"train": ds.num_train, "valid": ds.num_valid, "test": ds.num_test},
                "config": OmegaConf.to_container(cfg, resolve=True)}
        layout.atomic_json(info_path, info)
    return Plan(root, h, info)


def _record_failure(plan: Plan, m: Member, err) -> None:
    layout.atomic_json(layout.failed_path(plan.root, m.slot, m.seed),
                       {"slot": m.slot, "split": m.split, "index": m.index, "seed": m.seed, "params": m.params,
                        "error": str(err)})


def failed_seeds(root: Path, slot: int) -> list[dict]:
    out = []
    for p in sorted((Path(root) / layout.WORK).glob(f"failed_{slot:05d}_seed*.json")):
        try:
            out.append(json.loads(p.read_text()))
        except ValueError:  # pragma: no cover - torn write of an old version
            continue
    return out


def run_batch(cfg, plan: Plan, members: list[Member], label: str = "", cache: SolverCache | None = None) -> list:
    """Simulate ``members`` as one system and commit one work file per member that finishes;
    returns [(member, reason)] of the members that failed (frozen; their work files dropped).
    The files are written while the batch steps (``stream.WorkFileStream``)."""
    from .stream import MemberFile, WorkFileStream

    t_batch = time.perf_counter()
    ds = cfg.dataset
    h = members[0].scene.h
    scene, lay = combine([m.scene for m in members], h)
    B = len(members)
    device = str(cfg.device)
    dev_name = torch.cuda.get_device_name(torch.device(device)) if device.startswith("cuda") else \
        f"cpu ({torch.get_num_threads()} threads)"
    ptype0 = scene.state.ptype.numpy()
    grp = groups(lay, ptype0, cfg.device, getattr(torch, cfg.dtype))
    exits = None
    if scene.domain.any_retire:
        member_of = np.concatenate([np.full(c, k) for k, c in enumerate(lay.counts)])
        lo = np.array([b[0] for b in lay.boxes])[member_of]
        hi = np.array([b[1] for b in lay.boxes])[member_of]
        exits = ExitRecord.for_system(scene.state.n, lo, hi, scene.domain, park_distance(scene.domain, 0.0))
    files = []
    try:
        for j, m in enumerate(members):
            ptype = m.scene.state.ptype.numpy()[m.keep]
            attrs = {"slot": m.slot, "split": m.split, "index": m.index, "seed": m.seed,
                     "params": json.dumps(m.params, default=float), "batch_size": B, "device": dev_name,
                     "config_hash": plan.hash,
                     "replaced_seeds": json.dumps([f["seed"] for f in failed_seeds(plan.root, m.slot)])}
            w = layout.TrajectoryWriter(layout.work_path(plan.root, m.slot), ds.num_frames, ptype, m.scene.dim, attrs,
                                        compression=ds.compression, fields=list(ds.fields or []))
            files.append(MemberFile(w, lay.slice(j), lay.offsets[j], m.shift, m.keep, ptype))
        stream = WorkFileStream(files, scene.state.n, scene.dim, ds.num_frames, cfg.device, getattr(torch, cfg.dtype),
                                exits=exits, bounds=plan.info["bounds"], periodic=plan.info["periodic_boundary_conditions"])
    except BaseException:
        for f in files:
            f.writer.abort()
        raise
    live = [True] * B
    failed: list = []

    def on_frame(k, t, s):
        ptype = s.ptype.cpu().numpy()  # the only per-frame copy to the host: types tell frozen and retired
        if exits is not None:
            new = exits.newly_retired(ptype)
            if new.any():
                exits.record(k, t, new, s.pos[torch.as_tensor(np.nonzero(new)[0], device=s.pos.device)].cpu().numpy())
        for j, m in enumerate(members):
            if not live[j]:
                continue
            code = frozen_flags(ptype[lay.slice(j)])
            if code:
                live[j] = False
                stream.abort(j)
                failed.append((m, f"frozen in a batch of {B} by frame {k} (t = {t:.4g} s): {flag_names(code)}"))
        stream.store(k, t, s)
        return any(live)

    bar = None
    try:
        from tqdm import tqdm

        bar = tqdm(total=ds.num_frames - 1, desc=label or "trajectory", unit="frame", file=sys.stderr, disable=None,
                   leave=False)
        res = simulate(cfg, scene, ds.num_frames, ds.frame_dt, on_frame, progress=lambda k: bar.update(1),
                       groups=grp, cache=cache, groups_key=(tuple(lay.counts), tuple(map(tuple, np.array(
                           [np.concatenate(b) for b in lay.boxes]).round(9)))))
        stream.finish(steps=res.steps, wall_s=res.wall_s, particles_simulated=res.particles)
    except BaseException:
        stream.cancel()
        raise
    finally:
        if bar is not None:
            bar.close()
    n_ret = exits.count if exits is not None else 0
    sp, tail = stream.spent, stream.tail
    ff = stream.first_frame_s
    log(f"{label}: {B} member(s), {res.particles:,} particles, {res.steps:,} steps in {res.wall_s:.1f} s "
        f"({res.particles * res.steps / max(res.wall_s, 1e-9):.3g} particle-steps/s; "
        + (f"first frame interval {ff:.1f} s, any compilation and capture of the step included; " if ff is not None else "")
        + "frames to the host "
        f"{sp['copy']:.2f} s of it), {B - len(failed)} work file(s) written in {tail['all']:.1f} s after stepping "
        f"(last frames {tail.get('last_frames', 0.0):.1f}, moments {tail.get('moments', 0.0):.1f}, "
        f"close {tail.get('close', 0.0):.1f}, fsync {tail.get('fsync', 0.0):.1f} s; while stepping "
        f"{sp['prepare'] + sp['compress'] + sp['write'] + sp['sync']:.1f} thread-s: prepare {sp['prepare']:.1f}, "
        f"compress {sp['compress']:.1f}, write {sp['write']:.1f}, sync {sp['sync']:.1f}), "
        f"{time.perf_counter() - t_batch:.1f} s in all"
        + (f"; {len(failed)} failed" if failed else "") + (f"; {n_ret} particle(s) retired" if n_ret else ""))
    return failed


def run_members(cfg, plan: Plan, members: list[Member], B: int, cache: SolverCache) -> None:
    """Run ``members`` in batches of ``B`` (equal ``batch_key``), then the replacements of the
    members that failed, batched again, round after round, until every slot has a trajectory or
    a slot has used up ``dataset.max_retries`` replacements (SimulationError, after the round)."""
    ds = cfg.dataset
    rnd = 0
    alone: set[int] = set()  # slots whose batch stopped as a whole: they run solo from then on
    while members:
        rnd += 1
        groups_: dict = {}
        for m in members:
            key = batch_key(m.scene)
            solo = key is None or m.slot in alone
            groups_.setdefault(("solo", m.slot) if solo else key, []).append(m)
        batches = []
        for key, ms in groups_.items():
            size = 1 if key[0] == "solo" else int(B)
            batches += [ms[i:i + size] for i in range(0, len(ms), size)]
        nxt, exhausted = [], []
        for bi, batch in enumerate(batches):
            label = f"{'round ' + str(rnd) + ' ' if rnd > 1 else ''}batch {bi + 1}/{len(batches)} " \
                    f"(slots {batch[0].slot}..{batch[-1].slot})"
            try:
                failed = run_batch(cfg, plan, batch, label=label, cache=cache)
            except SimulationError as err:  # a stop of the whole system (not of one member)
                if len(batch) == 1:
                    failed = [(batch[0], str(err))]
                else:  # each member again, alone (a stop of the solver itself, not of a member)
                    log(f"{label}: stopped ({err}); its members run alone")
                    alone.update(m.slot for m in batch)
                    nxt += batch
                    continue
            for m, reason in failed:
                _record_failure(plan, m, reason)
                attempt = len(failed_seeds(plan.root, m.slot))
                if attempt > ds.max_retries:
                    exhausted.append(f"slot {m.slot} ({m.split} {m.index}): {attempt} seeds failed "
                                     f"(dataset.max_retries={ds.max_retries}); last: {reason}")
                    continue
                new_seed = seed_of(ds, m.slot, attempt)
                log(f"slot {m.slot}: seed {m.seed} failed ({reason}); replaced by seed {new_seed}")
                nxt.append(make_member(cfg, m.slot, m.split, m.index, new_seed))
        if exhausted:
            raise SimulationError(exhausted[0] + (f" (and {len(exhausted) - 1} more slots)" if len(exhausted) > 1 else ""))
        members = nxt


def pending_slots(cfg, root: Path) -> list[tuple[int, str, int]]:
    ds = cfg.dataset
    return [s for s in slots(ds) if s[0] % ds.num_shards == ds.shard and not layout.work_path(root, s[0]).exists()]


def generate(cfg) -> Path:
    """Make (or complete) the dataset of ``cfg``; returns the dataset folder."""
    t_start = time.perf_counter()
    plan = prepare(cfg)
    ds = cfg.dataset
    layout.remove_stale_temporaries(plan.root / layout.WORK)
    layout.remove_stale_temporaries(plan.root)
    todo = pending_slots(cfg, plan.root)
    total = len(slots(ds))
    done = sum(layout.work_path(plan.root, s).exists() for s, _, _ in slots(ds))
    log(f"{plan.root}: {done} of {total} trajectories done, {len(todo)} to run in this job"
        + (f" (shard {ds.shard} of {ds.num_shards})" if ds.num_shards > 1 else ""))
    members = []
    for slot, split, index in todo:
        attempt = len(failed_seeds(plan.root, slot))
        if attempt > ds.max_retries:
            raise SimulationError(f"slot {slot}: {attempt} seeds blew up already (dataset.max_retries={ds.max_retries})")
        members.append(make_member(cfg, slot, split, index, seed_of(ds, slot, attempt)))
    B = ds.batch_size
    if B == "auto":
        n = members[0].scene.state.n if members else 1
        B = auto_batch_size(n, cfg.device, len(members), ds.max_batch, ds.num_frames,
                            members[0].scene.dim if members else 2)
    run_members(cfg, plan, members, int(B), SolverCache())
    log(f"this job: {len(todo)} trajectories in {time.perf_counter() - t_start:.1f} s")
    if ds.merge:
        t_merge = time.perf_counter()
        if merge(plan.root) is not None:
            log(f"merge: {time.perf_counter() - t_merge:.1f} s")
    return plan.root
