"""Under-resolved spray (torchsph.spray.AmbientSpray, the dam break's ``ambient_spray``): isolated
fluid particles of the dam-break material that collide do not rebound off their continuity
pressure, a dilute spray does not pump speed, and a resolved liquid runs bit for bit as without it."""
from __future__ import annotations

import dataclasses
import functools
import math

import pytest
import torch
from omegaconf import OmegaConf

from torchsph.app import build_scene, compose
from torchsph.config import ConfigError
from torchsph.domain import Domain
from torchsph.runner import Runner
from torchsph.scenes import make_state
from torchsph.solver import Solver
from torchsph.spray import AmbientSpray, support_moment, support_moment_on_list
from torchsph.terms import Gravity, make_pairs

H_OVER_DX = 50  # the dam break of the dataset recipe


@functools.lru_cache(maxsize=None)
def _dam_break(spray: bool):
    cfg = compose(["scene=dam_break", f"scene.H_over_dx={H_OVER_DX}", f"scene.ambient_spray={str(spray).lower()}"])
    return cfg, build_scene(cfg)


def _solver(pos_dx, vel, spray: bool, mode="pairs", box=None, periodic=False):
    """A solver of the dam-break material (H/50) for free fluid particles at ``pos_dx`` (in units
    of dx), no walls, no gravity; ``box`` (m) a square domain side, periodic or closed."""
    cfg, sc = _dam_break(spray)
    terms = tuple(t for t in sc.terms if not isinstance(t, Gravity))
    assert any(isinstance(t, AmbientSpray) for t in terms) == spray
    pos = torch.tensor(pos_dx, dtype=torch.float64) * sc.dx
    n = pos.shape[0]
    st = make_state(pos, torch.full((n,), 1008.0 if box is None else 1000.0, dtype=torch.float64), sc.eos, sc.dx,
                    fluid_vel=torch.as_tensor(vel, dtype=torch.float64))
    dom = Domain((-1.0, -1.0), (1.0, 1.0)) if box is None else Domain((0.0, 0.0), (box, box),
                                                                      periodic=(periodic, periodic))
    scene = dataclasses.replace(sc, state=st, terms=terms, boundary=None, domain=dom, diagnostics=None, plots=None,
                                probes=())
    solc = OmegaConf.to_object(cfg.solver)
    solc.interactions = mode
    return Solver(scene, solc, "cpu", torch.float64)


def _run(sol, t_end, every=None):
    """Final state of ``sol`` at t_end (s) and the largest speed seen at the sample times."""
    r = Runner(sol, 50, None).start()
    vmax = float(sol.scene.state.vel.norm(dim=1).max())
    t = 0.0
    dt = every or t_end
    while t < t_end - 1e-12:
        t = min(t + dt, t_end)
        r.advance_to(t)
        vmax = max(vmax, float(r.s.vel.norm(dim=1).max()))
    return r.s.in_original_order(), vmax


def _ke(v):
    return 0.5 * float((v * v).sum())


@pytest.mark.parametrize("mode", ["pairs", "fused"])
def test_head_on_pair_rebounds_without_and_coalesces_with(mode):
    """Two lone particles (rho = 1008 kg/m^3, as spray leaves the bulk) meeting head on at 2 m/s
    each: the continuity pressure makes the collision elastic (the velocities reverse); held at
    the ambient state, with the spray viscosity, they stop against each other about dx apart
    (a two-particle droplet): no rebound, no overlap."""
    pos, vel = [[0.0, 0.0], [3.0, 0.0]], [[2.0, 0.0], [-2.0, 0.0]]
    off, _ = _run(_solver(pos, vel, False, mode), 0.03)
    assert float(off.vel[0, 0]) < -0.9 * 2.0 and float(off.vel[1, 0]) > 0.9 * 2.0  # rebound, 99 % of the speed
    on, _ = _run(_solver(pos, vel, True, mode), 0.03)
    assert float((on.vel[0] - on.vel[1]).norm()) < 0.05 * 4.0  # relative speed 4 m/s -> under 0.2 m/s
    assert _ke(on.vel) < 0.01 * _ke(torch.tensor(vel))
    assert float(on.vel.sum(0).abs().max()) < 1e-12  # momentum kept
    assert 0.5 < float((on.pos[0] - on.pos[1]).norm()) * H_OVER_DX < 2.0  # apart by about dx, not on top


