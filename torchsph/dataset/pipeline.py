"""The dataset job: plan the slots, run the missing trajectories (solo or batched), merge.

``generate(cfg)`` is what ``python -m torchsph.dataset`` runs (and each job of a Hydra multirun):

1. ``prepare``: every check that needs no simulation (``validate.validate_dataset``; the members of
   the parameter box's corners are built and must write equal particle counts); the dataset
   folder inside ``output.dir`` is named from the first member; a folder there that holds another
   dataset (a different ``config_hash``) is a one-line error; ``dataset.json`` records the hash,
   the resolved config and the geometry (bounds, periodicity, dx, N) on first use.
2. The slots of this shard (``slot % dataset.num_shards == dataset.shard``) without a work file
   are built and run in batches of ``dataset.batch_size`` members with equal ``batch_key``; each
   member's work file is written under a temporary name and renamed at its last frame, so a rerun
   of the same command after a kill skips the finished ones and recomputes only the rest.
3. A batch that stops (the solver's SimulationError, or a member leaving its box) is resolved
   (``resolve``): members that left their boxes run solo, a whole-system stop halves the batch
   until the bad members are alone. A member that stops solo has its seed recorded in
   ``work/failed_<slot>_seed<seed>.json`` and is replaced by the slot's next seed
   (``config.seed_of``), up to ``dataset.max_retries`` times.
4. When every slot of the dataset has its work file, ``merge.merge`` writes the splits (any job may
   do it; it is idempotent).
"""
from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import torch
from omegaconf import OmegaConf

from ..config import ConfigError
from ..errors import SimulationError
from . import layout
from .batch import auto_batch_size, batch_key, combine, member_violations
from .config import config_hash, corners, seed_of, slots
from .generate import Member, make_member, simulate
from .validate import validate_dataset


@dataclass
class Plan:
    root: Path  # the dataset folder
    hash: str
    info: dict  # dataset.json


class MemberFailure(RuntimeError):
    """Members of a batch left their own box or turned non-finite (``members``: their positions)."""

    def __init__(self, members: list[int], frame: int):
        super().__init__(f"members {members} left their boxes at frame {frame}")
        self.members = members


def log(msg: str) -> None:
    print(f"torchsph.dataset: {msg}", file=sys.stderr, flush=True)


