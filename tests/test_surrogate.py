"""The GNS surrogate (torchsph.surrogate): loader, features, graphs, metrics, rollouts, training.

The datasets here are written with h5py directly in LagrangeBench's layout (not by torchsph): a
few hundred particles on a lattice, moving without interaction under a damped free fall,
v_{t+1} = (1 - gamma) v_t + g, x_{t+1} = x_t + v_{t+1} (per frame), above a static wall row.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

from torchsph.config import ConfigError
from torchsph.domain import Domain

GAMMA, G_FRAME, DX = 0.05, -2e-4, 0.05
LB_FORCE = "import jax.numpy as jnp\n\n\ndef force_fn(r):\n    return jnp.array([0.0, -1.0])\n"


def _trajectory(rng, T: int, nx: int = 16, ny: int = 12):
    xs, ys = np.meshgrid(0.3 + DX * np.arange(nx), 0.4 + DX * np.arange(ny), indexing="ij")
    fluid = np.stack([xs.ravel(), ys.ravel()], 1) + rng.normal(0, 0.002, (nx * ny, 2))
    wall = np.stack([0.1 + DX * np.arange(24), np.full(24, 0.1)], 1)
    x = np.concatenate([fluid, wall])
    ptype = np.array([0] * len(fluid) + [1] * len(wall), dtype=np.int32)
    v = np.zeros_like(x)
    v[ptype == 0] = rng.normal(0, 0.004, (len(fluid), 2))
    frames = [x.copy()]
    for _ in range(T - 1):
        v[ptype == 0] = (1 - GAMMA) * v[ptype == 0] + np.array([0.0, G_FRAME])
        x = x + v
        frames.append(x.copy())
    return np.asarray(frames, dtype=np.float32), ptype


def _statistics(trajs):
    """metadata statistics as LagrangeBench computes them (fluid only, per axis)."""
    vels, accs = [], []
    for pos, ptype in trajs:
        f = pos[:, ptype == 0].astype(np.float64)
        v = f[1:] - f[:-1]
        vels.append(v.reshape(-1, 2))
        accs.append((v[1:] - v[:-1]).reshape(-1, 2))
    vm = np.mean([v.mean(0) for v in vels], 0)
    am = np.mean([a.mean(0) for a in accs], 0)
    vs = np.sqrt(((np.concatenate(vels) - vm) ** 2).mean(0))
    ac = np.sqrt(((np.concatenate(accs) - am) ** 2).mean(0))
    vs = np.where(vs < 1e-7, 1.0, vs)
    ac = np.where(ac < 1e-7, 1.0, ac)
    return vm, vs, am, ac


def make_dataset(root: Path, name: str = "2D_DAM_216_40every1", T: int = 40, splits=(3, 1, 1), seed: int = 0,
                 force: str | None = LB_FORCE, unequal: bool = False, metadata: bool = True,
                 periodic: bool = False) -> Path:
    """A dataset folder in LagrangeBench's exact layout (h5py, gzip, groups 00000..)."""
    path = Path(root) / name
    path.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    every = []
    for split, n in zip(("train", "valid", "test"), splits):
        trajs = [_trajectory(rng, T - (k if unequal and split == "train" else 0)) for k in range(n)]
        every += trajs
        with h5py.File(path / f"{split}.h5", "w") as f:
            for k, (pos, ptype) in enumerate(trajs):
                g = f.create_group(f"{k:05d}")
                g.create_dataset("position", data=pos, compression="gzip")
                g.create_dataset("particle_type", data=ptype)
    vm, vs, am, ac = _statistics(every)
    N = every[0][0].shape[1]
    meta = {"case": "DAM", "solver": "synthetic", "dim": 2, "dx": DX, "dt": 0.01, "write_every": 1,
            "bounds": [[0.0, 1.4], [0.0, 1.2]], "periodic_boundary_conditions": [periodic, periodic],
            "default_connectivity_radius": 1.45 * DX, "num_particles_max": int(N),
            "sequence_length_train": T, "sequence_length_test": T, "num_trajs_train": splits[0],
            "num_trajs_test": splits[2], "vel_mean": vm.tolist(), "vel_std": vs.tolist(),
            "acc_mean": am.tolist(), "acc_std": ac.tolist()}
    if metadata:
        (path / "metadata.json").write_text(json.dumps(meta))
    if force is not None:
        (path / "force.py").write_text(force)
    return path


