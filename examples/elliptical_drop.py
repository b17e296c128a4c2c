"""A wall-free free-surface scene: a 2D drop of water stretching into an ellipse (Monaghan 1994).

    python -m torchsph scene=examples/elliptical_drop.py scene.R_over_dx=40

A circular drop of radius R (m), no gravity, no walls, starts with the velocity field
u = -A0 x, v = +A0 y (A0 in 1/s) and the pressure that holds it, p = rho0 A0^2 (R^2 - r^2) / 2
(Pa). An inviscid incompressible drop then stays an ellipse x^2/a^2 + y^2/b^2 <= 1 with a b = R^2
(its area is conserved), the velocity u = -A x, v = A y, and A(t), a(t) obeying

    dA/dt = A^2 (a^2 - b^2) / (a^2 + b^2),   da/dt = -A a,   b = R^2 / a,   a(0) = R, A(0) = A0

(Monaghan 1994, J. Comput. Phys. 110:399, sec. 5; Colagrossi 2005, thesis, sec. 4.6); the
pressure is p = p0(t) (1 - x^2/a^2 - y^2/b^2) with p0 = rho0 a^2 (A^2 - dA/dt) / 2. The ODE is
integrated with scipy (``exact_axes``). At t = 0.0076 s with R = 1 m, A0 = 100 1/s: b = 1.945 m.

The scene is written from docs/api.md with the terms' defaults (Continuity, PressureGradient and
ArtificialViscosity without arguments) and the delta-SPH density diffusion of Molteni &
Colagrossi (2009). Diagnostics (docs/validation.md, "Free surface: the elliptical drop"):
``semi_axis_a``, ``semi_axis_b`` (m), from the second moments of the particle positions, exact
for a drop that deforms linearly: a = R sqrt(<x^2>_t / <x^2>_0), likewise b with y;
``b_exact`` (m); ``area_error`` = a b / R^2 - 1 (0 for the exact solution); ``b_error`` =
b / b_exact - 1; ``p_centre`` and ``p_centre_exact`` (Pa), the pressure at the centre (Shepard
average over its kernel support) and p0(t).

Smoothing length: the scene declares h = 2 dx (``h_over_dx``, used unless solver.h_over_dx is set
on the command line). At t = 7.6 ms the particle rows are 1.94 dx apart, so at the package's
h = 1.3 dx (support 2.6 dx) each particle keeps one row of neighbours above and below, and the
area error grows with resolution (-0.5 % at R/dx = 40, -2.6 % at 60); at h = 2 dx the defaults
hold the area within 0.1 % and b within 0.4 % at R/dx = 20, 40 and 60 (docs/validation.md).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import torch

from torchsph.config import require_positive
from torchsph.domain import Domain
from torchsph.eos import Tait
from torchsph.geometry import lattice
from torchsph.scenes import Scene, make_state, register
from torchsph.state import FLUID
from torchsph.terms import ArtificialViscosity, Continuity, DensityDiffusion, PressureGradient


@dataclass
class EllipticalDropConfig:
    name: str = "elliptical_drop"
    dim: ClassVar[int] = 2
    # h = 2 dx: the drop stretches 3.8 : 1, its particle rows 1.94 dx apart at t_end; with h = 1.3 dx
    # (support 2.6 dx) one row above and below is left and the area error grows with resolution
    # (-0.52 / -2.55 % at R/dx = 40 / 60); at 2 dx it is +0.09 / +0.10 % (docs/validation.md)
    h_over_dx: ClassVar[float] = 2.0
    R_over_dx: float = 40.0  # resolution: drop radius / particle spacing
    t_end: float = 0.0076  # s (b = 1.945 R at the defaults)
    R: float = 1.0  # initial drop radius (m)
    A0: float = 100.0  # initial strain rate (1/s): u = -A0 x, v = A0 y
    rho0: float = 1000.0  # reference density (kg/m^3)
    c0: float = 1400.0  # sound speed (m/s), Monaghan's; the largest speed is A0 R = 100 m/s
    delta: float = 0.1  # density diffusion coefficient (delta-SPH); 0 turns it off
    frame_dt: float = 0.0004  # s

    def spacing(self) -> float:
        return self.R / self.R_over_dx

    @staticmethod
    def validate(c) -> None:
        require_positive(c, ("R_over_dx", "t_end", "R", "A0", "rho0", "c0", "frame_dt"))


def exact_axes(t, R: float, A0: float) -> dict[str, np.ndarray]:
    """The exact ellipse at times ``t`` (s): semi-axes ``a`` (along x) and ``b`` (along y) (m),
    strain rate ``A`` (1/s) and centre pressure per unit density ``p0_over_rho`` (m^2/s^2), from
    Monaghan's ODE (module docstring), integrated by scipy's DOP853 to a relative 1e-11."""
    from scipy.integrate import solve_ivp

    t = np.atleast_1d(np.asarray(t, dtype=float))

    def rhs(_, y):
        a, A = y
        b = R * R / a
        return [-A * a, A * A * (a * a - b * b) / (a * a + b * b)]

    t_max = max(float(t.max()), 1e-12)
    sol = solve_ivp(rhs, (0.0, t_max), [R, A0], method="DOP853", rtol=1e-11, atol=1e-13, dense_output=True)
    a, A = sol.sol(np.clip(t, 0.0, t_max))
    b = R * R / a
    dA = A * A * (a * a - b * b) / (a * a + b * b)
    return {"a": a, "b": b, "A": A, "p0_over_rho": 0.5 * a * a * (A * A - dA)}


@register("elliptical_drop", EllipticalDropConfig)
def build(c: EllipticalDropConfig, d) -> Scene:
    R, A0 = c.R, c.A0
    eos = Tait(rho0=c.rho0, c0=c.c0)
    pos = lattice((-R, -R), (R, R), d.dx)
    pos = pos[(pos * pos).sum(1) < R * R]
    r2 = (pos * pos).sum(1)
    rho = eos.density(0.5 * c.rho0 * A0 * A0 * (R * R - r2))
    vel = torch.stack([-A0 * pos[:, 0], A0 * pos[:, 1]], 1)
    state = make_state(pos, rho, eos, d.dx, fluid_vel=vel)
    terms = [Continuity(), PressureGradient(), ArtificialViscosity()]
    if c.delta > 0:
        terms.append(DensityDiffusion(delta=c.delta, c0=c.c0, rho0=c.rho0))
    # the box holds the drop at t_end with a margin: b(t_end) along y, a <= R along x
    b_end = float(exact_axes(c.t_end, R, A0)["b"][0])
    half = (1.2 * R + 2 * d.h, 1.2 * b_end + 2 * d.h)
    domain = Domain((-half[0], -half[1]), half)
    x2_0, y2_0 = float((pos[:, 0] ** 2).mean()), float((pos[:, 1] ** 2).mean())
    support = d.kernel.support * d.h

    def diagnostics(s, t):
        f = s.ptype == FLUID
        x = s.pos[f].double()
        centre = x.mean(0)
        x = x - centre
        a = R * math.sqrt(float((x[:, 0] ** 2).mean()) / x2_0)
        b = R * math.sqrt(float((x[:, 1] ** 2).mean()) / y2_0)
        ex = exact_axes(t, R, A0)
        b_ex = float(ex["b"][0])
        w = d.kernel.w(torch.linalg.vector_norm(x, dim=1), d.h)
        near = torch.linalg.vector_norm(x, dim=1) < support
        p_c = float((w[near] * s.p[f].double()[near]).sum() / w[near].sum())
        return {"semi_axis_a": a, "semi_axis_b": b, "b_exact": b_ex, "area_error": a * b / (R * R) - 1.0,
                "b_error": b / b_ex - 1.0, "p_centre": p_c, "p_centre_exact": c.rho0 * float(ex["p0_over_rho"][0])}

    def plots(outdir, scene):
        drop_plots(outdir, c, scene.h / scene.dx)

    return Scene(name=c.name, dim=2, dx=d.dx, h=d.h, kernel=d.kernel, domain=domain, state=state, eos=eos,
                 terms=tuple(terms), t_end=c.t_end, frame_dt=c.frame_dt, rho0=c.rho0, diagnostics=diagnostics,
                 plots=plots, meta={"R": R, "A0": A0})


def drop_plots(outdir, c: EllipticalDropConfig, h_over_dx: float) -> None:
    """elliptical_drop.png: the particles at the last frame coloured by pressure, with the exact
    ellipse, and b(t), a(t) against the exact semi-axes."""
    from pathlib import Path

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from torchsph.io import read_table, read_trajectory

    outdir = Path(outdir)
    tr = read_trajectory(outdir / "trajectory.h5")
    d = read_table(outdir / "diagnostics.csv")
    k = len(tr["time"]) - 1
    t = float(tr["time"][k])
    ex = exact_axes(t, c.R, c.A0)
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(10, 5.5), gridspec_kw={"width_ratios": [1, 1.4]})
    pos = tr["position"][k]
    sc = ax.scatter(pos[:, 0], pos[:, 1], s=max(0.3, min(6.0, 8e3 / pos.shape[0])), c=tr["pressure"][k] / 1e6,
                    cmap="viridis", linewidths=0)
    th = np.linspace(0, 2 * np.pi, 400)
    ax.plot(ex["a"][0] * np.cos(th), ex["b"][0] * np.sin(th), "r-", lw=1, label="exact ellipse")
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(f"t = {t * 1e3:.2f} ms, R/dx = {c.R_over_dx:g}, h = {h_over_dx:g} dx")
    ax.legend(loc="upper right", fontsize=8)
    fig.colorbar(sc, ax=ax, label="p (MPa)", shrink=0.8)
    tt = np.linspace(0.0, max(float(d["time"][-1]), 1e-12), 200)
    ee = exact_axes(tt, c.R, c.A0)
    ax2.plot(tt * 1e3, ee["b"] / c.R, "k-", lw=1, label="b exact")
    ax2.plot(tt * 1e3, ee["a"] / c.R, "k--", lw=1, label="a exact")
    ax2.plot(d["time"] * 1e3, d["semi_axis_b"] / c.R, "o", ms=3, label="b SPH")
    ax2.plot(d["time"] * 1e3, d["semi_axis_a"] / c.R, "s", ms=3, label="a SPH")
    ax2.set_xlabel("t (ms)")
    ax2.set_ylabel("semi-axis / R")
    ax2.grid(alpha=0.3)
    ax2.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(outdir / "elliptical_drop.png", dpi=110)
    plt.close(fig)