def test_fused_and_pairs_agree_on_spray():
    """The ambient state reaches both execution paths: the same trajectory of a colliding pair."""
    pos, vel = [[0.0, 0.0], [3.0, 0.7]], [[2.0, 0.0], [-2.0, 0.0]]
    a, _ = _run(_solver(pos, vel, True, "pairs"), 0.03)
    b, _ = _run(_solver(pos, vel, True, "fused"), 0.03)
    assert torch.allclose(a.vel, b.vel, rtol=0, atol=1e-10) and torch.allclose(a.pos, b.pos, rtol=0, atol=1e-12)


class _CountingOps:
    """The fused op namespace with a count of the calls of each op."""

    def __init__(self, ops):
        self.ops, self.calls = ops, {}

    def __getattr__(self, name):
        fn = getattr(self.ops, name)

        def call(*a, **k):
            self.calls[name] = self.calls.get(name, 0) + 1
            return fn(*a, **k)
        return call


@pytest.mark.parametrize("mode", ["pairs", "fused"])
def test_spray_adds_no_interaction_pass(mode, monkeypatch):
    """The colliding pair (both particles spray) over 10 steps: with the spray model a step makes
    one interaction pass per stage of TVD-RK3, as without it (the fused op's calls; on the pair
    path the pair geometries built and the separate moment sums), the marks coming from the
    moment that the first stage's pass leaves in the carry."""
    import torchsph.solver as solver_module

    pos, vel = [[0.0, 0.0], [3.0, 0.0]], [[2.0, 0.0], [-2.0, 0.0]]
    passes = {}
    for spray in (False, True):
        sol = _solver(pos, vel, spray, mode)
        r = Runner(sol, max_steps=10).start()
        counted = {"pairs": 0}
        for name in ("make_pairs", "support_moment_on_list"):
            fn = getattr(solver_module, name)

            def wrapped(*a, _fn=fn, **k):
                counted["pairs"] += 1
                return _fn(*a, **k)
            monkeypatch.setattr(solver_module, name, wrapped)
        if mode == "fused":
            sol._fused_ops = _CountingOps(sol._fused_ops)
        r.advance_to(1.0)
        monkeypatch.undo()
        assert r.step_count == 10
        passes[spray] = sol._fused_ops.calls if mode == "fused" else counted
        if spray:
            assert bool(sol.spray.marked(r.s, r.carry.moment).all())  # both particles are spray
    assert passes[True] == passes[False] == ({"wcsph_rates": 30} if mode == "fused" else {"pairs": 30})


def _moment_all_pairs(s, sol):
    """support_moment over every pair of particles (no list), as a check of the list-based sums."""
    r_ij = s.pos[:, None, :] - s.pos[None, :, :]
    r2 = (r_ij * r_ij).sum(-1)
    F = sol.kernel.grad_factor(torch.sqrt(r2), sol.h)
    return ((s.m / s.rho)[None, :] * -F * r2).sum(1) / s.dim