@pytest.fixture(autouse=True)
def _one_thread():
    """Small tensors: one intra-op thread is fastest, and a shared machine is not oversubscribed."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return make_dataset(tmp_path_factory.mktemp("surrogate"))


# ---------------------------------------------------------------------------------------------
def test_loader_reads_lagrangebench_layout(dataset):
    from torchsph.surrogate.data import WindowDataset, load_info

    info = load_info(dataset)
    assert info.case == "DAM" and info.dim == 2 and info.force_fn is not None
    assert info.force_fn.constant is not None  # jax.numpy shim; constant force kept on the device
    f = info.force_fn(torch.zeros(5, 2))
    assert f.shape == (5, 2) and torch.equal(f[:, 1], torch.full((5,), -1.0))
    train = WindowDataset(dataset, "train", 6, 3, info)
    assert len(train) == 3 * (40 - (6 + 1 + 3) + 1)  # LagrangeBench: T - (I + 1 + E) + 1 per trajectory
    item = train[train.starts_per_traj + 4]  # trajectory 1, window starting at frame 4
    with h5py.File(dataset / "train.h5") as h:
        ref = h["00001/position"][4:14]
    assert item["position"].shape == (216, 10, 2) and item["traj"] == 1 and item["start"] == 4
    assert np.array_equal(item["position"].numpy(), ref.transpose(1, 0, 2))
    test = WindowDataset(dataset, "test", 6, 10, info)
    assert len(test) == 40 // 16 and test.locate(1) == (0, 16, 16)  # back-to-back windows of I + E frames
    whole = WindowDataset(dataset, "test", 6, 30, info)
    assert len(whole) == 1 and whole.locate(0) == (0, 0, 40)  # one fits: the whole trajectory


def test_step_batches_are_reproducible_by_step(dataset):
    from torchsph.surrogate.data import StepBatches, WindowDataset

    w = WindowDataset(dataset, "train", 6, 3)
    a = iter(StepBatches(w, 2, seed=3, start_step=0))
    batches = [next(a) for _ in range(5)]
    b = next(iter(StepBatches(w, 2, seed=3, start_step=3)))
    assert b["step"] == 3 and torch.equal(b["position"], batches[3]["position"])


@pytest.mark.parametrize("problem", ["no_metadata", "unequal_T", "no_force"])
def test_bad_datasets_are_one_line_errors(tmp_path, problem):
    from torchsph.surrogate.data import WindowDataset

    kw = {"no_metadata": dict(metadata=False), "unequal_T": dict(unequal=True), "no_force": dict(force=None)}[problem]
    path = make_dataset(tmp_path, T=20, **kw)
    with pytest.raises(ConfigError) as err:
        WindowDataset(path, "train", 6, 3)
    msg = str(err.value)
    assert "\n" not in msg and {"no_metadata": "metadata.json", "unequal_T": "unequal frame counts",
                                "no_force": "force.py"}[problem] in msg


# ---------------------------------------------------------------------------------------------
def test_noise_leaves_walls_untouched():
    from torchsph.surrogate.features import random_walk_noise

    N, L, I, sigma = 20000, 9, 6, 1e-3
    ptype = torch.zeros(N, dtype=torch.long)
    ptype[:500] = 1
    ptype[500:600] = -1
    pos = torch.zeros(N, L, 2, dtype=torch.float64)
    n = random_walk_noise(pos, ptype, I, sigma, torch.Generator().manual_seed(0))
    assert torch.all(n[:600] == 0)  # walls and padding
    assert torch.all(n[:, 0] == 0)  # first frame unperturbed
    assert torch.equal(n[:, I:], n[:, I - 1:I].expand(-1, L - I, -1))  # target frames carry the last offset
    v_last = n[600:, I - 1] - n[600:, I - 2]
    assert abs(float(v_last.std()) / sigma - 1) < 0.03  # the last input velocity has std sigma


def test_oracle_rollout_reproduces_the_trajectory(dataset):
    """Feeding the true normalised accelerations through the integrator gives back the positions."""
    from torchsph.surrogate.data import WindowDataset, load_info
    from torchsph.surrogate.features import Normalization, domain_of, target_acceleration
    from torchsph.surrogate.graph import RadiusGraph
    from torchsph.surrogate.simulator import Simulator, rollout

    info = load_info(dataset)
    w = WindowDataset(dataset, "test", 6, 30, info)[0]
    pos = w["position"][None].double()
    ptype = w["particle_type"][None]
    norm = Normalization.from_metadata(info.metadata, 1e-3)
    dom = domain_of(info)
    sim = Simulator(None, info, norm, RadiusGraph(dom, info.radius), dom, 6)
    steps = 34
    acc = lambda t: target_acceleration(pos[0, :, 4 + t:7 + t], norm, dom)  # noqa: E731
    pred = rollout(sim, pos, ptype, steps, acceleration_fn=acc)
    err = (pred[0] - pos[0, :, 6:].permute(1, 0, 2)).abs().max()
    assert float(err) < 1e-12


@pytest.mark.parametrize("kind", ["nan", "fling"])
def test_diverged_rollout_is_reported_with_its_step(dataset, kind):
    """A model that turns non-finite, or flings particles far out of the box (which overflows any
    graph capacity), from step 3 on: RolloutDiverged at step 3 with the 3 frames before it."""
    from torchsph.surrogate.data import WindowDataset, load_info
    from torchsph.surrogate.features import Normalization, domain_of
    from torchsph.surrogate.graph import RadiusGraph
    from torchsph.surrogate.simulator import RolloutDiverged, Simulator, rollout

    info = load_info(dataset)
    w = WindowDataset(dataset, "test", 6, 10, info)[0]
    pos, ptype = w["position"][None].float(), w["particle_type"][None]
    norm = Normalization.from_metadata(info.metadata, 1e-3)
    dom = domain_of(info)
    calls = []

    def model(nodes, edges, pt, senders, mask, receivers=None):
        calls.append(1)
        acc = torch.zeros(nodes.shape[0], 2)
        if len(calls) % 10 > 3 or len(calls) % 10 == 0:  # steps 3.. of every pass (10 steps a pass)
            acc[:] = float("nan") if kind == "nan" else 1e6 * torch.arange(nodes.shape[0])[:, None] / nodes.shape[0]
        return acc

    sim = Simulator(model, info, norm, RadiusGraph(dom, info.radius, safety=1.0), dom, 6)
    with pytest.raises(RolloutDiverged, match="diverged at step 3") as err:
        rollout(sim, pos, ptype, 10)
    assert err.value.step == 3 and err.value.pred.shape[1] == 3
    assert bool(torch.isfinite(err.value.pred).all())


# ---------------------------------------------------------------------------------------------
def test_metrics_on_known_arrays():
    from torchsph.surrogate import metrics as M

    T, N = 10, 50
    rng = np.random.default_rng(1)
    true = torch.tensor(rng.random((T, N, 2)))
    pred = true.clone()
    c = torch.arange(1, T + 1, dtype=torch.float64)[:, None] * 0.1
    pred[..., 0] += c  # an x offset of 0.1 t at step t
    per = M.mse_per_step(pred, true)
    assert torch.allclose(per, (0.1 * torch.arange(1, T + 1, dtype=torch.float64)) ** 2 / 2, rtol=0, atol=1e-14)
    assert M.mse_n(per, 5) == pytest.approx(0.01 * (1 + 4 + 9 + 16 + 25) / 5 / 2, rel=1e-12)
    assert M.mse_n(per, 20) is None
    # periodic: an offset of a whole box length is no error
    dom = Domain((0.0, 0.0), (1.0, 1.0), (True, True))
    assert float(M.mse_per_step(true + 1.0, true, dom).max()) < 1e-24
    # kinetic energy: uniform velocity u per frame -> dx^2 N |u|^2 / frame_dt^2; pred at 2u
    u = torch.tensor([0.01, 0.02], dtype=torch.float64)
    traj = true[0] + torch.arange(T, dtype=torch.float64)[:, None, None] * u
    dx, fdt = 0.05, 0.01
    e = M.kinetic_energy(traj, dx, fdt)
    assert torch.allclose(e, torch.full((T - 1,), dx ** 2 * N * float(u @ u) / fdt ** 2, dtype=torch.float64), rtol=1e-10)
    traj2 = true[0] + torch.arange(T, dtype=torch.float64)[:, None, None] * 2 * u
    assert M.e_kin_mse(traj2, traj, dx, fdt) == pytest.approx((3 * float(e[0])) ** 2, rel=1e-9)
    # Sinkhorn divergence: 0 between equal clouds, |d|^2 for a translation by d (squared cost)
    x = true[0]
    assert abs(M.sinkhorn_divergence(x, x)) < 1e-6 * float((x * x).sum(-1).mean())
    d = torch.tensor([0.3, -0.1], dtype=torch.float64)
    assert M.sinkhorn_divergence(x + d, x) == pytest.approx(float(d @ d), rel=1e-5)
    assert M.sinkhorn_divergence(x + d, x, "pot") == pytest.approx(float(d @ d), rel=2e-3)


def _sinkhorn_pair():
    rng = np.random.default_rng(42)
    x = rng.random((40, 2)).astype(np.float32)
    y = (x[:35] + np.array([0.03, -0.02]) + 0.01 * rng.standard_normal((35, 2))).astype(np.float32)
    return torch.from_numpy(x), torch.from_numpy(y)


def test_sinkhorn_matches_ott_on_a_fixed_pair():
    """Our Sinkhorn divergence against ott-jax 0.4.6's, the formula of LagrangeBench's metric
    (``sinkhorn_divergence(Geometry, C_xy, C_xx, C_yy, a, b, sinkhorn_kwargs={"threshold": 1e-4})``,
    float32), on 40 against 35 points: 0.004289630800485611 for (x, y), 0.004289623349905014 for
    (y, x), 0.07999999821186066 for x against x + 0.2 (|d|^2 = 0.08); POT's definition (reg 0.1)
    gives another number."""
    from torchsph.surrogate import metrics as M

    x, y = _sinkhorn_pair()
    assert M.sinkhorn_divergence(x, y) == pytest.approx(0.004289630800485611, rel=1e-5)
    assert M.sinkhorn_divergence(y, x) == pytest.approx(0.004289623349905014, rel=1e-5)
    assert M.sinkhorn_divergence(x, x + 0.2) == pytest.approx(0.07999999821186066, rel=1e-6)
    # eps = 0.05 x the mean squared distance of (x, y), shared by the three terms
    C = torch.cdist(x.double(), y.double()) ** 2
    eps = 0.05 * float(C.mean())
    ref = M.entropic_ot(C, eps, threshold=1e-12, max_iterations=20000)
    assert M.entropic_ot(C, eps) == pytest.approx(ref, rel=1e-4)
    pot = M.sinkhorn_divergence(x, y, "pot")
    assert abs(pot / M.sinkhorn_divergence(x, y) - 1) > 0.1
    with pytest.raises(ValueError):
        M.sinkhorn_divergence(x, y, "geomloss")


# ---------------------------------------------------------------------------------------------
def _cloud(B, N, dim, periodic, seed=0):
    g = torch.Generator().manual_seed(seed)
    pos = torch.rand(B, N, dim, generator=g, dtype=torch.float64)
    if not periodic:
        pos = pos * 1.2 - 0.1  # some particles outside the box
    valid = torch.ones(B, N, dtype=torch.bool)
    valid[:, -7:] = False  # padding
    return pos, valid


@pytest.mark.parametrize("backend", ["torch", "cpp"])
@pytest.mark.parametrize("periodic", [False, True])
def test_radius_graph_matches_brute_force(backend, periodic):
    from torchsph.surrogate.graph import RadiusGraph, brute_force_edges

    dim = 2
    dom = Domain((0.0,) * dim, (1.0,) * dim, (periodic,) * dim)
    pos, valid = _cloud(3, 300, dim, periodic)
    r = 0.09
    rg = RadiusGraph(dom, r, backend=backend, safety=1.5)
    g = rg(pos, valid)
    assert not bool(g.overflow)
    assert g.edge_sets() == brute_force_edges(pos, r, dom, valid)
    # capacity too small: flagged, never silently truncated; growing fixes it
    rg._nbrs = {k: type(v)(v.idx, v.count, v.overflow, v.order, 2, v.cell_capacity) for k, v in rg._nbrs.items()}
    assert bool(rg(pos, valid).overflow)
    rg.grow(pos)
    g2 = rg(pos, valid)
    assert not bool(g2.overflow) and g2.edge_sets() == brute_force_edges(pos, r, dom, valid)


@pytest.mark.parametrize("periodic", [False, True])
def test_compact_edges_are_the_dense_rows_and_overflow_is_flagged(periodic):
    """layout=compact lists exactly the dense graph's edges, receivers ascending; an edge capacity
    below the count is an overflow (never a silent truncation), and growing fixes it."""
    from torchsph.surrogate.graph import RadiusGraph, brute_force_edges, compact_edges

    dom = Domain((0.0, 0.0), (1.0, 1.0), (periodic, periodic))
    pos, valid = _cloud(2, 300, 2, periodic)
    rg = RadiusGraph(dom, 0.09, backend="cpp", safety=1.5, layout="compact", edge_safety=1.1)
    g = rg(pos, valid)
    el = g.edges
    assert not bool(g.overflow) and el is not None
    count = int(g.mask.sum())
    assert el.mask.shape[0] == rg.edge_capacity(2) >= 1.1 * count and int(el.mask.sum()) == count
    sets = [set() for _ in range(pos.shape[0] * pos.shape[1])]
    for j, i in zip(el.senders[el.mask].tolist(), el.receivers[el.mask].tolist()):
        sets[i].add(j)
    assert sets == brute_force_edges(pos, 0.09, dom, valid) == g.edge_sets()
    assert bool((el.receivers[el.mask].diff() >= 0).all())
    short, too_many = compact_edges(g.senders, g.mask, count - 1)
    assert bool(too_many) and int(short.mask.sum()) == count - 1
    rg._edge_capacity = {k: count - 1 for k in rg._edge_capacity}
    assert bool(rg(pos, valid).overflow)
    rg.grow(pos)
    assert not bool(rg(pos, valid).overflow)
    with pytest.raises(ValueError, match="graph.layout"):
        RadiusGraph(dom, 0.09, layout="sparse")


@pytest.mark.parametrize("aggregate", ["delta", "updated"])
def test_gns_on_compact_edges_equals_dense_rows(aggregate):
    """The GNS on the flat edge list gives the dense rows' output and gradients (float64)."""
    from torchsph.surrogate.graph import compact_edges
    from torchsph.surrogate.model import GNS, GNSConfig

    torch.manual_seed(1)
    net = GNS(4, 3, 2, GNSConfig(num_mp_steps=2, latent_size=8, aggregate=aggregate)).double()
    M, K = 30, 5
    nodes, edges = torch.randn(M, 4, dtype=torch.float64), torch.randn(M, K, 3, dtype=torch.float64)
    senders, mask = torch.randint(0, M, (M, K)), torch.rand(M, K) > 0.4
    ptype = torch.zeros(M, dtype=torch.long)
    el, too_many = compact_edges(senders, mask, int(mask.sum()) + 7)
    assert not bool(too_many)
    assert torch.equal(el.senders[el.mask], senders[mask])  # the entries keep the rows' order
    compact_in = torch.zeros(el.mask.numel(), 3, dtype=torch.float64)
    compact_in[:int(mask.sum())] = edges[mask]
    out_d = net(nodes, edges, ptype, senders, mask)
    gd = torch.autograd.grad(out_d.square().sum(), list(net.parameters()))
    out_c = net(nodes, compact_in, ptype, el.senders, el.mask, el.receivers)
    gc = torch.autograd.grad(out_c.square().sum(), list(net.parameters()))
    assert torch.allclose(out_c, out_d, rtol=1e-12, atol=1e-12)
    assert all(torch.allclose(a, b, rtol=1e-10, atol=1e-12) for a, b in zip(gc, gd))


