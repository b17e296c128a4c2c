#!/usr/bin/env python3
"""The largest fluid speed of the 2D dam break and where it occurs: spray or resolved liquid.

  python scripts/benchmarks/spray_speed.py --out results/spray/h100 --device cuda --res 50 100
  python scripts/benchmarks/spray_speed.py --out /tmp/spray --res 50 --restart outputs/h50 --t0 2.0   (CPU)

For each resolution H/dx of ``--res`` and each variant of ``--variants`` (``ambient_spray``:
``scene.ambient_spray=true``, spray particles held at the ambient state, torchsph.spray, the
dataset recipes' model; ``elastic``: ``scene.ambient_spray=false``, the scene's default) the reference column (``scene=dam_break``,
H = 1 m) runs to ``--t-end`` (4 s). At every output frame (0.01 s) it records the fastest fluid
particle: its speed, the number of fluid and wall particles within the kernel support (2h) and its
support moment tr(M_i)/d (torchsph.spray.support_moment); the number of spray particles (moment
below the scene's ``spray_moment``); and the particles retired. Per run it reports
  vmax            the largest fluid speed over the run (m/s), with its time, position, neighbours
  vmax_resolved   the same over particles with at least 4 neighbours within 2h (the bulk and the jet)
  vmax_spray      over particles with at most 3
  max_energy_gain_while_spray  the largest gain of specific mechanical energy v^2/2 + g y (J/kg) of a
                  particle while it stays under 4 neighbours, since the frame it was first seen so
                  (frames 0.01 s apart), and sqrt(2 gain) as a speed: free fall and an elastic
                  rebound keep it, a kick by its interactions adds to it
against the front speed 2 sqrt(g H) = 6.26 m/s. A plunging jet may exceed it by free fall
(about sqrt(2 g 2H) = 6.3 m/s more over a fall of 2H), spray should not.

``--restart DIR --t0 T`` starts every run from the frame at time T of DIR/trajectory.h5 (a run
of the same resolution) instead of t = 0. Results: OUT/spray_speed.json (a list of records, with
the device, torch version and date), written after every run.
"""
from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import platform
import sys
import time
from pathlib import Path

import torch

