"""The fast paths agree with the reference (eager) path, on the CPU.

The CUDA-graph path needs a GPU: tests/gpu/gpu_checks.py checks it there against the CPU.
"""
from __future__ import annotations

import pytest
import torch
from omegaconf import OmegaConf

from support import replay_graphs_by_direct_calls
from torchsph.app import build_scene, compose
from torchsph.execution import resolve_compile, resolve_compile_scope, resolve_cuda_graphs
from torchsph.graphs import GraphExecutor
from torchsph.runner import Runner
from torchsph.solver import Solver


def _solver(spray=False, **over):
    cfg = compose(["scene.H_over_dx=10"] + (["scene.ambient_spray=true"] if spray else []))
    scfg = OmegaConf.to_object(cfg.solver)
    for k, v in over.items():
        setattr(scfg, k, v)
    return Solver(build_scene(cfg), scfg, "cpu", torch.float64)


def _run(sol, steps=6):
    r = Runner(sol, max_steps=steps).start()
    r.advance_to(1e9)
    return r


def test_compiled_step_matches_eager():
    a = _run(_solver(compile=False))
    b = _run(_solver(compile=True))
    sa, sb = a.frame_state(), b.frame_state()
    assert a.step_count == b.step_count
    for f in ("pos", "vel", "rho", "p"):
        torch.testing.assert_close(getattr(sa, f), getattr(sb, f), rtol=1e-10, atol=1e-9)
    assert float(a.carry.t) == pytest.approx(float(b.carry.t), rel=1e-12)