def test_radius_graph_matches_torch_cluster():
    torch_cluster = pytest.importorskip("torch_cluster", reason="torch-cluster is not installed (optional cross-check)")
    from torchsph.surrogate.graph import RadiusGraph

    dom = Domain((0.0, 0.0), (1.0, 1.0))
    pos, _ = _cloud(2, 400, 2, False, seed=3)
    pos = pos.float()
    g = RadiusGraph(dom, 0.08, backend="torch")(pos)
    batch = torch.arange(2).repeat_interleave(400)
    e = torch_cluster.radius_graph(pos.reshape(-1, 2), 0.08, batch=batch, loop=True, max_num_neighbors=10000)
    ref = [set() for _ in range(800)]
    for j, i in e.t().tolist():
        ref[i].add(j)
    assert g.edge_sets() == ref


# ---------------------------------------------------------------------------------------------
def _cfg(dataset, out, *over):
    from hydra import compose, initialize_config_dir

    from torchsph.config import conf_dir
    from torchsph.surrogate.config import register

    register()
    with initialize_config_dir(config_dir=str(conf_dir() / "surrogate"), version_base=None):
        return compose("train", overrides=[f"dataset={dataset}", f"output.dir={out}", "model=gns_small",
                                           "trainer.accelerator=cpu", "trainer.progress=false", "train.num_workers=0",
                                           "graph.backend=torch", "eval.num_windows=1", "eval.rollout_steps=5",
                                           *over])


