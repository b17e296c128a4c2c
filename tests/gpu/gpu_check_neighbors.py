#!/usr/bin/env python3
"""Build the CUDA neighbour extension, check it against the torch backend, and time it.

  python tests/gpu/gpu_check_neighbors.py [--out DIR] [--quick]

1. builds torchsph.cuda_ext (timed);
2. correctness on fresh random inputs every check (random / clustered / shuffled lattice, 2D
   and 3D, periodic or not, float32 and float64, linear and Morton hash, both write paths of
   the neighbour kernel): same order, same counts, same neighbour sets, same overflow flags,
   also with K or S too small; outputs are poisoned first (the allocator's recycled memory);
3. times NeighborSearch.update (a full rebuild) for the torch backend, the cuda backend (both
   write paths) and torch_cluster if importable, on a jittered, shuffled lattice of spacing dx
   with cutoff 2.6 dx (h = 1.3 dx): 2D N = 1e4, 1e5, 1e6, 4e6 and 3D 1e6, linear vs Morton;
   CUDA events, warm-up, median of repeats;
4. per-kernel device times (torch.profiler) of the cuda backend, and a downstream gather-heavy
   pass (SPH density sum over the list), linear vs Morton.
Prints a table and writes JSON to DIR/neighbors_gpu.json (DIR = --out, else $OUT, else .).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import time
import traceback

import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", ".."))  # the checkout's torchsph

from torchsph.domain import Domain  # noqa: E402
from torchsph.neighbors import NeighborList, NeighborSearch  # noqa: E402

DEV = {"device": "cuda", "backend": "cuda"}  # --cpu-dry-run: the CPU build of the kernels
RESULTS: dict = {"checks": [], "timings": [], "kernels": [], "gather": [], "errors": []}


def log(*a):
    print(*a, flush=True)


def poison():
    """Fill recycled allocator blocks with garbage so unwritten outputs would show."""
    if DEV["device"] != "cuda":
        return
    try:
        free, _ = torch.cuda.mem_get_info()
        n = min(int(free * 0.25), 2 << 30)
        t = torch.empty(n, dtype=torch.uint8, device="cuda").fill_(0x7B)
        del t
    except RuntimeError:
        pass


# ------------------------------------------------------------------------------ inputs
def domain(dim, periodic, L=(1.0, 0.8, 0.6)):
    return Domain((0.0,) * dim, tuple(L[:dim]), (periodic,) * dim)


def gen_pos(kind, dom, n, dtype, gen, dx=None):
    L = torch.tensor(dom.length, dtype=torch.float64)
    d = dom.dim
    if kind == "random":
        p = (torch.rand(n, d, generator=gen, dtype=torch.float64) * 1.1 - 0.05) * L
    elif kind == "clustered":
        c = torch.rand(5, d, generator=gen, dtype=torch.float64) * L
        p = c[torch.randint(0, 5, (n,), generator=gen)] + 0.03 * torch.randn(n, d, generator=gen, dtype=torch.float64)
    else:  # jittered lattice, shuffled
        axes = [(torch.arange(int(math.floor(l / dx)), dtype=torch.float64) + 0.5) * dx for l in dom.length]
        p = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, d)
        p = p + (torch.rand(p.shape, generator=gen, dtype=torch.float64) - 0.5) * 0.1 * dx
        p = p[torch.randperm(p.shape[0], generator=gen)]
    return dom.wrap(p).to(dtype).to(DEV["device"])


def ambiguous(ps, dom, i, j, cutoff):
    dr = dom.displacement((ps[i] - ps[j]).double()[None])[0]
    r2 = float((dr * dr).sum())
    return abs(r2 - cutoff * cutoff) <= 16 * torch.finfo(ps.dtype).eps * cutoff * cutoff


def compare(ref, got, pos, dom, cutoff):
    """Returns (ok, exact_rows, message)."""
    N, K = ref.num_particles, ref.max_neighbors
    if not torch.equal(ref.order, got.order):
        return False, False, "order differs"
    if bool(ref.overflow) != bool(got.overflow):
        return False, False, f"overflow {bool(ref.overflow)} vs {bool(got.overflow)}"
    filled = torch.arange(K, device=pos.device)[None] < got.count.clamp(max=K)[:, None]
    if not torch.equal(got.idx < N, filled):
        return False, False, "sentinel/filled slots wrong (unwritten output?)"
    if torch.equal(ref.idx, got.idx) and torch.equal(ref.count, got.count):
        return True, True, "identical"
    rs, gs = torch.sort(ref.idx, 1).values, torch.sort(got.idx, 1).values
    bad = torch.nonzero((rs != gs).any(1) | (ref.count != got.count)).flatten().tolist()
    ps = pos[ref.order]
    for i in bad[:200]:
        a, b = set(ref.idx[i].tolist()) - {N}, set(got.idx[i].tolist()) - {N}
        if ref.count[i] > K or got.count[i] > K:
            continue
        if not all(ambiguous(ps, dom, i, j, cutoff) for j in a ^ b):
            return False, False, f"row {i}: {sorted(a - b)} missing, {sorted(b - a)} extra"
    return True, False, f"{len(bad)} rows differ only by pairs at the cutoff (rounding)"


def run_checks(quick):
    import itertools

    kinds = ("random", "clustered", "lattice")
    base = list(itertools.product(kinds, (2, 3), (False, True), (torch.float32, torch.float64), ("linear", "morton")))
    # each case one write path of the neighbour kernel, in turn (the timings check all three)
    combos = [c + (("auto", "direct", "staged")[k % 3],) for k, c in enumerate(base)]
    if quick:
        combos = combos[::7]
    nfail = 0
    for kind, dim, per, dtype, hsh, write in combos:
        if DEV["device"] != "cuda":
            write = "auto"  # the CPU build has one write path
        gen = torch.Generator().manual_seed(int(time.time_ns() % (1 << 31)))
        dom = domain(dim, per)
        hi = (40000 if dim == 2 else 30000) if DEV["device"] == "cuda" else 3000
        n = int(torch.randint(1000, hi, (1,), generator=gen))
        if kind == "lattice":
            dx = math.sqrt(0.8 / n) if dim == 2 else (0.48 / n) ** (1 / 3)
            cutoff = 2.6 * dx
        else:
            dx = None
            cutoff = (0.8 / n) ** (1 / dim) * (2.6 if kind == "random" else 1.5)
        cutoff = min(cutoff, min(dom.length) / 3.2)  # periodic axes need >= 3 cells
        try:
            pos = gen_pos(kind, dom, n, dtype, gen, dx)
            rs = NeighborSearch(dom, cutoff, backend="torch", hash=hsh)
            cs = NeighborSearch(dom, cutoff, backend=DEV["backend"], hash=hsh, method=write)
            ref = rs.allocate(pos)
            poison()
            got = cs.update(pos, ref)
            ok, exact, msg = compare(ref, got, pos, dom, cutoff)
            # overflow: K too small, S too small
            small = NeighborList(None, None, None, None, max(1, ref.max_neighbors // 4), max(1, ref.cell_capacity // 4))
            r2, g2 = rs.update(pos, small), cs.update(pos, small)
            ok2, exact2, msg2 = compare(r2, g2, pos, dom, cutoff)
            ok2 = ok2 and bool(g2.overflow)
            _, _, _, cov = cs._impl(cs, pos, small.max_neighbors, small.cell_capacity)
            _, _, _, rov = rs._impl(rs, pos, small.max_neighbors, small.cell_capacity)
            ok2 = ok2 and bool(cov) == bool(rov)
            sync()
        except Exception as err:  # record and go on
            ok, exact, msg, ok2, msg2 = False, False, f"{type(err).__name__}: {err}", False, ""
            RESULTS["errors"].append(traceback.format_exc())
        row = dict(kind=kind, dim=dim, periodic=per, dtype=str(dtype)[6:], hash=hsh, write=write, N=n,
                   ok=ok, exact=exact, msg=msg, overflow_ok=ok2, overflow_msg=msg2)
        RESULTS["checks"].append(row)
        nfail += (not ok) + (not ok2)
        if not (ok and ok2):
            log("CHECK FAIL", row)
    n = len(RESULTS["checks"])
    nexact = sum(r["exact"] for r in RESULTS["checks"])
    log(f"correctness: {n} cases x 2 (full caps, K/S too small), {nfail} failures, {nexact}/{n} bit-identical rows")
    return nfail


# ------------------------------------------------------------------------------ timing
def sync():
    if DEV["device"] == "cuda":
        torch.cuda.synchronize()


def empty_cache():
    if DEV["device"] == "cuda":
        torch.cuda.empty_cache()


def bench(fn, min_reps=5, max_reps=50, budget_s=0.5, warmup=3):
    """Median ms of fn() between CUDA events (host clock in the CPU dry run)."""
    for _ in range(warmup):
        fn()
    sync()
    times = []
    t0 = time.perf_counter()
    while len(times) < max_reps and (len(times) < min_reps or time.perf_counter() - t0 < budget_s):
        if DEV["device"] == "cuda":
            a, b = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            a.record()
            fn()
            b.record()
            b.synchronize()
            times.append(a.elapsed_time(b))
        else:
            t = time.perf_counter()
            fn()
            times.append((time.perf_counter() - t) * 1e3)
    return statistics.median(times), len(times)


def lattice_case(dim, N, dtype=torch.float32, seed=0):
    n_side = round(N ** (1 / dim))
    dx = 1.0 / n_side
    dom = Domain((0.0,) * dim, (n_side * dx,) * dim)
    gen = torch.Generator().manual_seed(seed)
    return dom, gen_pos("lattice", dom, None, dtype, gen, dx), 2.6 * dx


def density_pass(ps, nb, h):
    """Gather-heavy downstream pass: SPH density sum with a cubic-like kernel over the list."""
    pad = torch.cat([ps, torch.full_like(ps[:1], 1e6)])  # sentinel row far away
    dr = ps[:, None, :] - pad[nb.idx]
    q = (dr * dr).sum(-1).sqrt() / h
    w = torch.clamp(1 - 0.5 * q, min=0) ** 4 * (2 * q + 1)
    return w.sum(1)


def gather_pass(ps, nb):
    """The bare gather of neighbour positions (N, K, dim) and a reduction over it."""
    pad = torch.cat([ps, ps[:1]])
    return pad[nb.idx].sum(1)


def run_timings(quick):
    have_tc = True
    try:
        import torch_cluster  # noqa: F401
    except ImportError:
        have_tc = False
        log("torch_cluster: not importable, skipped")
    cases = [(2, 10_000), (2, 100_000), (2, 1_000_000), (2, 4_000_000), (3, 1_000_000)]
    if quick:
        cases = [(2, 10_000), (3, 20_000)] if DEV["device"] != "cuda" else [(2, 10_000), (2, 1_000_000)]
    for dim, N in cases:
        dom, pos, cutoff = lattice_case(dim, N)
        Nr = pos.shape[0]
        for hsh in ("linear", "morton"):
            rs = NeighborSearch(dom, cutoff, backend="torch", hash=hsh)
            cs = NeighborSearch(dom, cutoff, backend=DEV["backend"], hash=hsh)
            caps = rs.allocate(pos)
            row = dict(dim=dim, N=Nr, hash=hsh, K=caps.max_neighbors, S=caps.cell_capacity,
                       cells=math.prod(rs.grid.shape), num_hashes=rs.grid.num_hashes)
            ref = rs.update(pos, caps)
            for write in ("auto", "direct", "staged"):
                cs = NeighborSearch(dom, cutoff, backend=DEV["backend"], hash=hsh, method=write)
                got = cs.update(pos, caps)
                ok, exact, msg = compare(ref, got, pos, dom, cutoff)
                row[f"cuda_{write}_ok"] = ok
                if not ok:  # a timing case whose list differs is a failed check, not a footnote
                    row[f"cuda_{write}_msg"] = msg
                    RESULTS["timing_mismatches"] = RESULTS.get("timing_mismatches", 0) + 1
                    log("CHECK FAIL (timing case)", dim, Nr, hsh, write, msg)
                row[f"cuda_{write}_ms"], _ = bench(lambda: cs.update(pos, caps))
            del ref, got
            empty_cache()
            row["torch_ms"], row["torch_reps"] = bench(lambda: rs.update(pos, caps), min_reps=3, max_reps=20,
                                                      budget_s=1.0, warmup=1)
            if have_tc and not dom.any_periodic and hsh == "linear":
                ts = NeighborSearch(dom, cutoff, backend="torch_cluster", hash=hsh)
                try:
                    row["torch_cluster_ms"], _ = bench(lambda: ts.update(pos, caps), min_reps=3, max_reps=20)
                except Exception as err:
                    row["torch_cluster_ms"] = None
                    RESULTS["errors"].append(f"torch_cluster {dim}D N={Nr}: {err}")
            # downstream gather-heavy pass on the sorted positions (what the solver reads)
            nb = cs.update(pos, caps)
            ps = pos[nb.order]
            row["density_pass_ms"], _ = bench(lambda: density_pass(ps, nb, cutoff / 2))
            row["gather_pass_ms"], _ = bench(lambda: gather_pass(ps, nb))
            RESULTS["timings"].append(row)
            log(row)
            del nb, ps, caps
            empty_cache()


def run_kernel_profile():
    """Per-kernel device time of one cuda-backend rebuild, linear vs morton."""
    from torch.profiler import ProfilerActivity, profile

    for dim, N in ((2, 4_000_000), (3, 1_000_000)):
        dom, pos, cutoff = lattice_case(dim, N, seed=1)
        for hsh in ("linear", "morton"):
            cs = NeighborSearch(dom, cutoff, backend="cuda", hash=hsh)
            caps = NeighborSearch(dom, cutoff, backend="torch", hash=hsh).allocate(pos)
            for _ in range(3):
                cs.update(pos, caps)
            torch.cuda.synchronize()
            reps = 10
            with profile(activities=[ProfilerActivity.CUDA]) as prof:
                for _ in range(reps):
                    cs.update(pos, caps)
                torch.cuda.synchronize()
            agg = {}
            for ev in prof.key_averages():
                t = getattr(ev, "self_device_time_total", None)
                if t is None:
                    t = getattr(ev, "self_cuda_time_total", 0)
                if t and t > 0:
                    name = ev.key
                    tag = ("neighbor" if "neighbor_kernel" in name else "hash" if "hash_kernel" in name
                           else "finish_sort" if "finish_sort" in name else "radix_sort" if "Radix" in name or "cub" in name.lower()
                           else "other")
                    agg[tag] = agg.get(tag, 0.0) + t / reps / 1000.0
            row = dict(dim=dim, N=pos.shape[0], hash=hsh, **{f"{k}_ms": round(v, 4) for k, v in agg.items()})
            RESULTS["kernels"].append(row)
            log("kernels", row)
            del caps
            torch.cuda.empty_cache()


def sass_summary():
    """Load/store widths and FMA count of the neighbour kernels in the built library."""
    from torchsph import cuda_ext

    so = [f for f in os.listdir(cuda_ext.build_directory()) if f.endswith(".so")]
    if not so:
        return
    path = os.path.join(cuda_ext.build_directory(), so[0])
    try:
        out = subprocess.run(["cuobjdump", "-sass", path], capture_output=True, text=True, timeout=120).stdout
    except Exception as err:
        RESULTS["sass"] = f"cuobjdump failed: {err}"
        return
    import re

    summary, fn = {}, None
    for line in out.splitlines():
        m = re.search(r"Function : (\S+)", line)
        if m:
            fn = m.group(1) if "neighbor_kernel" in m.group(1) else None
            if fn:
                summary[fn] = {}
            continue
        if fn:
            for op in re.findall(r"\b(LDG\.E[.A-Z0-9]*|STG\.E[.A-Z0-9]*|LDS[.A-Z0-9]*|STS[.A-Z0-9]*|FFMA|DFMA|LDL|STL)\b", line):
                summary[fn][op] = summary[fn].get(op, 0) + 1
    RESULTS["sass"] = summary


def print_table():
    log("\n== update() time, ms (median; lattice jittered+shuffled, cutoff 2.6 dx, float32) ==")
    log(f"{'dim':>3} {'N':>9} {'hash':>6} {'K':>4} {'S':>3} {'torch':>9} {'cuda':>8} {'direct':>8} {'staged':>8} "
        f"{'speedup':>7} {'tcluster':>8} {'density':>8} {'gather':>8}")
    for r in RESULTS["timings"]:
        tc = r.get("torch_cluster_ms")
        log(f"{r['dim']:>3} {r['N']:>9} {r['hash']:>6} {r['K']:>4} {r['S']:>3} {r['torch_ms']:>9.3f} {r['cuda_auto_ms']:>8.3f} "
            f"{r['cuda_direct_ms']:>8.3f} {r['cuda_staged_ms']:>8.3f} {r['torch_ms'] / r['cuda_auto_ms']:>7.1f} "
            f"{(f'{tc:.3f}' if tc else '-'):>8} {r['density_pass_ms']:>8.3f} {r['gather_pass_ms']:>8.3f}"
            + ("" if all(r[f"cuda_{w}_ok"] for w in ("auto", "direct", "staged")) else "  MISMATCH"))
    if RESULTS["kernels"]:
        log("\n== cuda backend per-kernel device time, ms (profiler) ==")
        for r in RESULTS["kernels"]:
            log("  " + ", ".join(f"{k}={v}" for k, v in r.items()))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=os.environ.get("OUT", "."))
    ap.add_argument("--quick", action="store_true", help="fewer checks and sizes")
    ap.add_argument("--skip-timings", action="store_true")
    ap.add_argument("--cpu-dry-run", action="store_true",
                    help="exercise this script on the CPU build of the kernels (no GPU; small sizes)")
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)
    from torchsph import cuda_ext

    t0 = time.perf_counter()
    if args.cpu_dry_run:
        from torchsph.neighbors import register_backend

        DEV.update(device="cpu", backend="cuda_cpu_kernel")
        cuda_ext.load(cpu_only=True)
        register_backend("cuda_cpu_kernel", cuda_ext._cpu_kernel_backend)
        RESULTS["device"] = "cpu (dry run)"
    else:
        if not torch.cuda.is_available():
            sys.exit("no CUDA device (use --cpu-dry-run to exercise the script on the CPU)")
        RESULTS["device"] = torch.cuda.get_device_name()
        cuda_ext.register()
    RESULTS["build_s"] = time.perf_counter() - t0
    RESULTS["torch"] = torch.__version__
    log("device:", RESULTS["device"], "torch", torch.__version__, "cuda", torch.version.cuda)
    log(f"build+load: {RESULTS['build_s']:.1f} s in {cuda_ext.build_directory(args.cpu_dry_run)}")
    out_json = os.path.join(args.out, "neighbors_gpu.json")
    nfail = 0
    try:
        nfail = run_checks(args.quick)
        RESULTS["check_failures"] = nfail
        if not args.skip_timings:
            run_timings(args.quick)
            if DEV["device"] == "cuda":
                run_kernel_profile()
        if DEV["device"] == "cuda":
            sass_summary()
    except Exception:
        RESULTS["errors"].append(traceback.format_exc())
        log(traceback.format_exc())
    finally:
        with open(out_json, "w") as f:
            json.dump(RESULTS, f, indent=1, default=str)
        print_table()
        if RESULTS.get("sass"):
            log("sass:", json.dumps(RESULTS["sass"]))
        log(f"errors: {len(RESULTS['errors'])}; json: {out_json}")
    sys.exit(1 if nfail or RESULTS["errors"] or RESULTS.get("timing_mismatches") else 0)


if __name__ == "__main__":
    main()
