"""Time of one GNS training step and one forward pass on a dataset: eager / compiled / CUDA graph.

    python scripts/benchmarks/surrogate_step_time.py --dataset DIR/2D_DAM_5740_... --device cuda \
        --steps 50 --check --out results/benchmarks/surrogate_step_time.json

Variants (each measured under its own try/except: one that fails is a row with its error):
  eager           the GNSModule's step as Lightning runs it, fp32 and bf16 autocast (``--precision``)
  compiled        the same with the GNS under torch.compile (``--compile``)
  graph           the whole step recorded as CUDA graphs and replayed (train.cuda_graph;
                  torchsph.surrogate.capture), fp32 only (``--graph``)
  compiled+graph  both
For each: the GNSModule of GNS-``--num-mp-steps``-``--latent-size`` on training windows of the dataset
(batch ``--batch-size``), ``--warmup`` untimed steps, then ``--steps`` timed ones, the device
synchronised around the loop:
  forward_ms  model forward (graph, features, GNS) without gradient, per call; in the graph
              variants a CUDA graph of the forward on a static input, replayed
  step_ms     training step: noise, pushforward as drawn at step 0 (no unroll), loss, backward,
              the graph's overflow flag read (one host sync), AdamW step (``--fused``: auto =
              the fused kernel on CUDA); the eager variants in Lightning's order without its loop
              overhead, the graph variants through GraphedTrainStep
Each row also gives the graph's size on the first batch: particles, slots per row (K + 1, the
dense layout's capacity) and edges (self-edges included), so the padding is visible.
``--check``: per graph variant, ``--check-steps`` optimiser steps (with pushforward unrolls of 0 and
1 frames, so both graphs are recorded) from the same initial weights and batches, through the
recorded step and through the eager fp32 step with the same AdamW; prints and stores the largest
relative difference of the losses (over steps) and of the parameters (per tensor, max-norm).
``--capture direct`` replays by calling the body (no recording: the graph path on a CPU, for tests;
its times are not those of a graph). LagrangeBench reports 11.9 ms for a GNS-10-128 forward on DAM
2D on an A6000. Prints each row as it is measured; writes JSON (card as ``device`` and ``gpu``,
torch version, date) to --out.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def _sync(device):
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize()


def module_and_optimizer(dataset: Path, device: str, compile_: bool, model_overrides: dict, cuda_graph: bool = False,
                         fused: str = "auto", graph_safety: float = 2.0, unrolls: int = 0, layout: str = "dense",
                         graph_scope: str = "backward"):
    """(GNSModule of GNS-10-128 with ``model_overrides``, its AdamW, the train windows): the
    training setup that the step-time and profile scripts time (default noise; ``unrolls`` > 0:
    pushforward of 0 or ``unrolls`` frames with equal probability from step 1, else none). The
    AdamW is the training's (``torchsph.surrogate.module.adamw``): fused on CUDA unless ``fused``
    says otherwise, capturable for ``cuda_graph``."""
    from torchsph.surrogate.data import WindowDataset
    from torchsph.surrogate.model import GNSConfig
    from torchsph.surrogate.module import GNSModule, adamw

    model = {**GNSConfig().__dict__, **model_overrides}
    if unrolls > 0:
        push = {"pushforward_steps": [-1, 0], "pushforward_unrolls": [0, int(unrolls)], "pushforward_probs": [1.0, 1.0]}
    else:
        push = {"pushforward_steps": [-1], "pushforward_unrolls": [0], "pushforward_probs": [1.0]}
    train = {"noise_std": None, **push, "seed": 0, "cuda_graph": bool(cuda_graph), "cuda_graph_scope": graph_scope}
    optim = {"lr": 5e-4, "lr_final": 1e-6, "lr_decay_rate": 0.1, "lr_decay_steps": 1e5, "weight_decay": 1e-8,
             "fused": fused}
    module = GNSModule(model, train, optim, {"rollout_steps": 20},
                       {"backend": "auto", "safety": float(graph_safety), "layout": layout},
                       str(dataset), None, compile_).to(device)
    dev = torch.device(device)
    opt = adamw(module.model.parameters(), optim, dev, capturable=cuda_graph and graph_scope == "step" and dev.type == "cuda")
    return module, opt, WindowDataset(dataset, "train", module.I, int(unrolls))


def _batches(windows, device, batch: int, n: int = 8) -> list[dict]:
    from torchsph.surrogate.data import StepBatches

    it = iter(StepBatches(windows, batch, seed=0))
    return [{k: (v.to(device) if torch.is_tensor(v) else v) for k, v in next(it).items()} for _ in range(n)]


def _capture_fn(name: str):
    from torchsph.surrogate.capture import cuda_graph_capture, direct_replay

    return {"cuda": cuda_graph_capture, "direct": direct_replay}[name]


def eager_step_fn(module, opt, batches, amp):
    def step(i):  # as GNSModule.optimizer_step orders it: the overflow flag read after the backward is queued
        for _attempt in range(5):
            with amp:
                loss, overflow = module.loss_and_overflow(batches[i % len(batches)], i)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if not bool(overflow):
                break
            module.grow_graph()
        opt.step()
        return loss
    return step


def graphed_forward_fn(module, device, batches, capture: str):
    """forward(i): the forward on batch i, replayed from a CUDA graph of it on a static input
    (recorded anew when the radius graph overflows and grows)."""
    sim = module.simulator(device)
    I = module.I
    state = {}

    def record(b):
        pos = b["position"][:, :, :I].float().clone()
        ptype = b["particle_type"].clone()

        def body():
            with torch.no_grad():
                acc, g = sim.accelerations(pos, ptype)
                out["acc"], out["overflow"] = acc, g.overflow
        out: dict = {}
        if capture == "cuda":
            from types import SimpleNamespace

            from torchsph.graphs import record_graph

            replay = record_graph(SimpleNamespace(pool=None), body, [], 2).replay
        else:
            replay = body
        state.update(pos=pos, ptype=ptype, out=out, replay=replay)

    def forward(i):
        b = batches[i % len(batches)]
        if not state:
            record(b)
        state["pos"].copy_(b["position"][:, :, :I])
        state["ptype"].copy_(b["particle_type"])
        state["replay"]()
        return state["out"]["acc"]

    def check_overflow():
        if bool(state["out"]["overflow"]):
            module.grow_graph()
            state.clear()
            return True
        return False
    return forward, check_overflow


def graph_size(module, device, batch: dict) -> dict:
    """Particles, slots per row (K + 1) and edges of the radius graph of a batch's last input frame."""
    sim = module.simulator(device)
    pos = batch["position"][:, :, module.I - 1].float()
    g = sim.graph(pos, batch["particle_type"] != -1)
    out = {"slots": int(g.senders.shape[1]), "edges": int(g.mask.sum())}
    if g.edges is not None:
        out["edge_capacity"] = int(g.edges.mask.shape[0])
    return out