class _Losses:
    def __new__(cls):
        import lightning.pytorch as pl

        class Rec(pl.Callback):
            def __init__(self):
                self.losses = {}

            def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
                self.losses[int(batch["step"])] = float(outputs["loss"])

        return Rec()


def test_training_lowers_the_loss_and_resumes_exactly(dataset, tmp_path):
    from torchsph.surrogate.train import fit

    rec = _Losses()
    fit(_cfg(dataset, tmp_path / "a", "trainer.max_steps=100", "train.batch_size=2", "trainer.val_check_interval=50",
             "trainer.checkpoint_every_n_steps=1000", "train.noise_std=1e-5", "optim.lr=2e-3"), callbacks=[rec])
    losses = [rec.losses[s] for s in sorted(rec.losses)]
    assert len(losses) == 100
    first, last = np.mean(losses[:10]), np.mean(losses[-10:])
    assert last < first / 5, (first, last)  # the loss falls by more than a factor of 5 in 100 steps
    assert (tmp_path / "a" / "last.ckpt").is_file() and (tmp_path / "a" / "learning_curve.csv").is_file()
    rows = (tmp_path / "a" / "learning_curve.csv").read_text().splitlines()
    assert rows[0].startswith("step,wall_s,val_mse5,val_mse20") and len(rows) == 3
    # best.ckpt: the validation with the lowest MSE over the rollout steps, as LagrangeBench's "best"
    best = json.loads((tmp_path / "a" / "best.json").read_text())
    curve = [dict(zip(rows[0].split(","), r.split(","))) for r in rows[1:]]
    low = min(curve, key=lambda r: float(r["val_mse_rollout"]))
    assert best["step"] == int(low["step"]) and best["val/mse_rollout"] == pytest.approx(float(low["val_mse_rollout"]))
    assert (tmp_path / "a" / "best.ckpt").is_file()

    # resume: 6 steps, stop, resume to 8: steps 7 and 8 equal those of an uninterrupted run
    base = ("trainer.val_check_interval=1000", "trainer.checkpoint_every_n_steps=1000",
            "train.pushforward_steps=[-1,2]", "train.pushforward_unrolls=[0,2]", "train.pushforward_probs=[1,1]")
    full = _Losses()
    fit(_cfg(dataset, tmp_path / "full", "trainer.max_steps=8", *base), callbacks=[full])
    fit(_cfg(dataset, tmp_path / "part", "trainer.max_steps=6", *base))
    resumed = _Losses()
    fit(_cfg(dataset, tmp_path / "part", "trainer.max_steps=8", "ckpt_path=auto", *base), callbacks=[resumed])
    assert sorted(resumed.losses) == [6, 7]
    for s in (6, 7):
        assert resumed.losses[s] == pytest.approx(full.losses[s], rel=1e-6, abs=0)


