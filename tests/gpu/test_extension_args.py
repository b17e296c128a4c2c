"""The compiled ops' path arguments on a CUDA device (``python -m pytest -m gpu tests/gpu``):

- cell_list ``method`` = auto, direct, staged: the three row write paths of the CUDA kernels give
  identical outputs, and the same permutation and neighbour sets as the torch backend;
- the fused ops' ``threads_per_row`` = 1, 2, 4, 8, 16: the same rates as one thread per row, up
  to the order of the additions (float64), and the same as the pair path.

Skipped with a reason without a CUDA device.
"""
import dataclasses

import pytest
import torch

pytestmark = [
    pytest.mark.gpu,
    pytest.mark.skipif(not torch.cuda.is_available(),
                       reason="needs a CUDA device (torch.cuda.is_available() is false)"),
]


@pytest.mark.parametrize("dim", [2, 3])
def test_cuda_write_paths_agree(dim):
    from torchsph.domain import Domain
    from torchsph.neighbors import NeighborSearch, as_sets

    gen = torch.Generator().manual_seed(dim)
    n = 20000 if dim == 2 else 30000
    dom = Domain((0.0,) * dim, (1.0,) * dim, (True,) + (False,) * (dim - 1))
    pos = torch.rand(n, dim, generator=gen, dtype=torch.float64).cuda()
    cutoff = 2.6 * (1.0 / n) ** (1 / dim)
    ref = NeighborSearch(dom, cutoff, backend="torch").allocate(pos)
    got = {m: NeighborSearch(dom, cutoff, backend="cuda", method=m).update(pos, ref)
           for m in ("auto", "direct", "staged")}
    for m in ("direct", "staged"):
        for a, b in zip((got["auto"].order, got["auto"].idx, got["auto"].count, got["auto"].overflow),
                        (got[m].order, got[m].idx, got[m].count, got[m].overflow)):
            assert torch.equal(a, b), m
    assert torch.equal(got["auto"].order, ref.order)
    assert as_sets(got["auto"]) == as_sets(ref)


@pytest.mark.parametrize("tpr", [2, 4, 8, 16])
def test_fused_threads_per_row_agree(tpr):
    from omegaconf import OmegaConf

    from torchsph.app import build_scene, compose
    from torchsph.solver import Solver

    cfg = compose(["scene.H_over_dx=20"])
    sc = OmegaConf.to_object(cfg.solver)
    sc.interactions, sc.compile = "fused", False
    pa_cfg = dataclasses.replace(sc, interactions="pairs")
    scene = build_scene(cfg)
    fu, pa = Solver(scene, sc, "cuda", torch.float64), Solver(scene, pa_cfg, "cuda", torch.float64)
    s = fu.initial_state()
    g = torch.Generator().manual_seed(1)
    s = s.replace(vel=s.vel + 0.3 * torch.randn(s.vel.shape, generator=g, dtype=s.vel.dtype).cuda())
    nb = fu.allocate(s)
    s = s.permute(nb.order)
    t = torch.zeros((), dtype=torch.float64, device="cuda")
    one, ref = fu.rhs(s, t, nb)[1], pa.rhs(s, t, nb)[1]
    fu.fused = dataclasses.replace(fu.fused, threads_per_row=tpr)
    many = fu.rhs(s, t, nb)[1]
    fl = s.ptype == 0
    for a, b, c in ((many.dv_dt, one.dv_dt, ref.dv_dt), (many.drho_dt, one.drho_dt, ref.drho_dt)):
        scale = float(c[fl].abs().max())
        assert float((a[fl] - b[fl]).abs().max()) <= 1e-12 * scale
        assert float((a[fl] - c[fl]).abs().max()) <= 1e-11 * scale
