#!/usr/bin/env python3
"""Fused interaction kernel against the pair-sum path (and the CPU build), on random states.

    python tests/gpu/gpu_check_fused.py [--out DIR] [--device cuda]

For the 2D dam break (H/dx = 30), the hydrostatic tank (both forms of the density diffusion's
hydrostatic correction), the 3D dam break (6 across H) and the pressure wave (dx = 1 mm: internal
energy with AV heating, polynomial EOS, artificial stress, with and without the
kernel-gradient-corrected continuity and pressure terms, and without the stress), both
kernels, float32 and float64: velocities perturbed by N(0, 0.3 m/s), densities by 1 % (the pressure
wave: N(0, 5 m/s) and 1e-4, so that p has both signs and the AV is of the order of p/rho^2), then the
wall pressure and the rates dρ/dt, dv/dt, de/dt (fluid rows) from solver.interactions=fused and =pairs on the same
neighbour list (and fused on the CPU for the same inputs). Then the spray model's parts of the
pass (torchsph.spray.AmbientSpray added to each scene, a random fifth of the fluid marked and
reset to the ambient state): dρ/dt, dv/dt with the extra viscosity and the support moment
(``spray_*``, ``moment``, and their CPU comparisons). Pass: max |fused - pairs| / max |pairs|
<= 1e-11 (float64), 2e-5 (float32). On a GPU every check runs for each --tpr (threads per
neighbour row of the CUDA kernels, solver.threads_per_row; default 1,4). Writes
DIR/gpu_check_fused.json; exit 1 on a failure.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys

import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", ".."))  # the checkout's torchsph

from omegaconf import OmegaConf  # noqa: E402

from torchsph.app import build_scene, compose  # noqa: E402
from torchsph.solver import Solver  # noqa: E402
from torchsph.spray import AmbientSpray  # noqa: E402

TOL = {torch.float64: 1e-11, torch.float32: 2e-5}
SCENES = (["scene.H_over_dx=30"], ["scene=hydrostatic", "scene.resolution=20"],
          ["scene=hydrostatic", "scene.resolution=20", "scene.dd_hydrostatic=linear"],
          ["scene=dam_break_3d", "scene.resolution=6"],
          ["scene=pressure_wave", "scene.dx=0.001", "scene.kernel_correction=true", "scene.tensile_correction=true"],
          ["scene=pressure_wave", "scene.dx=0.001", "scene.kernel_correction=false", "scene.tensile_correction=true"],
          ["scene=pressure_wave", "scene.dx=0.001", "scene.kernel_correction=false", "scene.tensile_correction=false"])
# perturbation of the state per scene: (velocity standard deviation m/s, relative density standard deviation)
PERTURB = {"pressure_wave": (5.0, 1e-4)}
FIELDS = ("p_wall", "drho", "dv", "de", "cpu_vs_gpu_dv", "cpu_vs_gpu_drho", "cpu_vs_gpu_de", "spray_drho", "spray_dv",
          "moment", "cpu_vs_gpu_spray_dv", "cpu_vs_gpu_moment")


def solver(ov, mode, device, dtype, kernel, tpr=1):
    """The solver of scene ``ov`` with AmbientSpray among its terms (the plain right-hand side is
    the scene's own: the term adds nothing until the sound speeds of its pairs are passed)."""
    cfg = compose(list(ov) + [f"solver.kernel={kernel}"])
    scene = build_scene(cfg)
    if not any(isinstance(x, AmbientSpray) for x in scene.terms):
        scene = dataclasses.replace(scene, terms=scene.terms + (AmbientSpray(rho_ambient=scene.rho0),))
    sc = OmegaConf.to_object(cfg.solver)
    sc.interactions, sc.compile, sc.threads_per_row = mode, False, int(tpr)
    return Solver(scene, sc, device, dtype)


def rel(x, y):
    return float((x - y).abs().max() / y.abs().max().clamp(min=1e-300))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--out", default=os.environ.get("OUT", "."))
    ap.add_argument("--tpr", default="1,4",
                    help="threads per neighbour row of the CUDA kernels to check (solver.threads_per_row), comma list")
    a = ap.parse_args()
    dev = torch.device(a.device)
    results, ok = [], True
    tprs = [t for t in a.tpr.split(",") if t] if dev.type == "cuda" else ["1"]
    for tpr, ov in [(t, o) for t in tprs for o in SCENES]:
        for kernel in ("wendland_c2", "cubic_spline"):
            for dtype in (torch.float64, torch.float32):
                pa, fu = solver(ov, "pairs", dev, dtype, kernel), solver(ov, "fused", dev, dtype, kernel, tpr)
                assert fu.fused is not None and pa.fused is None
                s = pa.initial_state()
                g = torch.Generator().manual_seed(1)
                sv, sr = PERTURB.get(pa.scene.name, (0.3, 0.01))
                s = s.replace(vel=s.vel + sv * torch.randn(s.vel.shape, generator=g, dtype=dtype).to(dev),
                              rho=s.rho * (1 + sr * torch.randn(s.rho.shape, generator=g, dtype=dtype).to(dev)))
                s = s.replace(p=pa.scene.eos.pressure(s.rho, s.e), cs=pa.scene.eos.sound_speed(s.rho, s.e))
                nb = pa.allocate(s)
                s = s.permute(nb.order)
                t = torch.zeros((), dtype=torch.float64, device=dev)
                sa, ra = pa.rhs(s, t, nb)
                sb, rb = fu.rhs(s, t, nb)
                fl = s.ptype == 0  # fluid rows (the fused kernel gives fixed walls zero rates)
                rec = {"scene": " ".join(ov), "tpr": int(tpr), "kernel": kernel, "dtype": str(dtype), "N": s.n, "K": nb.max_neighbors,
                       "p_wall": rel(sb.p, sa.p), "drho": rel(rb.drho_dt[fl], ra.drho_dt[fl]),
                       "dv": rel(rb.dv_dt[fl], ra.dv_dt[fl])}
                if (ra.de_dt is None) != (rb.de_dt is None):
                    rec["de"] = float("inf")  # one path made de/dt, the other did not
                elif ra.de_dt is not None:
                    rec["de"] = rel(rb.de_dt[fl], ra.de_dt[fl])
                if dev.type == "cuda":
                    cpu = solver(ov, "fused", "cpu", dtype, kernel)
                    nb_cpu = nb.to("cpu") if hasattr(nb, "to") else type(nb)(
                        nb.idx.cpu(), nb.count.cpu(), nb.overflow.cpu(), nb.order.cpu(), nb.max_neighbors,
                        nb.cell_capacity)
                    sc_, rc_ = cpu.rhs(s.to("cpu", dtype), t.cpu(), nb_cpu)
                    rec["cpu_vs_gpu_dv"] = rel(rb.dv_dt.cpu(), rc_.dv_dt)
                    rec["cpu_vs_gpu_drho"] = rel(rb.drho_dt.cpu(), rc_.drho_dt)
                    if rb.de_dt is not None:
                        rec["cpu_vs_gpu_de"] = rel(rb.de_dt.cpu(), rc_.de_dt) if rc_.de_dt is not None else float("inf")
                # the spray model's parts of the pass: a random fifth of the fluid marked
                marked = fl & (torch.rand(s.n, generator=g) < 0.2).to(dev)
                ss = fu.spray.reset(s, marked, fu.scene.eos)
                cs = fu.spray.sound_speed_of_pairs(ss, marked)
                _, rsa, ma = pa.rhs(ss, t, nb, cs, True)
                _, rsb, mb = fu.rhs(ss, t, nb, cs, True)
                rec.update(spray_marked=int(marked.sum()), spray_drho=rel(rsb.drho_dt[fl], rsa.drho_dt[fl]),
                           spray_dv=rel(rsb.dv_dt[fl], rsa.dv_dt[fl]), moment=rel(mb[fl], ma[fl]),
                           spray_dv_change=rel(rb.dv_dt[fl], rsb.dv_dt[fl]))
                if dev.type == "cuda":
                    _, rsc, mc = cpu.rhs(ss.to("cpu", dtype), t.cpu(), nb_cpu, cs.cpu(), True)
                    rec["cpu_vs_gpu_spray_dv"] = rel(rsb.dv_dt.cpu(), rsc.dv_dt)
                    rec["cpu_vs_gpu_moment"] = rel(mb.cpu(), mc)
                worst = max(v for k, v in rec.items() if k in FIELDS)
                # the extra viscosity must act (a fifth of the fluid marked changes dv/dt)
                rec["pass"] = worst <= TOL[dtype] and rec["spray_dv_change"] > 1e-4
                ok &= rec["pass"]
                results.append(rec)
                print(json.dumps(rec), flush=True)
    os.makedirs(a.out, exist_ok=True)
    with open(os.path.join(a.out, "gpu_check_fused.json"), "w") as f:
        json.dump({"pass": ok, "results": results}, f, indent=1)
    print("fused check:", "PASS" if ok else "FAIL")
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