def measure(dataset: Path, device: str, compile_: bool, precision: str, steps: int, warmup: int, batch: int,
            model_overrides: dict, cuda_graph: bool = False, capture: str = "cuda", fused: str = "auto",
            graph_safety: float = 2.0, layout: str = "dense", matmul: str = "highest", graph_scope: str = "backward") -> dict:
    from torchsph.surrogate.capture import GraphedTrainStep

    torch.manual_seed(0)
    torch.set_float32_matmul_precision(matmul)
    module, opt, windows = module_and_optimizer(dataset, device, compile_, model_overrides, cuda_graph, fused,
                                                graph_safety, layout=layout, graph_scope=graph_scope)
    batches = _batches(windows, device, batch)
    amp = torch.autocast(device_type=torch.device(device).type, dtype=torch.bfloat16, enabled=precision == "bf16")
    out = {"variant": ("compiled+graph" if compile_ else "graph") if cuda_graph else ("compiled" if compile_ else "eager"),
           "compile": compile_, "cuda_graph": cuda_graph, "precision": precision, "batch_size": batch,
           "layout": layout, "matmul_precision": matmul, "graph_scope": graph_scope if cuda_graph else None,
           "optimizer": "fused" if any(g.get("fused") for g in opt.param_groups) else
           ("foreach" if torch.device(device).type == "cuda" else "loop")}
    if cuda_graph:
        graphed = GraphedTrainStep(module, opt, _capture_fn(capture), scope=graph_scope)
        step = graphed
        step_fn = lambda i: step(batches[i % len(batches)], i)  # noqa: E731
        forward, forward_overflow = graphed_forward_fn(module, device, batches, capture)
    else:
        step_fn = eager_step_fn(module, opt, batches, amp)
        sim = module.simulator(device)

        def forward(i):
            b = batches[i % len(batches)]
            with torch.no_grad(), amp:
                return sim.accelerations(b["position"][:, :, :module.I].float(), b["particle_type"])[0]
        forward_overflow = None
    for name, fn in (("forward_ms", forward), ("step_ms", step_fn)):
        for i in range(warmup):
            fn(i)
        _sync(device)
        if name == "forward_ms" and forward_overflow is not None and forward_overflow():
            for i in range(warmup):  # the forward's graph grew: record and warm it up again
                fn(i)
            _sync(device)
        t0 = time.perf_counter()
        for i in range(steps):
            fn(i)
        _sync(device)
        out[name] = (time.perf_counter() - t0) / steps * 1e3
    if cuda_graph:
        out["captures"] = graphed.captures
        out["eager_steps"] = graphed.eager_steps
    out["particles"] = int(windows.N)
    out.update(graph_size(module, device, batches[0]))
    return out