def test_compact_layout_trains_as_the_dense_one(dataset, tmp_path):
    """graph.layout=compact: the same losses as the dense rows, step by step (the same sums in
    another order); bad values of the new keys are one-line errors."""
    from torchsph.config import ConfigError
    from torchsph.surrogate.train import fit

    runs = {}
    for layout in ("dense", "compact"):
        rec = _Losses()
        fit(_cfg(dataset, tmp_path / layout, "trainer.max_steps=12", "trainer.val_check_interval=1000",
                 "trainer.checkpoint_every_n_steps=1000", f"graph.layout={layout}", "trainer.matmul_precision=high"),
            callbacks=[rec])
        runs[layout] = [rec.losses[k] for k in sorted(rec.losses)]
    assert len(runs["compact"]) == 12
    assert runs["compact"] == pytest.approx(runs["dense"], rel=1e-4)
    for bad, match in (("trainer.matmul_precision=tf32", "matmul_precision"), ("trainer.compile=fast", "trainer.compile"),
                       ("train.cuda_graph_scope=all", "cuda_graph_scope")):
        with pytest.raises(ConfigError, match=match):
            fit(_cfg(dataset, tmp_path / "bad", "trainer.max_steps=1", bad))


@pytest.mark.parametrize("start,kinematic", [("clean", "model"), ("noisy", "truth")])
def test_pushforward_unroll_as_lagrangebench(dataset, start, kinematic):
    """One pushforward unroll. LagrangeBench (clean, model): the model predicts from the noisy
    window, its acceleration is integrated onto the clean positions, walls included, and the loss
    is taken on the unrolled sequence against the noisy window's target; (noisy, truth): from the
    noisy positions, walls on the window's frames."""
    from torchsph.surrogate.data import WindowDataset, collate, kinematic_mask
    from torchsph.surrogate.features import integrate, random_walk_noise, target_acceleration
    from torchsph.surrogate.module import GNSModule

    torch.manual_seed(0)
    train = {"noise_std": 1e-3, "pushforward_steps": [-1], "pushforward_unrolls": [1], "pushforward_probs": [1.0],
             "pushforward_start": start, "pushforward_kinematic": kinematic, "seed": 3}
    m = GNSModule({"num_mp_steps": 1, "latent_size": 8}, train, {}, {}, {"backend": "torch"}, str(dataset))
    batch = collate([WindowDataset(dataset, "train", 6, 1)[5]])
    pos, ptype = batch["position"], batch["particle_type"]
    loss = m.training_loss({"position": pos, "particle_type": ptype}, step=11)
    # the same by hand
    sim = m.simulator("cpu")
    B, N, L, dim = pos.shape
    noise = random_walk_noise(pos.reshape(N, L, dim), ptype.reshape(-1), 6, 1e-3, m._generator("cpu", 11))
    noisy = pos + noise.reshape(B, N, L, dim)
    a, _ = sim.accelerations(noisy[:, :, :6], ptype)
    base = pos[:, :, :6] if start == "clean" else noisy[:, :, :6]
    nxt = integrate(a, base.reshape(N, 6, dim), sim.norm, m.domain).reshape(B, N, dim)
    kin = kinematic_mask(ptype)[..., None]
    if kinematic == "truth":
        nxt = torch.where(kin, pos[:, :, 6], nxt)
    else:
        assert not torch.equal(nxt[kin.expand_as(nxt)], pos[:, :, 6][kin.expand_as(nxt)])  # walls moved
    cur = torch.cat([base[:, :, 1:], nxt[:, :, None]], 2)
    acc, _ = sim.accelerations(cur, ptype)
    target = target_acceleration(noisy[:, :, 5:8].reshape(N, 3, dim), sim.norm, m.domain)
    live = (~kin[..., 0]).reshape(-1).float()
    ref = (((acc - target) ** 2).sum(-1) * live).sum() / live.sum()
    assert float(loss) == pytest.approx(float(ref), rel=1e-6)


