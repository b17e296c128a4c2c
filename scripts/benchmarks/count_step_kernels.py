#!/usr/bin/env python3
"""Count the work a time step launches under each ``solver.compile_scope`` (no timing).

  python scripts/benchmarks/count_step_kernels.py [--device cpu|cuda] [--H 20] [--report results/benchmarks/step_kernel_counts]

At small N a GPU step costs about one kernel launch per operation, whatever the particle count, so
the number of operations per step is the per-step floor (about 0.45 ms below 1e5 particles on an
H100 under compile_scope=rhs). This script runs the two CUDA-graph bodies of a 2D dam break (the
rebuild step: wrap, cell list, reorder and the step; the plain step) once each, *without* capturing
them, under torch.profiler, and counts:

- on a CPU: the operations that do work (aten ops other than views and allocations, the custom ops
  of the fused kernels and the neighbour list, and the loops inductor generated; inductor's own
  bookkeeping is left out). It needs no GPU, so the effect of a compile scope can be seen on a CPU;
  a GPU may split an inductor loop into more than one kernel, so a GPU count can be higher.
- on CUDA: the device kernels (profiler CUDA events), which is what a graph replay launches.

It prints a table and writes REPORT.md / REPORT.json.
"""
from __future__ import annotations

import argparse
import datetime
import os
import sys
from collections import Counter

import torch
import torch._inductor.config as inductor_config

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", ".."))  # the checkout's torchsph

from omegaconf import OmegaConf  # noqa: E402

from torchsph.app import build_scene, compose  # noqa: E402
from torchsph.graphs import direct_replay, set_capture  # noqa: E402
from torchsph.io import write_report  # noqa: E402

# aten ops that launch no work (views, metadata, allocations)
NO_WORK = {"empty", "empty_strided", "empty_like", "view", "as_strided", "reshape", "alias", "unsqueeze", "squeeze",
           "select", "slice", "expand", "t", "transpose", "permute", "detach", "lift_fresh", "_unsafe_view",
           "resolve_conj", "resolve_neg", "unbind", "split", "split_with_sizes", "narrow", "_reshape_alias"}
BOOKKEEPING = ("##", "Torch-Compiled", "CompiledFunction", "TorchDynamo", "Compiled", "Pregraph", "AOTDispatcher",
               "dynamo", "cudaStreamIsCapturing", "cudaLaunchKernel")


def _in_guard(e) -> bool:
    p = e.cpu_parent
    while p is not None:
        if p.name.startswith("TorchDynamo Cache Lookup"):
            return True
        p = p.cpu_parent
    return False


def count(scope: str, device: torch.device, H: int, dtype=torch.float32) -> dict:
    """The counts of one compile scope (the CUDA-graph bodies called directly: call
    ``torchsph.graphs.set_capture(direct_replay)`` first, as ``main`` does)."""
    cfg = compose(["scene=dam_break", f"scene.H_over_dx={H}"])
    scfg = OmegaConf.to_object(cfg.solver)
    scfg.compile, scfg.compile_scope = True, scope
    # inductor's C++ loops show up in the profile (set for this count only)
    with inductor_config.patch({"cpp.enable_kernel_profile": device.type == "cpu"}):
        return _count(cfg, scfg, scope, device, dtype)


def _count(cfg, scfg, scope, device, dtype) -> dict:
    from torch.profiler import ProfilerActivity, profile

    from torchsph.runner import Runner
    from torchsph.solver import Solver

    sol = Solver(build_scene(cfg), scfg, device, dtype)
    # the CUDA-graph path, bodies called directly (a CPU has no graphs; on CUDA the profile of a
    # direct call lists each kernel that the graph would replay)
    sol.use_graphs, sol.graph_rebuild = True, True
    run = Runner(sol, max_steps=3).start()
    run.advance_to(1e9)
    g = sol.graphs
    out = {"scope": scope, "device": str(device), "particles": g.N,
           "interactions": sol.interactions, "neighbors": sol.backend}
    acts = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if device.type == "cuda" else [])
    for name, body in g.bodies().items():
        body()  # a first call outside the profile (a body the run has not called yet compiles here)
        with profile(activities=acts) as prof:
            body()
            if device.type == "cuda":
                torch.cuda.synchronize()
        c = Counter()
        for e in prof.events():
            if device.type == "cuda":
                if e.device_type == torch.autograd.DeviceType.CUDA:
                    c[e.name] += 1
                continue
            parent = e.cpu_parent
            if parent is not None and not parent.name.startswith(BOOKKEEPING):
                continue  # counted through its parent
            if _in_guard(e):
                continue  # dynamo's guard checks run on the host, and not at all in a graph replay
            n = e.name
            if n.startswith(BOOKKEEPING) or (n.startswith("aten::") and n[6:].split(".")[0] in NO_WORK):
                continue
            c[n] += 1
        out[name] = sum(c.values())
        out[name + "_top"] = dict(c.most_common(8))
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--H", type=int, default=20, help="dam-break resolution H/dx (the count does not depend on it)")
    ap.add_argument("--report", default=os.path.join(os.path.dirname(__file__), "..", "..", "results", "benchmarks", "step_kernel_counts"))
    a = ap.parse_args(argv)
    dev = torch.device(a.device)
    set_capture(direct_replay)
    rows = [count(s, dev, a.H) for s in ("rhs", "step")]
    what = "device kernels (torch.profiler CUDA events)" if dev.type == "cuda" else \
        "operations that do work (aten ops other than views and allocations, custom ops, inductor loops)"
    date = datetime.datetime.now().isoformat(timespec="seconds")
    name = torch.cuda.get_device_name(dev) if dev.type == "cuda" else "CPU"
    lines = ["# Work launched per time step, by compile scope", "",
             f"`python scripts/benchmarks/count_step_kernels.py --device {a.device} --H {a.H}` on {name}, torch "
             f"{torch.__version__}, {date}. 2D dam break, {rows[0]['particles']} particles, float32, "
             f"interactions {rows[0]['interactions']}, neighbours {rows[0]['neighbors']}; the CUDA-graph "
             f"bodies called once each without capture. Counted: {what}.", "",
             "| compile_scope | rebuild step | step on a kept list |", "| --- | ---: | ---: |"]
    lines += [f"| {r['scope']} | {r['rebuild_step']} | {r['step']} |" for r in rows]
    lines += ["", "Most frequent, rebuild step:"]
    lines += [f"- {r['scope']}: {r['rebuild_step_top']}" for r in rows]
    for r in rows:
        r.update(date=date, torch=torch.__version__, device_name=name)
    write_report(a.report, "\n".join(lines) + "\n", rows)


if __name__ == "__main__":
    main()