def _geometry(m: Member) -> dict:
    sc = m.scene
    return {"dim": sc.dim, "dx": sc.dx, "num_particles": m.n_written,
            "bounds": [[float(lo + s), float(hi + s)] for lo, hi, s in zip(sc.domain.lo, sc.domain.hi, m.shift)],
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


def _record_failure(plan: Plan, m: Member, err: BaseException) -> None:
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


def run_batch(cfg, plan: Plan, members: list[Member], label: str = "") -> None:
    """Simulate ``members`` as one system and commit one work file per member; on a stop, nothing
    of this batch is left under a final name and the error (SimulationError or MemberFailure) is raised."""
    ds = cfg.dataset
    h = cfg.solver.h_over_dx * members[0].scene.dx
    scene, lay = combine([m.scene for m in members], h)
    B = len(members)
    writers = []
    device = str(cfg.device)
    dev_name = torch.cuda.get_device_name(torch.device(device)) if device.startswith("cuda") else \
        f"cpu ({torch.get_num_threads()} threads)"
    for j, m in enumerate(members):
        ptype = m.scene.state.ptype.numpy()[m.keep]
        attrs = {"slot": m.slot, "split": m.split, "index": m.index, "seed": m.seed,
                 "params": json.dumps(m.params, default=float), "batch_size": B, "device": dev_name,
                 "config_hash": plan.hash,
                 "replaced_seeds": json.dumps([f["seed"] for f in failed_seeds(plan.root, m.slot)])}
        writers.append(layout.TrajectoryWriter(layout.work_path(plan.root, m.slot), ds.num_frames, ptype,
                                               m.scene.dim, attrs))
    state = {"ptype": None}

    def on_frame(k, t, s):
        pos = s.pos.detach().cpu().double().numpy()
        if state["ptype"] is None:
            state["ptype"] = s.ptype.cpu().numpy()
        if B > 1:
            bad = member_violations(pos, state["ptype"], lay)
            if bad:
                raise MemberFailure([members[b].slot for b in bad], k)
        vel = s.vel.detach().cpu().numpy()
        rho = s.rho.detach().cpu().numpy()
        p = s.p.detach().cpu().numpy()
        for j, (m, w) in enumerate(zip(members, writers)):
            sl = lay.slice(j)
            keep = m.keep
            w.frame(k, t, (pos[sl] - lay.offsets[j] + m.shift)[keep], vel[sl][keep], rho[sl][keep], p[sl][keep])

    bar = None
    try:
        from tqdm import tqdm

        bar = tqdm(total=ds.num_frames - 1, desc=label or "trajectory", unit="frame", file=sys.stderr, disable=None,
                   leave=False)
        res = simulate(cfg, scene, ds.num_frames, ds.frame_dt, on_frame, progress=lambda k: bar.update(1))
    except BaseException:
        for w in writers:
            w.abort()
        raise
    finally:
        if bar is not None:
            bar.close()
    for w in writers:
        w.commit(steps=res.steps, wall_s=res.wall_s, particles_simulated=res.particles)
    log(f"{label}: {B} member(s), {res.particles:,} particles, {res.steps:,} steps in {res.wall_s:.1f} s "
        f"({res.particles * res.steps / max(res.wall_s, 1e-9):.3g} particle-steps/s)")


def run_solo_until_done(cfg, plan: Plan, m: Member) -> None:
    """Run one slot solo, replacing its seed after each blow-up (up to dataset.max_retries)."""
    ds = cfg.dataset
    while True:
        try:
            run_batch(cfg, plan, [m], label=f"slot {m.slot} seed {m.seed}")
            return
        except SimulationError as err:
            _record_failure(plan, m, err)
            attempt = len(failed_seeds(plan.root, m.slot))
            log(f"slot {m.slot}: seed {m.seed} blew up ({err}); replaced by seed {seed_of(ds, m.slot, attempt)}")
            if attempt > ds.max_retries:
                raise SimulationError(f"slot {m.slot} ({m.split} {m.index}): {attempt} seeds blew up "
                                      f"(dataset.max_retries={ds.max_retries}); last: {err}") from err
            m = make_member(cfg, m.slot, m.split, m.index, seed_of(ds, m.slot, attempt))


def resolve(cfg, plan: Plan, batch: list[Member], label: str) -> None:
    """Run ``batch``; when it stops, find its bad members and finish the others.

    A MemberFailure names the members that left their boxes: they run solo (and are replaced if
    they stop there too), the rest run again as a batch. A SimulationError of the whole system
    names none: the batch is halved and each half resolved in turn, so one bad member among B
    costs about 2 log2(B) batch runs (on a GPU, where a step of B members costs about as much as
    one member's, far less than B solo runs). A single member that stops is replaced by its next
    seed (``run_solo_until_done``)."""
    label = f"{label} (slots {batch[0].slot}..{batch[-1].slot})"
    if len(batch) == 1:
        run_solo_until_done(cfg, plan, batch[0])
        return
    try:
        run_batch(cfg, plan, batch, label=label)
        return
    except MemberFailure as err:
        bad = [m for m in batch if m.slot in err.members]
        log(f"{label}: members {err.members} left their boxes; they run solo, the rest as a batch")
        for m in bad:
            run_solo_until_done(cfg, plan, m)
        rest = [m for m in batch if m.slot not in err.members]
        if rest:
            resolve(cfg, plan, rest, label + " rest")
    except SimulationError as err:
        half = len(batch) // 2
        log(f"{label} stopped ({err}); resolving it in halves of {half} and {len(batch) - half}")
        resolve(cfg, plan, batch[:half], label + " a")
        resolve(cfg, plan, batch[half:], label + " b")


def pending_slots(cfg, root: Path) -> list[tuple[int, str, int]]:
    ds = cfg.dataset
    return [s for s in slots(ds) if s[0] % ds.num_shards == ds.shard and not layout.work_path(root, s[0]).exists()]


def generate(cfg) -> Path:
    """Make (or complete) the dataset of ``cfg``; returns the dataset folder."""
    from .merge import merge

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
    groups: dict = {}
    for m in members:
        key = batch_key(m.scene)
        groups.setdefault(key if key is not None else ("solo", m.slot), []).append(m)
    B = ds.batch_size
    if B == "auto":
        n = members[0].scene.state.n if members else 1
        B = auto_batch_size(n, cfg.device, len(members), ds.max_batch)
    batches = []
    for key, ms in groups.items():
        size = 1 if key[0] == "solo" else int(B)
        batches += [ms[i:i + size] for i in range(0, len(ms), size)]
    for bi, batch in enumerate(batches):
        resolve(cfg, plan, batch, f"batch {bi + 1}/{len(batches)}")
    log(f"this job: {len(todo)} trajectories in {time.perf_counter() - t_start:.1f} s")
    if ds.merge:
        merge(plan.root)
    return plan.root