def test_boundary_features_and_default_noise_follow_the_metadata(dataset):
    """Boundary features as LagrangeBench's ``physical_feature_builder``: the distances of the last
    position to the lower and upper bounds / R, clipped to [-1, 1]; the default noise std is
    NOISE_TO_ACC_STD x the mean acc_std of the metadata."""
    from torchsph.surrogate.data import load_info
    from torchsph.surrogate.features import Normalization, domain_of, node_features
    from torchsph.surrogate.module import NOISE_TO_ACC_STD, default_noise_std

    info = load_info(dataset)
    R = info.radius
    (x0, x1), (y0, y1) = info.bounds
    last = torch.tensor([[x0 + 0.3 * R, y0 + 2 * R], [x1 - 0.5 * R, y1 + 0.25 * R]], dtype=torch.float64)
    pos = last[:, None, :].expand(2, 6, 2).clone()
    norm = Normalization.from_metadata(info.metadata, 0.0)
    f = node_features(pos, norm, info, domain_of(info))
    bound = f[:, 10:14]
    expected = torch.tensor([[0.3, 1.0, 1.0, 1.0], [1.0, 1.0, 0.5, -0.25]], dtype=torch.float64)
    assert torch.allclose(bound, expected, atol=1e-9)
    acc_std = info.metadata["acc_std"]
    assert default_noise_std(info.metadata) == pytest.approx(NOISE_TO_ACC_STD * float(np.mean(acc_std)), rel=1e-12)


