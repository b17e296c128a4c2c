#!/usr/bin/env python3
"""GPU correctness checks (run on a machine with a CUDA device):

  python tests/gpu/gpu_checks.py [--out DIR] [--H 20] [--t-end 0.3]

1. the CUDA-vs-torch neighbour backend equality: tests/gpu/gpu_check_neighbors.py --quick, when it
   exists (the neighbour extension's own check);
2. the 2D dam break on the GPU (compiled + CUDA graphs, and eager) against the same run on the CPU
   (eager), float32 and float64: front position and P1 wall pressure at every frame.
   Tolerances: float64  |d front| <= 1e-6 H,   |d P1| <= 1e-4 rho0 g H
               float32  |d front| <= 0.5 dx,   |d P1| <= 0.05 rho0 g H
   (float32 round-off differs between devices: different reduction orders and fused kernels; the
   differences grow in the splash but stay below these bounds up to t = 0.3 s at H/dx = 20;
   the front reaches the right wall at t ~ 0.77 s, so P1 is 0 in both runs up to 0.3 s: pass
   --t-end 0.9 to compare impact pressures too; the float32 runs of
   results/gpu_checks/gpu_checks_h200_2026-12-15_1927.json stay within these bounds to t = 0.9 s).
Writes DIR/gpu_checks.json (DIR = --out, else $OUT, else .); exit status 1 when a check fails.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", ".."))  # the checkout's torchsph

from omegaconf import OmegaConf  # noqa: E402

from torchsph.app import build_scene, compose  # noqa: E402
from torchsph.runner import Runner  # noqa: E402
from torchsph.solver import Solver  # noqa: E402


def dam_break_series(device, dtype, H, t_end, n_frames, over):
    cfg = compose([f"scene.H_over_dx={H}"])
    scene = build_scene(cfg)
    scfg = OmegaConf.to_object(cfg.solver)  # plain SolverConfig: keys beyond the schema may be set
    for k, v in over.items():
        setattr(scfg, k, v)
    sol = Solver(scene, scfg, device, dtype)
    r = Runner(sol).start()
    out = []
    t0 = time.perf_counter()
    for k in range(1, n_frames + 1):
        t = t_end * k / n_frames
        r.advance_to(t)
        s = r.frame_state()
        d = scene.diagnostics(s, t)
        out.append((t, float(d["front_x"]), float(d["p_wall_P1"])))
    return out, time.perf_counter() - t0, scene, r.step_count


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=os.environ.get("OUT", "."))
    ap.add_argument("--H", type=float, default=20)
    ap.add_argument("--t-end", type=float, default=0.3)
    ap.add_argument("--frames", type=int, default=6)
    ap.add_argument("--nb-timeout", type=float, default=400)
    ap.add_argument("--paths", default="graphs,step,eager",
                    help="GPU paths to compare with the CPU: graphs (compiled + CUDA graphs), step (the same "
                         "with solver.compile_scope=step), eager")
    ap.add_argument("--dtypes", default="float64,float32")
    ap.add_argument("--no-neighbors", action="store_true", help="skip gpu_check_neighbors.py")
    a = ap.parse_args()
    paths = {"graphs": ("gpu compiled+graphs", {"compile": True, "cuda_graphs": True, "compile_scope": "rhs"}),
             "step": ("gpu compiled+graphs, compile_scope=step",
                      {"compile": True, "cuda_graphs": True, "compile_scope": "step"}),
             "eager": ("gpu eager", {"compile": False, "cuda_graphs": False})}
    chosen = [paths[k] for k in a.paths.split(",") if k]
    res = {"checks": [], "neighbors": None}
    ok_all = True
    nb = os.path.join(os.path.dirname(os.path.abspath(__file__)), "gpu_check_neighbors.py")
    if os.path.exists(nb) and not a.no_neighbors:
        try:
            p = subprocess.run([sys.executable, nb, "--quick", "--out", a.out], capture_output=True, text=True,
                               timeout=a.nb_timeout)
            res["neighbors"] = {"rc": p.returncode, "tail": p.stdout[-3000:] + p.stderr[-2000:]}
            print("gpu_check_neighbors.py rc", p.returncode, flush=True)
            ok_all &= p.returncode == 0
        except subprocess.TimeoutExpired:
            res["neighbors"] = {"rc": None, "tail": f"timed out after {a.nb_timeout} s"}
            print("gpu_check_neighbors.py timed out", flush=True)
            ok_all = False
    os.makedirs(a.out, exist_ok=True)

    def write():  # after every check: a time limit keeps what ran
        with open(os.path.join(a.out, "gpu_checks.json"), "w") as f:
            json.dump(res, f, indent=1)

    for dtype in [getattr(torch, d) for d in a.dtypes.split(",") if d]:
        cpu, w_cpu, scene, n_cpu = dam_break_series("cpu", dtype, a.H, a.t_end, a.frames, {"compile": False})
        rgh = scene.rho0 * scene.meta["g"] * scene.meta["H"]
        tol_f = 1e-6 * scene.meta["H"] if dtype == torch.float64 else 0.5 * scene.dx
        tol_p = 1e-4 * rgh if dtype == torch.float64 else 0.05 * rgh
        for name, over in chosen:
            gpu, w_gpu, _, n_gpu = dam_break_series("cuda", dtype, a.H, a.t_end, a.frames, over)
            df = max(abs(x[1] - y[1]) for x, y in zip(cpu, gpu))
            dp = max(abs(x[2] - y[2]) for x, y in zip(cpu, gpu))
            ok = df <= tol_f and dp <= tol_p and n_cpu == n_gpu
            ok_all &= ok
            rec = {"dtype": str(dtype), "path": name, "max_dfront_m": df, "tol_front_m": tol_f, "max_dP1_Pa": dp,
                   "tol_P1_Pa": tol_p, "steps_cpu": n_cpu, "steps_gpu": n_gpu, "wall_cpu_s": w_cpu, "wall_gpu_s": w_gpu,
                   "ok": ok, "final_cpu": cpu[-1], "final_gpu": gpu[-1]}
            res["checks"].append(rec)
            print(json.dumps(rec), flush=True)
            write()
    write()
    print("ALL OK" if ok_all else "SOME CHECKS FAILED", flush=True)
    sys.exit(0 if ok_all else 1)


if __name__ == "__main__":
    main()