REPO = os.path.abspath(os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", ".."))
sys.path.insert(0, REPO)  # the checkout's torchsph

VARIANTS = {"ambient_spray": ["scene.ambient_spray=true"], "elastic": ["scene.ambient_spray=false"]}
RESOLVED_NEIGHBOURS = 4  # at least this many particles within 2h: "resolved"


def _restart_state(sol, traj: Path, t0: float):
    """The solver's initial state with pos, vel and rho of the frame at t0 of a trajectory.h5."""
    import h5py

    with h5py.File(traj, "r") as f:
        g = f[sorted(f.keys())[0]]
        times = g["time"][:]
        k = int(abs(times - t0).argmin())
        if abs(times[k] - t0) > 1e-6:
            raise SystemExit(f"no frame at t = {t0} s in {traj} (nearest {times[k]:.4f} s)")
        pos, vel, rho = (torch.as_tensor(g[n][k]) for n in ("position", "velocity", "density"))
    s = sol.initial_state()
    if pos.shape[0] != s.n:
        raise SystemExit(f"{traj} has {pos.shape[0]} particles, the scene {s.n}: another resolution")
    dt, dev = s.pos.dtype, s.pos.device
    s = s.replace(pos=pos.to(dev, dt), vel=vel.to(dev, dt), rho=rho.to(dev, dt))
    eos = sol.scene.eos
    return s.replace(p=eos.pressure(s.rho, s.e), cs=eos.sound_speed(s.rho, s.e)), float(times[k])


def run_one(res: float, variant: str, args) -> dict:
    from torchsph.app import build_scene, compose
    from torchsph.errors import SimulationError
    from torchsph.runner import Runner
    from torchsph.solver import Solver
    from torchsph.spray import DEFAULT_MIN_MOMENT, support_moment
    from torchsph.state import FLUID, RETIRED
    from torchsph.terms import make_pairs

    cfg = compose(["scene=dam_break", f"scene.H_over_dx={res:g}", f"scene.t_end={args.t_end}", f"device={args.device}",
                   f"dtype={args.dtype}"] + VARIANTS[variant] + list(args.set))
    scene = build_scene(cfg)
    sol = Solver(scene, cfg.solver, args.device, getattr(torch, args.dtype), tuple(cfg.run.density_bounds),
                 max_retired_fraction=1.0)
    t0, s0 = 0.0, None
    if args.restart:
        s0, t0 = _restart_state(sol, Path(args.restart) / "trajectory.h5", args.t0)
    r = Runner(sol, cfg.run.sync_every, None).start(s0, t0=t0)
    thr = float(getattr(cfg.scene, "spray_moment", DEFAULT_MIN_MOMENT))
    g, H = float(cfg.scene.g), float(cfg.scene.H)
    rc = sol.kernel.support * sol.h
    best = {"all": None, "resolved": None, "spray": None}
    spray_max, frames = 0, 0
    # speed gained while under-resolved, per particle id: the speed at the frame it was first seen
    # with fewer than RESOLVED_NEIGHBOURS neighbours (the episode's start), until it is resolved again
    n0 = int(sol.initial_state().n) if s0 is None else int(s0.n)
    entry_e = torch.full((n0,), float("nan"), dtype=torch.float64)  # v^2/2 + g y at the episode's start
    entry_t = torch.full((n0,), float("nan"), dtype=torch.float64)
    gain_best = None
    wall0 = time.perf_counter()
    n_frames = int(round((args.t_end - t0) / scene.frame_dt))
    stopped = None
    for k in range(1, n_frames + 1):
        t = min(t0 + k * scene.frame_dt, args.t_end)
        try:
            r.advance_to(t)
        except SimulationError as err:  # a blow-up: what was measured up to it is kept
            stopped = f"t = {r.t:.4f} s: {err}"
            break
        s, nb = r.s, r.nbrs
        fluid = s.ptype == FLUID
        speed = torch.where(fluid, torch.linalg.vector_norm(s.vel, dim=1), torch.zeros_like(s.rho))
        pr = make_pairs(s.pos, nb, sol.kernel, sol.h, scene.domain)
        moment = support_moment(s, pr)
        near = (pr.r < rc) & (nb.idx < s.n)
        nf = (near & (pr.gather(s.ptype) == FLUID)).sum(1)
        nw = near.sum(1) - nf
        spray_max = max(spray_max, int((fluid & (moment < thr)).sum()))
        lone = (fluid & (nf + nw < RESOLVED_NEIGHBOURS)).cpu()
        ids = s.pid.cpu()
        lone_id = torch.zeros(n0, dtype=torch.bool)
        lone_id[ids] = lone
        e_id = torch.zeros(n0, dtype=torch.float64)  # specific mechanical energy, J/kg
        e_id[ids] = (0.5 * (s.vel.double() ** 2).sum(1) + g * s.pos[:, 1].double()).cpu()
        start = lone_id & entry_t.isnan()  # an episode starts
        entry_e = torch.where(start, e_id, entry_e)
        entry_t = torch.where(start, torch.full_like(entry_t, t), entry_t)
        entry_e = torch.where(lone_id, entry_e, torch.full_like(entry_e, float("nan")))  # resolved again: it ends
        entry_t = torch.where(lone_id, entry_t, torch.full_like(entry_t, float("nan")))
        # energy gained since the episode started (free fall and a wall's elastic rebound keep it;
        # a kick by the pressure of a too small support adds to it), as a speed sqrt(2 de)
        gain = torch.where(lone_id, e_id - entry_e, torch.full_like(e_id, -1.0))
        j = int(gain.argmax())
        if float(gain[j]) > (gain_best["energy_gain_J_per_kg"] if gain_best else 0.0):
            gain_best = {"energy_gain_J_per_kg": float(gain[j]), "as_speed": math.sqrt(2.0 * float(gain[j])),
                         "pid": j, "t": round(t, 4), "since": round(float(entry_t[j]), 4)}
        for key, sel in (("all", fluid), ("resolved", fluid & (nf + nw >= RESOLVED_NEIGHBOURS)),
                         ("spray", fluid & (nf + nw < RESOLVED_NEIGHBOURS))):
            if not bool(sel.any()):
                continue
            i = int(torch.where(sel, speed, torch.full_like(speed, -1.0)).argmax())
            v = float(speed[i])
            if best[key] is None or v > best[key]["speed"]:
                best[key] = {"speed": v, "t": round(t, 4), "pid": int(s.pid[i]), "pos": [float(x) for x in s.pos[i]],
                             "fluid_neighbours": int(nf[i]), "wall_neighbours": int(nw[i]),
                             "support_moment": float(moment[i])}
        frames += 1
    retired = int((r.s.ptype == RETIRED).sum())
    front = 2.0 * math.sqrt(g * H)
    rec = {"H_over_dx": res, "variant": variant, "t0": t0, "t_end": args.t_end, "frames": frames,
           "steps": r.step_count, "wall_s": round(time.perf_counter() - wall0, 1), "particles": int(r.s.n),
           "vmax": best["all"], "vmax_resolved": best["resolved"], "vmax_spray": best["spray"],
           "max_energy_gain_while_spray": gain_best,
           "vmax_over_front_speed": best["all"]["speed"] / front if best["all"] else None,
           "front_speed_2sqrt_gH": front, "retired": retired, "stopped": stopped, "spray_particles_max": spray_max,
           "spray_moment": thr, "device": args.device_name, "torch": torch.__version__,
           "date": datetime.date.today().isoformat(), "execution": sol.execution()}
    return rec


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True)
    ap.add_argument("--res", type=float, nargs="+", default=[50.0])
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    ap.add_argument("--t-end", type=float, default=4.0)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--dtype", default="float32")
    ap.add_argument("--restart", default=None, help="a run folder of the same resolution with trajectory.h5")
    ap.add_argument("--t0", type=float, default=0.0, help="with --restart: the frame time to start from (s)")
    ap.add_argument("--set", nargs="*", default=[], help="more overrides for every run (key=value)")
    args = ap.parse_args(argv)
    if args.restart and len(args.res) != 1:
        raise SystemExit("--restart needs one resolution")
    args.device_name = torch.cuda.get_device_name() if args.device.startswith("cuda") else \
        f"cpu ({platform.processor() or platform.machine()}, {torch.get_num_threads()} threads)"
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    records = []
    for res in args.res:
        for variant in args.variants:
            rec = run_one(res, variant, args)
            records.append(rec)
            print(json.dumps(rec), flush=True)
            (out / "spray_speed.json").write_text(json.dumps(records, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