def test_checkpoint_of_another_model_or_dataset_is_refused(dataset, tmp_path):
    from torchsph.surrogate.rollout import load_module
    from torchsph.surrogate.train import fit

    fit(_cfg(dataset, tmp_path / "r", "trainer.max_steps=2"))
    ck = tmp_path / "r" / "last.ckpt"
    with pytest.raises(ConfigError, match="another model config"):
        fit(_cfg(dataset, tmp_path / "r", "trainer.max_steps=4", f"ckpt_path={ck}", "model.latent_size=8"))
    other = make_dataset(tmp_path, name="2D_DAM_216_other", T=40, seed=5)
    with pytest.raises(ConfigError, match="another dataset"):
        load_module(ck, other)


@pytest.mark.parametrize("aggregate", ["delta", "updated"])
def test_gns_blockwise_edge_layer_equals_the_concatenation(aggregate):
    """The processor applied blockwise equals the reference block on [h_j, h_i, e_ij]: the node
    update sums the edge increments (delta, LagrangeBench / jraph GraphNetwork) or the updated edges."""
    from torchsph.surrogate.model import GNS, GNSConfig

    torch.manual_seed(0)
    cfg = GNSConfig(num_mp_steps=2, latent_size=8, aggregate=aggregate)
    net = GNS(4, 3, 2, cfg).double()
    M, K = 30, 5
    nodes, edges = torch.randn(M, 4, dtype=torch.float64), torch.randn(M, K, 3, dtype=torch.float64)
    senders, mask = torch.randint(0, M, (M, K)), torch.rand(M, K) > 0.3
    ptype = torch.zeros(M, dtype=torch.long)
    out = net(nodes, edges, ptype, senders, mask)
    h = net.node_encoder(torch.cat([nodes, net.embedding(ptype + 1)], -1))
    e = net.edge_encoder(edges)
    for s in range(2):
        de = net.edge_updates[s](torch.cat([h[senders], h[:, None].expand(M, K, 8), e], -1))
        agg = ((de if aggregate == "delta" else e + de) * mask[..., None]).sum(1)
        h, e = h + net.node_updates[s](torch.cat([h, agg], -1)), e + de
    assert torch.allclose(out, net.decoder(h), rtol=1e-12, atol=1e-12)