@pytest.mark.parametrize("graphs", [False, True], ids=["eager", "graph_bodies"])
def test_spray_marks_follow_the_particle_order(graphs, monkeypatch):
    """The dam break (H/10, spray on) over 0.4 s with a list rebuild, and so a reordering, every
    step: the moment that marks a step's spray (carried from the step before) belongs to the
    particles of the step's start state, to within what a step changes it (a misaligned one is
    off by 0.3-1 between the bulk, the surface and the walls), on the eager step and on the
    CUDA-graph path's static buffers (bodies called directly), which agree bit for bit."""
    from support import replay_graphs_by_direct_calls

    replay_graphs_by_direct_calls(monkeypatch)
    seen = []
    marked = AmbientSpray.marked

    def recording(self, s, moment):
        seen.append((s, moment))
        return marked(self, s, moment)
    monkeypatch.setattr(AmbientSpray, "marked", recording)
    out = []
    for g in sorted({False, graphs}):
        seen.clear()
        cfg = compose(["scene.H_over_dx=10", "scene.ambient_spray=true", "solver.rebuild_every=1"])
        sol = Solver(build_scene(cfg), OmegaConf.to_object(cfg.solver), "cpu", torch.float64)
        sol.use_graphs = sol.graph_rebuild = g
        r = Runner(sol, sync_every=7).start()
        pid0 = r.s.pid.clone()
        r.advance_to(0.4)
        assert not torch.equal(r.s.pid, pid0) and len(seen) == r.step_count  # reordered; one marking a step
        worst = max(float((m - _moment_all_pairs(s, sol))[s.ptype == 0].abs().max()) for s, m in seen[::5])
        assert worst < 0.05
        out.append(r.s)
    if graphs:
        sa, sb = out
        assert torch.equal(sa.pos, sb.pos) and torch.equal(sa.vel, sb.vel) and torch.equal(sa.rho, sb.rho)


def test_restart_carries_the_moment():
    """A checkpoint holds the carried moment: a run of the colliding pair restarted from one after
    8 steps goes on bit for bit; one without the moment (marks then from the moment of the restart
    state) goes on as a run of the same model."""
    from torchsph.checkpoint import checkpoint_state, restore

    pos, vel = [[0.0, 0.0], [3.0, 0.0]], [[2.0, 0.0], [-2.0, 0.0]]
    whole = Runner(_solver(pos, vel, True), max_steps=16).start().advance_to(1.0)
    first = Runner(_solver(pos, vel, True), max_steps=8).start().advance_to(1.0)
    d = checkpoint_state(first)
    assert d["carry"]["moment"].shape == (2,)
    again = restore(Runner(_solver(pos, vel, True), max_steps=16), d).advance_to(1.0)
    assert torch.equal(again.s.vel, whole.s.vel) and torch.equal(again.carry.moment, whole.carry.moment)
    d["carry"].pop("moment")
    bare = restore(Runner(_solver(pos, vel, True), max_steps=16), d).advance_to(1.0)
    assert torch.allclose(bare.s.vel, whole.s.vel, rtol=0, atol=1e-9)


def test_oblique_collision_does_not_pump_speed():
    """A particle moving at 3 m/s along x is hit from above by one falling at 3 m/s: the elastic
    collision hands it the other's normal velocity, |v| -> 4.1 m/s (up to sqrt(3^2 + 3^2): the
    spray kick of the dam break); held at the ambient state neither particle gets faster than
    3 m/s (to 2 %)."""
    pos, vel = [[0.0, 0.0], [2.5, 3.5]], [[3.0, 0.0], [0.0, -3.0]]  # they meet with the contact normal near y
    _, vmax_off = _run(_solver(pos, vel, False, "fused"), 0.04, every=0.002)
    assert vmax_off > 1.2 * 3.0
    on, vmax_on = _run(_solver(pos, vel, True, "fused"), 0.04, every=0.002)
    assert vmax_on <= 1.02 * 3.0
    assert _ke(on.vel) < _ke(torch.tensor(vel))


