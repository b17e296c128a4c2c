"""Kernels: normalisation, gradient against finite differences, compact support."""
import math

import pytest
import torch

from torchsph.kernels import make_kernel

KERNELS = ["cubic_spline", "wendland_c2", "quintic_spline"]


@pytest.mark.parametrize("name", KERNELS)
@pytest.mark.parametrize("dim", [1, 2, 3])
def test_normalised(name, dim):
    k = make_kernel(name, dim)
    h = 0.7
    r = torch.linspace(0, k.support * h, 200001, dtype=torch.float64)
    shell = {1: 2.0, 2: 2 * math.pi * r, 3: 4 * math.pi * r**2}[dim]
    integral = torch.trapezoid(k.w(r, h) * shell, r)
    assert abs(float(integral) - 1.0) < 1e-6


@pytest.mark.parametrize("name", KERNELS)
@pytest.mark.parametrize("dim", [1, 2, 3])
def test_gradient_matches_finite_difference(name, dim):
    k = make_kernel(name, dim)
    h = 0.3
    r = torch.linspace(0.01, k.support * h - 0.01, 500, dtype=torch.float64)
    eps = 1e-6
    fd = (k.w(r + eps, h) - k.w(r - eps, h)) / (2 * eps)
    assert torch.allclose(k.dw_dr(r, h), fd, rtol=1e-5, atol=1e-8 / h ** (dim + 1))
    assert torch.allclose(k.grad_factor(r, h) * r, fd, rtol=1e-5, atol=1e-8 / h ** (dim + 1))


@pytest.mark.parametrize("name", KERNELS)
def test_compact_support_and_positive(name):
    k = make_kernel(name, 2)
    h = 1.0
    r = torch.linspace(0, 4, 401, dtype=torch.float64)
    w = k.w(r, h)
    assert (w[r >= k.support] == 0).all() and (w[r < k.support] > 0).all()
    assert (k.dw_dr(r, h) <= 0).all()
    assert torch.isfinite(k.grad_factor(torch.zeros(1, dtype=torch.float64), h)).all()


@pytest.mark.parametrize("name", KERNELS)
def test_lattice_partition_of_unity(name):
    """sum_j V_j W(x - x_j) = 1 on a square lattice of spacing dx with support 3 dx (to 1 %)."""
    k = make_kernel(name, 2)
    dx = 0.1
    h = 3 * dx / k.support
    g = torch.arange(-5, 6, dtype=torch.float64) * dx
    X, Y = torch.meshgrid(g, g, indexing="ij")
    r = torch.sqrt(X**2 + Y**2)
    assert abs(float((k.w(r, h) * dx * dx).sum()) - 1.0) < 0.01


def test_quintic_small_r_gradient_is_its_limit():
    """(1/r) dW/dr of the quintic spline tends to sigma f''(0) / h^(d+2) = -120 sigma / h^4 (2D) as r -> 0."""
    k = make_kernel("quintic_spline", 2)
    h = 0.2
    g = k.grad_factor(torch.tensor([0.0, 1e-6, 1e-3], dtype=torch.float64), h)
    assert torch.allclose(g, torch.full_like(g, -120.0 * k.sigma / h**4), rtol=1e-4)


def test_unknown_kernel():
    with pytest.raises(ValueError, match="unknown kernel"):
        make_kernel("gaussian_xyz", 2)