def check(dataset: Path, device: str, compile_: bool, n_steps: int, batch: int, model_overrides: dict,
          capture: str = "cuda", fused: str = "auto", graph_safety: float = 2.0, graph_scope: str = "backward") -> dict:
    """Largest relative differences between ``n_steps`` recorded steps and as many eager fp32
    steps (same initial weights, batches, AdamW), with pushforward unrolls of 0 and 1 frames."""
    from torchsph.surrogate.capture import GraphedTrainStep

    runs = {}
    for graphed in (False, True):
        torch.manual_seed(0)
        module, opt, windows = module_and_optimizer(dataset, device, compile_ and graphed, model_overrides, True,
                                                    fused, graph_safety, unrolls=1, graph_scope=graph_scope)
        batches = _batches(windows, device, batch)
        if graphed:
            gs = GraphedTrainStep(module, opt, _capture_fn(capture), scope=graph_scope)
            losses = [float(gs(batches[i % len(batches)], i)) for i in range(n_steps)]
            extra = {"captures": gs.captures, "eager_steps": gs.eager_steps}
        else:
            fn = eager_step_fn(module, opt, batches, torch.autocast(device_type=torch.device(device).type, enabled=False))
            losses = [float(fn(i).detach()) for i in range(n_steps)]
            extra = {}
        unrolls = [module.unrolls(i, batches[0]["position"].shape[2]) for i in range(n_steps)]
        runs[graphed] = (losses, [p.detach().clone() for p in module.model.parameters()], extra, unrolls)
    (le, pe, _, ue), (lg, pg, extra, _) = runs[False], runs[True]
    loss_rel = max(abs(a - b) / max(abs(a), 1e-30) for a, b in zip(le, lg))
    param_rel = max(float((a - b).abs().max() / a.abs().max().clamp(min=1e-30)) for a, b in zip(pe, pg))
    return {"variant": "check " + ("compiled+graph" if compile_ else "graph"), "steps": n_steps, "unrolls": ue,
            "loss_max_rel": loss_rel, "param_max_rel": param_rel, "eager_losses": le, "graph_losses": lg, **extra}