def test_dilute_spray_does_not_heat():
    """16 particles at one speed in random directions in a periodic box 20 dx wide (4 % liquid):
    with elastic collisions the speeds spread (the fastest gains over 20 %); held at the ambient
    state the fastest never exceeds the start and more kinetic energy is dissipated."""
    n, L, v0 = 16, 20, 3.0
    g = torch.Generator().manual_seed(0)
    k = math.isqrt(n)
    grid = torch.stack(torch.meshgrid(torch.arange(k), torch.arange(k), indexing="ij"), -1).reshape(-1, 2).double()
    pos = (grid + 0.5) * (L / k)
    ang = torch.rand(n, generator=g, dtype=torch.float64) * 2 * math.pi
    vel = v0 * torch.stack([ang.cos(), ang.sin()], 1)
    vel = vel - vel.mean(0)
    box = L / H_OVER_DX
    v_start = float(vel.norm(dim=1).max())
    off, vmax_off = _run(_solver(pos.tolist(), vel, False, "fused", box=box, periodic=True), 0.08, every=0.005)
    assert vmax_off > 1.2 * v_start  # 3.91 -> 5.53 m/s
    on, vmax_on = _run(_solver(pos.tolist(), vel, True, "fused", box=box, periodic=True), 0.08, every=0.005)
    assert vmax_on <= v_start * (1 + 1e-9)
    assert _ke(on.vel) < min(0.9 * _ke(vel), _ke(off.vel))  # 86 % of the start, against 91 % without


def test_resolved_liquid_is_bit_identical():
    """The dam break at H/10 over its first 0.15 s (the collapse, no spray): every field the same
    bit for bit with and without the ambient spray, and no particle is marked."""
    states = []
    for spray in ("true", "false"):
        cfg = compose(["scene.H_over_dx=10", f"scene.ambient_spray={spray}"])
        sol = Solver(build_scene(cfg), OmegaConf.to_object(cfg.solver), "cpu", torch.float32)
        r = Runner(sol, 50, None).start()
        r.advance_to(0.15)
        states.append((r.s, r.nbrs, sol))
    (a, nb, sol), (b, _, _) = states
    for name in ("pos", "vel", "rho", "p"):
        assert torch.equal(getattr(a, name), getattr(b, name)), name
    assert not bool(sol.spray.marked(a, sol.support_moment(a, nb)).any())


def test_moment_values():
    """support_moment: 0 alone, at most 0.114 per neighbour (Wendland C2, h = 1.3 dx), about 1 in
    a full support; the initial column's top corner (0.381) is above the default threshold."""
    cfg = compose([f"scene.H_over_dx={H_OVER_DX}", "scene.ambient_spray=true"])
    sol = Solver(build_scene(cfg), OmegaConf.to_object(cfg.solver), "cpu", torch.float64)
    s = sol.initial_state()
    nb = sol.allocate(s)
    s = s.permute(nb.order)
    m_all = support_moment(s, make_pairs(s.pos, nb, sol.kernel, sol.h, sol.scene.domain))
    fl = s.ptype == 0
    assert torch.allclose(support_moment_on_list(s, nb, sol.kernel, sol.h, sol.scene.domain), m_all, rtol=0, atol=1e-12)
    assert sol.fused is not None  # the fused kernel's continuity sum gives the same moment
    assert torch.allclose(sol.support_moment(s, nb)[fl], m_all[fl], rtol=0, atol=1e-12)
    m = m_all[s.ptype == 0]
    assert 0.97 < float(m.max()) < 0.98 and 0.38 < float(m.min()) < 0.39
    assert float(m.min()) > sol.spray.min_moment
    for r in (0.5, 1.04, 1.5, 2.0):
        pair = _solver([[0.0, 0.0], [r, 0.0]], [[0.0, 0.0]] * 2, True)
        s = pair.initial_state()
        nb = pair.allocate(s)
        s = s.permute(nb.order)
        mm = support_moment(s, make_pairs(s.pos, nb, pair.kernel, pair.h, pair.scene.domain))
        assert 0.0 < float(mm.max()) <= 0.1141
        if r == 1.04:
            assert float(mm.max()) > 0.113


def test_bad_threshold_is_a_config_error():
    with pytest.raises(ConfigError, match="spray_moment"):
        build_scene(compose(["scene.spray_moment=1.5"]))
    with pytest.raises(ConfigError, match="spray_alpha"):
        build_scene(compose(["scene.spray_alpha=-0.1"]))
    with pytest.raises(ValueError, match="min_moment"):
        AmbientSpray(rho_ambient=1000.0, min_moment=0.0)
