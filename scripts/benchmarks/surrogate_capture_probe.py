"""Which part of a GNS training step a CUDA graph can record: each part captured on its own.

    python scripts/benchmarks/surrogate_capture_probe.py --dataset DIR/2D_DAM_5570_... --out OUT/probe.json

Parts, each recorded in its own process (a failed capture then spoils nothing else) after two
warm-up calls on a side stream, and replayed once against an eager call of the same part:

  graph          the radius graph of the last input frame (``RadiusGraph``, cuda backend)
  features       graph, node and edge features
  forward        ``Simulator.accelerations`` under no_grad (graph, features, GNS)
  backward       forward with gradients, the loss and ``loss.backward()`` (no optimiser)
  optimizer      backward, then the AdamW step (capturable, its learning rate a device tensor)
  step_plain     the whole training step of ``GraphedTrainStep`` (snapshot copy, backward, AdamW,
                 outputs), recorded by a plain ``torch.cuda.graph`` after a plain warm-up
  step           the whole training step as ``train.cuda_graph`` records it
                 (``torchsph.surrogate.capture.cuda_graph_capture``: last warm-up under the sync
                 check, recorded on the warm-up's stream)

For each: ok, or the error's first line and the innermost frames of its traceback, with the
capture mode (``--modes``: global, thread_local, relaxed). ``--layout`` and ``--compile`` as in
surrogate_step_time.py. Writes OUT (JSON: card, torch, date, a row per part and mode).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
import traceback
from pathlib import Path
from types import SimpleNamespace

import torch

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

PARTS = ("graph", "features", "forward", "backward", "optimizer", "step_plain", "step")


def _part(module, opt, batch, part: str):
    """The body of ``part`` on the static tensors of ``batch`` (a closure without arguments)."""
    from torchsph.surrogate.features import edge_features, edge_features_compact, node_features

    sim = module.simulator(batch["position"].device)
    I = module.I
    pos = batch["position"].float()
    ptype = batch["particle_type"].long()
    win = pos[:, :, :I]
    B, N, _, dim = win.shape
    out = {}

    def graph():
        out["g"] = sim.graph(win[:, :, -1], ptype != -1)

    def features():
        g = sim.graph(win[:, :, -1], ptype != -1)
        flat = win.reshape(B * N, I, dim)
        out["nodes"] = node_features(flat, sim.norm, sim.info, sim.domain, sim.info.force_fn)
        out["edges"] = (edge_features(flat[:, -1], g.senders, g.mask, sim.info.radius, sim.domain) if g.edges is None
                        else edge_features_compact(flat[:, -1], g.edges, sim.info.radius, sim.domain))

    def forward():
        with torch.no_grad():
            out["acc"] = sim.accelerations(win, ptype)[0]

    def backward():
        opt.zero_grad(set_to_none=True)
        loss, _ = module.loss_on_windows(pos, pos, ptype, 0)
        loss.backward()
        out["loss"] = loss.detach()

    def optimizer():
        backward()
        opt.step()

    return {"graph": graph, "features": features, "forward": forward, "backward": backward,
            "optimizer": optimizer}[part], out


def plain_capture(step, body, warmup: int = 2):
    """A GraphedTrainStep capture hook without the sync check or the warm-up's stream: warm-up calls
    on a side stream, the state put back, then ``torch.cuda.graph`` on its own stream, global mode."""
    from torchsph.graphs import record_graph

    return record_graph(step, body, step.state_tensors(), warmup, capture_error_mode="global")


def probe_one(dataset: Path, part: str, mode: str, layout: str, compile_: bool) -> dict:
    sys.path.insert(0, str(ROOT / "scripts" / "benchmarks"))
    from surrogate_step_time import _batches, module_and_optimizer

    from torchsph.graphs import record_graph
    from torchsph.surrogate.capture import GraphedTrainStep

    torch.manual_seed(0)
    # the whole-step parts need the capturable AdamW that scope "step" makes
    module, opt, windows = module_and_optimizer(dataset, "cuda", compile_, {}, part != "backward", "auto", 2.0,
                                                layout=layout, graph_scope="step")
    batches = _batches(windows, "cuda", 1, 2)
    row = {"part": part, "mode": mode, "layout": layout, "compile": compile_}
    try:
        for g in opt.param_groups:  # as GraphedTrainStep makes it: a learning rate the graph reads
            if part != "backward" and not torch.is_tensor(g["lr"]):
                g["lr"] = torch.tensor(float(g["lr"]), dtype=torch.float32, device="cuda")
        if part in ("step", "step_plain"):
            gs = GraphedTrainStep(module, opt, plain_capture if part == "step_plain" else None)
            for i in range(3):  # eager first step (Adam's state), then the recording, then a replay
                gs(batches[i % 2], i)
            torch.cuda.synchronize()
            row.update(ok=True, captures=gs.captures, eager_steps=gs.eager_steps)
            return row
        # a first eager step gives the optimiser its state and the graph its capacities
        body, out = _part(module, opt, batches[0], "backward")
        body()
        opt.step()
        body, out = _part(module, opt, batches[0], part)
        g = record_graph(SimpleNamespace(pool=None), body, [], 2, capture_error_mode=mode)
        g.replay()
        torch.cuda.synchronize()
        row["ok"] = True
    except Exception as err:  # the point of the probe: say where it fails
        frames = traceback.extract_tb(err.__traceback__)
        row.update(ok=False, error=f"{type(err).__name__}: {str(err).splitlines()[0][:200]}",
                   where=[f"{f.filename.split('/')[-1]}:{f.lineno} {f.name}: {(f.line or '')[:100]}" for f in frames[-8:]])
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", type=Path, required=True)
    ap.add_argument("--parts", default=",".join(PARTS))
    ap.add_argument("--modes", default="global,relaxed")
    ap.add_argument("--layout", choices=["dense", "compact"], default="dense")
    ap.add_argument("--compile", action="store_true")
    ap.add_argument("--timeout", type=float, default=180.0, help="seconds per part")
    ap.add_argument("--one", nargs=2, default=None, help=argparse.SUPPRESS)  # part mode: run in this process
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args(argv)
    if a.one is not None:
        print("ROW " + json.dumps(probe_one(a.dataset, a.one[0], a.one[1], a.layout, a.compile)), flush=True)
        return 0
    if not torch.cuda.is_available():
        print("surrogate_capture_probe.py: needs a CUDA device", file=sys.stderr)
        return 2
    jobs = [(p, m) for p in a.parts.split(",") for m in (a.modes.split(",") if not p.startswith("step") else ["-"])]
    base = [sys.executable, str(Path(__file__).resolve()), "--dataset", str(a.dataset), "--layout", a.layout]
    if a.compile:
        base.append("--compile")
    # side by side: small parts, one GPU; JAX (a dataset's force.py) kept off the GPU
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    procs = [(job, subprocess.Popen(base + ["--one", *job], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                    env=env)) for job in jobs]
    res = {"gpu": torch.cuda.get_device_name(), "torch": torch.__version__, "date": time.strftime("%Y-%m-%d %H:%M"),
           "dataset": str(a.dataset), "rows": []}
    for (part, mode), pr in procs:
        try:
            so, se = pr.communicate(timeout=a.timeout)
            rows = [json.loads(line[4:]) for line in so.splitlines() if line.startswith("ROW ")]
            row = rows[-1] if rows else {"part": part, "mode": mode, "ok": False, "error": f"exit {pr.returncode}: {se.strip()[-400:]}"}
        except subprocess.TimeoutExpired:
            pr.kill()
            row = {"part": part, "mode": mode, "ok": False, "error": f"timeout after {a.timeout:.0f} s"}
        res["rows"].append(row)
        print(json.dumps(row), flush=True)
        if a.out is not None:
            a.out.parent.mkdir(parents=True, exist_ok=True)
            a.out.write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