def test_gns_10_128_has_lagrangebench_parameter_count():
    """model=gns_10_128 is LagrangeBench's GNS-10-128 (haiku: hk.nets.MLP([128] * (n - 1) + [out])
    per block, LayerNorm except the decoder, a 9 x 16 type embedding): on DAM 2D (10 velocity +
    4 boundary + 2 force node inputs, 3 edge inputs) their count is
    encoder 20,992 + 17,280, 10 x (66,048 + 49,664) processor, decoder 16,770, embedding 144
    = 1,212,306 (the count of lagrangebench 0.2.0's GNS initialised with haiku). Initialisation
    as haiku: weights 1/sqrt(fan_in) x a normal truncated at 2 (std 0.88/sqrt(fan_in)), zero biases."""
    from omegaconf import OmegaConf

    from torchsph.config import conf_dir
    from torchsph.surrogate.model import GNS, GNSConfig

    yaml = OmegaConf.load(conf_dir() / "surrogate" / "model" / "gns_10_128.yaml")
    cfg = GNSConfig(**{k: v for k, v in yaml.items() if k != "defaults"})
    torch.manual_seed(0)
    net = GNS(5 * 2 + 4 + 2, 3, 2, cfg)
    assert net.num_parameters() == 1_212_306
    assert len([m for m in net.node_updates[0] if isinstance(m, torch.nn.Linear)]) == 2
    w = net.edge_updates[0][0].weight.detach()  # (128, 384)
    assert float(w.abs().max()) <= 2.0 / 384 ** 0.5 + 1e-7
    assert abs(float(w.std()) * 384 ** 0.5 - 0.8796) < 0.02
    assert float(net.edge_updates[0][0].bias.abs().max()) == 0.0
    deep = GNS(16, 3, 2, GNSConfig(num_mlp_layers=3, aggregate="updated"))  # the gns_10_128_h2 variant
    assert deep.num_parameters() == 1_592_082


def test_max_time_stops_the_run_and_writes_the_checkpoint(dataset, tmp_path):
    from torchsph.surrogate.config import parse_duration
    from torchsph.surrogate.train import fit

    assert parse_duration(10).total_seconds() == 600 and parse_duration("90s").total_seconds() == 90
    assert parse_duration("1.5h").total_seconds() == 5400
    with pytest.raises(ConfigError):
        parse_duration("soon")
    trainer, _ = fit(_cfg(dataset, tmp_path / "t", "trainer.max_steps=100000", "trainer.max_time=1s"))
    assert 0 < trainer.global_step < 100000 and (tmp_path / "t" / "last.ckpt").is_file()


def test_periodic_dataset_trains_and_rolls_out(tmp_path):
    """All axes periodic (graphs searched one by one, no distance-to-bounds features, wrapping)."""
    from torchsph.surrogate.features import num_node_features
    from torchsph.surrogate.rollout import load_module
    from torchsph.surrogate.simulator import rollout
    from torchsph.surrogate.data import WindowDataset
    from torchsph.surrogate.train import fit

    data = make_dataset(tmp_path, name="2D_TGV_216_40every1", force=None, periodic=True)
    trainer, module = fit(_cfg(data, tmp_path / "p", "trainer.max_steps=3", "train.batch_size=2"))
    assert trainer.global_step == 3 and module.info.force_fn is None
    assert num_node_features(module.info, 6) == 5 * 2  # velocities only
    m = load_module(tmp_path / "p" / "last.ckpt", data)
    w = WindowDataset(data, "test", 6, 5)[0]
    pred = rollout(m.simulator("cpu"), w["position"][None], w["particle_type"][None], 5)
    assert torch.isfinite(pred).all() and float(pred[..., 0].min()) >= 0 and float(pred[..., 0].max()) < 1.4