def _isolated(argv: list, k: int, timeout: float, job) -> dict:
    """Job k of this command line in a child process: its row, or one that says how it failed."""
    import subprocess

    kind, c, p, g, lay, mm = job
    name = ("compiled+graph" if c else "graph") if g else ("compiled" if c else "eager")
    base = {"variant": name if kind == "measure" else "check " + name, "compile": c, "cuda_graph": g, "precision": p,
            "layout": lay, "matmul_precision": mm}
    try:
        proc = subprocess.run([sys.executable, str(Path(__file__).resolve()), *argv, "--job", str(k)],
                              capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return {**base, "error": f"timeout after {timeout:.0f} s"}
    for line in reversed(proc.stdout.splitlines()):
        if line.startswith("ROW "):
            return json.loads(line[4:])
    return {**base, "error": f"exit {proc.returncode}: {proc.stderr.strip()[-500:]}"}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", type=Path, required=True)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--warmup", type=int, default=10)
    ap.add_argument("--batch-size", type=int, default=1)
    ap.add_argument("--compile", choices=["both", "off", "on"], default="both")
    ap.add_argument("--precision", choices=["both", "32", "bf16"], default="both", help="of the eager / compiled variants")
    ap.add_argument("--graph", choices=["both", "off", "on"], default="both",
                    help="on: only the graph variants; off: none; both: with the others")
    ap.add_argument("--capture", choices=["cuda", "direct"], default="cuda",
                    help="cuda: record CUDA graphs; direct: call the body at each replay (CPU tests)")
    ap.add_argument("--fused", choices=["auto", "true", "false"], default="auto", help="AdamW's fused kernel")
    ap.add_argument("--graph-safety", type=float, default=2.0, help="graph.safety: neighbour capacity / the count")
    ap.add_argument("--check", action="store_true", help="compare the recorded step with the eager one")
    ap.add_argument("--check-steps", type=int, default=10)
    ap.add_argument("--layout", choices=["dense", "compact", "both"], default="dense",
                    help="graph.layout: dense rows or the compact edge list")
    ap.add_argument("--matmul", choices=["highest", "high", "both"], default="highest",
                    help="torch.set_float32_matmul_precision (high: TF32)")
    ap.add_argument("--graph-scope", choices=["backward", "step"], default="backward",
                    help="train.cuda_graph_scope of the graph variants")
    ap.add_argument("--compile-mode", default=None, help="torch.compile mode of the compiled variants (e.g. reduce-overhead)")
    ap.add_argument("--num-mp-steps", type=int, default=10)
    ap.add_argument("--latent-size", type=int, default=128)
    ap.add_argument("--isolate", choices=["auto", "on", "off"], default="auto",
                    help="each variant in its own process (auto: on CUDA), so that a failed capture or an "
                         "out-of-memory loses only its own row")
    ap.add_argument("--variant-timeout", type=float, default=240.0, help="seconds per isolated variant")
    ap.add_argument("--job", type=int, default=None, help=argparse.SUPPRESS)  # run one variant, print its row
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args(argv)
    on_cuda = str(a.device).startswith("cuda")
    card = torch.cuda.get_device_name() if on_cuda else f"cpu x{torch.get_num_threads()} threads"
    model = {"num_mp_steps": a.num_mp_steps, "latent_size": a.latent_size}
    compiles = [False, True] if a.compile == "both" else [a.compile == "on"]
    precisions = ["32", "bf16"] if a.precision == "both" else [a.precision]
    graphs = {"both": [False, True], "off": [False], "on": [True]}[a.graph]
    variants = [(c, "32", g) for c in compiles for g in graphs if "32" in precisions or g]  # fp32 rows first
    variants += [(c, "bf16", False) for c in compiles if "bf16" in precisions and a.graph != "on"]
    gpu = torch.cuda.get_device_name() if on_cuda else None
    res = {"dataset": str(a.dataset), "device": card, "gpu": gpu, "torch": torch.__version__,
           "date": time.strftime("%Y-%m-%d"), "model": f"GNS-{a.num_mp_steps}-{a.latent_size}",
           "capture": a.capture, "graph_safety": a.graph_safety, "rows": [], "checks": []}
    layouts = ["dense", "compact"] if a.layout == "both" else [a.layout]
    matmuls = ["highest", "high"] if a.matmul == "both" else [a.matmul]
    jobs = [("measure", c, p, g, lay, mm) for lay in layouts for mm in matmuls for c, p, g in variants]
    if a.check:
        jobs += [("check", c, "32", True, "dense", "highest") for c in compiles if a.graph != "off"]

    def run(job) -> dict:
        kind, c, p, g, lay, mm = job
        name = ("compiled+graph" if c else "graph") if g else ("compiled" if c else "eager")
        cm = (a.compile_mode or True) if c else False
        try:
            if kind == "measure":
                return measure(a.dataset, a.device, cm, p, a.steps, a.warmup, a.batch_size, model, g, a.capture,
                               a.fused, a.graph_safety, lay, mm, a.graph_scope)
            return check(a.dataset, a.device, c, a.check_steps, a.batch_size, model, a.capture, a.fused,
                         a.graph_safety, a.graph_scope)
        except Exception as err:  # one variant failing does not lose the others
            return {"variant": name if kind == "measure" else "check " + name, "compile": c, "cuda_graph": g,
                    "precision": p, "layout": lay, "matmul_precision": mm, "error": f"{type(err).__name__}: {err}"}

    if a.job is not None:  # a child of --isolate: one row on the last line of stdout
        print("ROW " + json.dumps(run(jobs[a.job])), flush=True)
        return 0
    isolate = a.isolate == "on" or (a.isolate == "auto" and on_cuda)
    rows, checks = res["rows"], res["checks"]

    def save():  # after every row: a run stopped by its timeout keeps what it measured
        if a.out is not None:
            a.out.parent.mkdir(parents=True, exist_ok=True)
            a.out.write_text(json.dumps(res, indent=1))
    for k, job in enumerate(jobs):
        if isolate:
            r = _isolated(argv if argv is not None else sys.argv[1:], k, a.variant_timeout, job)
        else:
            r = run(job)
        (rows if job[0] == "measure" else checks).append(r)
        save()
        print(json.dumps(r), flush=True)
    print("| variant | precision | layout | matmul | step ms | forward ms |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        head = f"| {r['variant']} | {r['precision']} | {r.get('layout', 'dense')} | {r.get('matmul_precision', 'highest')} |"
        if "error" in r:
            print(f"{head} error: {r['error'][:80]} | |")
        else:
            print(f"{head} {r['step_ms']:.3f} | {r['forward_ms']:.3f} |")
    save()
    return 0


if __name__ == "__main__":
    sys.exit(main())