def test_neighbour_reuse_matches_every_step_rebuild():
    """rebuild_every > 1 with a covering skin gives the same physics (same pair set in the
    kernel support) up to round-off."""
    a = _run(_solver(compile=False, skin=0.5), steps=8)
    b = _run(_solver(compile=False, skin=0.5, rebuild_every=4), steps=8)
    sa, sb = a.frame_state(), b.frame_state()
    torch.testing.assert_close(sa.pos, sb.pos, rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(sa.rho, sb.rho, rtol=1e-9, atol=1e-6)


def test_gather_compiles_without_cache():
    from torchsph.terms import Pairs

    j = torch.tensor([[1, 2], [0, 2], [0, 1]])
    z = torch.zeros(3, 2)
    pr = Pairs(j, torch.zeros(3, 2, 2), z, z, z, 1.0)
    x = torch.tensor([1.0, 2.0, 3.0])

    @torch.compile(fullgraph=True)
    def f(x):
        return pr.gather(x) + pr.gather(x)

    torch.testing.assert_close(f(x), 2 * x[j])
    assert pr.gather(x) is pr.gather(x)  # eager: cached


def test_mode_resolution_raises_instead_of_falling_back():
    cpu, gpu = torch.device("cpu"), torch.device("cuda")
    assert resolve_compile("auto", cpu) is False and resolve_compile("auto", gpu) is True
    assert resolve_cuda_graphs(None, cpu, True) is False
    assert resolve_cuda_graphs(None, gpu, True) is True
    with pytest.raises(ValueError):
        resolve_cuda_graphs(True, cpu, True)
    with pytest.raises(ValueError):
        resolve_cuda_graphs(True, gpu, False)
    with pytest.raises(ValueError):
        resolve_compile("maybe", cpu)


def test_compile_scope_auto_compiles_the_whole_step_only_for_graphs_on_fused_kernels():
    assert resolve_compile_scope("auto", compiled=True, use_graphs=True, fused=True) == "step"
    for compiled, graphs, fused in ((True, True, False), (True, False, True), (False, False, True)):
        assert resolve_compile_scope("auto", compiled, graphs, fused) == "rhs"
    assert resolve_compile_scope("step", True, False, False) == "step"  # asked for: kept
    with pytest.raises(ValueError, match="compile_scope"):
        resolve_compile_scope("graph", True, True, True)
    with pytest.raises(ValueError, match="compile_scope"):
        _solver(compile_scope="everything")


def test_graph_buffer_bookkeeping_matches_eager(monkeypatch):
    """The CUDA-graph path's static buffers, packing, copies in/out and rebuild handling, with the
    capture replaced by direct calls (runs on a CPU): bit-identical to the eager path."""
    replay_graphs_by_direct_calls(monkeypatch)
    out = []
    for graphs in (False, True):
        sol = _solver(compile=False, skin=0.5, rebuild_every=3)
        sol.use_graphs = sol.graph_rebuild = graphs
        r = Runner(sol, sync_every=4, max_steps=13).start()
        r.advance_to(1e9)
        out.append((r.frame_state(), r.carry, r.step_count))
    (sa, ca, na), (sb, cb, nb) = out
    assert na == nb == 13 and float(ca.t) == float(cb.t)
    for f in ("pos", "vel", "rho", "p", "cs", "m", "pid", "ptype"):
        assert torch.equal(getattr(sa, f), getattr(sb, f)), f


@pytest.mark.parametrize("spray", [False, True], ids=["plain", "ambient_spray"])
def test_whole_step_compile_of_graph_bodies_matches_eager(monkeypatch, spray):
    """compile_scope=step under CUDA graphs compiles the graph bodies whole (rebuild: wrap, list,
    reorder; step: dt, RK stages, checks, packing into the static buffers; with the spray model
    also its moment, carried in a static buffer). Run here with the capture replaced by direct
    calls of the compiled bodies: the same steps as the eager path, to round-off (float64)."""
    replay_graphs_by_direct_calls(monkeypatch)
    out = []
    for over in ({"compile": False}, {"compile": True, "compile_scope": "step"}):
        sol = _solver(spray, **over, skin=0.5, rebuild_every=3)
        sol.use_graphs = sol.graph_rebuild = True
        r = Runner(sol, sync_every=4, max_steps=10).start()
        r.advance_to(1e9)
        if over["compile"]:
            assert sol.graphs.bodies_compiled  # the compiled bodies ran
        out.append((r.frame_state(), r.carry, r.step_count))
    (sa, ca, na), (sb, cb, nb) = out
    assert na == nb == 10 and float(ca.t) == pytest.approx(float(cb.t), rel=1e-12)
    assert torch.equal(sa.pid, sb.pid) and torch.equal(sa.ptype, sb.ptype)
    assert (ca.moment is None) == (cb.moment is None) == (not spray)
    if spray:
        torch.testing.assert_close(ca.moment, cb.moment, rtol=0, atol=1e-12)
    for f in ("pos", "vel", "rho", "p"):
        torch.testing.assert_close(getattr(sa, f), getattr(sb, f), rtol=1e-10, atol=1e-9)


@pytest.mark.parametrize("over", [["scene=taylor_green", "scene.resolution=12", "solver.neighbors=cpp"],
                                  ["scene=taylor_green", "scene.resolution=12", "solver.neighbors=torch"],
                                  ["scene=poiseuille", "scene.resolution=8", "solver.neighbors=torch"],
                                  ["scene=dam_break", "scene.H_over_dx=8", "solver.neighbors=torch"],
                                  ["scene=pressure_wave", "scene.dx=0.004"],
                                  ["scene=dam_break_3d", "scene.resolution=4"]])
def test_graph_bodies_make_no_tensor_from_host_data(monkeypatch, over):
    """Inside a CUDA-graph capture a tensor made from host data (torch.tensor of Python numbers) is
    a pageable host-to-device copy, which the capture refuses (the minimum-image displacement of the
    skin check in a periodic scene is one place where such a tensor is easy to make). Here the graph
    bodies run on the CPU as the capture runs them (two warm-up calls, buffers restored, then the
    replays), and no replay may make such a tensor (``aten.lift_fresh``). The right-hand side and
    the stage update are left out of the watch: on a GPU they always run compiled (CUDA graphs need
    compile), where inductor makes such constants without a copy; all the rest runs eagerly there."""
    from torch.utils._python_dispatch import TorchDispatchMode, _disable_current_modes

    made = []

    class Watch(TorchDispatchMode):
        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            if func is torch.ops.aten.lift_fresh.default:
                made.append(args[0].tolist())
            return func(*args, **(kwargs or {}))

    def capture(ex, body, warmup=2):
        bufs = ex.buffers()
        saved = [b.clone() for b in bufs]
        for _ in range(warmup):
            body()
        for b, v in zip(bufs, saved):
            b.copy_(v)

        class Replay:
            @staticmethod
            def replay():
                with Watch():
                    body()
        return Replay()

    monkeypatch.setattr(GraphExecutor, "capture", staticmethod(capture))
    cfg = compose(over)
    scfg = OmegaConf.to_object(cfg.solver)
    scfg.compile = False
    sol = Solver(build_scene(cfg), scfg, "cpu", torch.float64)
    sol.use_graphs = sol.graph_rebuild = True

    def unwatched(fn):
        def call(*a):
            with _disable_current_modes():
                return fn(*a)
        return call

    sol.rhs_fn, sol.update_fn = unwatched(sol.rhs_fn), unwatched(sol.update_fn)
    r = Runner(sol, sync_every=3, max_steps=4).start()
    r.advance_to(1e9)
    assert r.step_count == 4
    assert not made, f"tensors made from host data inside the graph bodies: {made[:5]}"


def test_whole_step_compile_launches_an_eighth_of_the_work_of_the_rhs_scope(monkeypatch):
    """The per-step floor of a small GPU run is one launch per operation. Under compile_scope=rhs
    the eager glue around the compiled right-hand sides (dt, blends, EOS, checks, carry, packing)
    is ~140 operations a step; compiling the whole step must fuse it into a few loops around the
    opaque fused-kernel calls (scripts/benchmarks/count_step_kernels.py counts it the same way)."""
    import importlib.util
    import os

    path = os.path.join(os.path.dirname(__file__), "..", "scripts", "benchmarks", "count_step_kernels.py")
    spec = importlib.util.spec_from_file_location("count_step_kernels", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    replay_graphs_by_direct_calls(monkeypatch)
    rhs, step = (mod.count(scope, torch.device("cpu"), 10) for scope in ("rhs", "step"))
    assert rhs["interactions"] == step["interactions"] == "fused"
    assert rhs["step"] > 100 and rhs["rebuild_step"] > rhs["step"]
    assert step["step"] <= rhs["step"] / 8 and step["rebuild_step"] <= rhs["rebuild_step"] / 8
    # what is left: per RK stage one wall-pressure and one rates call of the fused kernel
    assert step["step_top"].get("torchsph_cpu::wcsph_rates") == 3


def test_eager_step_carries_the_stage_labels():
    """torch.profiler sees the three stages of an eager step under their torchsph.* labels."""
    from torch.profiler import ProfilerActivity, profile

    r = Runner(_solver(compile=False), max_steps=2).start()
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        r.advance_to(1e9)
    names = {e.name for e in prof.events()}
    assert {"torchsph.neighbors", "torchsph.interactions", "torchsph.update"} <= names


def test_auto_fallback_to_pairs_says_why_once(tmp_path, monkeypatch, caplog):
    """interactions=auto on a scene the fused kernel does not cover runs the pair path, says so
    once in the log, and run_summary.json records the path and the reason."""
    import json
    import logging

    from torchsph import execution
    from torchsph.app import run

    monkeypatch.setattr(execution, "_announced", set())
    cfg = compose(["scene=taylor_green", "scene.resolution=16", "scene.t_end=0.002", "output.progress=false",
                   "output.plots=false", "output.trajectory=false", "solver.neighbors=torch"])
    with caplog.at_level(logging.INFO, logger="torchsph"):
        a = Solver(build_scene(cfg), cfg.solver)
        run(cfg, tmp_path)
    assert a.interactions == "pairs" and "LaminarViscosity" in a.interactions_reason
    said = [r.getMessage() for r in caplog.records if "solver.interactions=auto" in r.getMessage()]
    assert len(said) == 1 and "pairs" in said[0] and "LaminarViscosity" in said[0]
    summary = json.loads((tmp_path / "run_summary.json").read_text())
    assert summary["interactions"] == "pairs" and summary["interactions_reason"] == a.interactions_reason
    assert summary["neighbors"] == "torch" and summary["neighbors_reason"] == "solver.neighbors=torch"
