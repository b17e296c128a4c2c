"""The report's 2D dam break (Colagrossi & Landrini 2003 / Buchner 2002 geometry).

Tank 5.366 H long (open top, walls 3 H high), water column 2 H long x H high at the left wall,
H = 1 m, rho0 = 1000 kg/m^3, g = 9.81 m/s^2, Tait EOS (gamma = 7, c0 = 50 m/s), inviscid with
artificial viscosity (alpha = 0.01) and density diffusion (delta = 0.1), dummy-particle walls. No
energy equation. The pressure term has the kernel-gradient correction (``kernel_correction``), and
the water holds no tension (``tension=false``: p >= 0, rho >= rho0, as a free-surface liquid at
ambient pressure; it removes the drag that a stretched tip otherwise feels): together they halve
the surge-front lag at H/dx = 40 (results/validation/validation_dam_break.md). ``scene.kernel_correction=false
scene.tension=true scene.alpha=0.02`` is the plain delta-SPH of the earlier runs.
The fluid starts at rest in hydrostatic equilibrium, p = rho0 g (H - y).

Diagnostics: ``front_x`` = largest x of a fluid particle (m); ``p_wall_P1`` = pressure on the
right wall at probe P1, y = 0.267 H (Buchner's sensor), defined as the mean of the SPH
(Shepard) interpolation of the fluid pressure at 5 points on the wall face x = L_tank spread
over y = 0.267 H +- 0.025 H (Pa).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

from ..config import ConfigError, require_positive
from ..domain import Domain
from ..eos import Tait
from ..probes import segment_average
from ..state import FLUID
from ..terms import ArtificialViscosity, Continuity, DensityDiffusion, Gravity, PressureGradient
from . import Discretisation, Scene, register, water_tank

P1_HEIGHT = 0.267  # probe P1 height / H (Buchner 2002: 0.16 m for H = 0.6 m)
P1_HALF_SEGMENT = 0.025  # half height of the averaging segment / H


@dataclass
class DamBreakConfig:
    name: str = "dam_break"
    dim: ClassVar[int] = 2
    H_over_dx: float = 40.0  # resolution: column height / particle spacing
    t_end: float = 1.0  # s (t* = 3.1: past the impact on the right wall, t* ~ 2.4)
    H: float = 1.0  # water column height (m)
    column_length: float = 2.0  # m
    tank_length: float = 5.366  # m
    tank_height: float = 3.0  # m (open top)
    rho0: float = 1000.0  # kg/m^3
    c0: float = 50.0  # m/s
    gamma: float = 7.0
    g: float = 9.81  # m/s^2
    alpha: float = 0.01  # artificial viscosity
    delta: float = 0.1  # density diffusion
    kernel_correction: bool = True  # Bonet-Lok corrected gradient in the pressure term
    tension: bool = False  # False: no tension, p = max(p, 0) and rho = max(rho, rho0) after each stage
    wall_layers: int = 3
    frame_dt: float = 0.01  # s

    def spacing(self) -> float:
        return self.H / self.H_over_dx

    @staticmethod
    def validate(c) -> None:
        if not c.H_over_dx > 0 or not math.isfinite(c.H_over_dx):
            raise ConfigError(f"scene.H_over_dx must be a positive number, got {c.H_over_dx}")
        if c.H_over_dx < 4:
            raise ConfigError(f"scene.H_over_dx={c.H_over_dx} gives fewer than 4 particles over the column height")
        if c.H_over_dx > 4000:
            raise ConfigError(f"scene.H_over_dx={c.H_over_dx} is absurdly fine (over 4000 across H)")
        require_positive(c, ("H", "column_length", "tank_length", "tank_height", "rho0", "c0", "gamma", "frame_dt"))
        if c.column_length > c.tank_length or c.H > c.tank_height:
            raise ConfigError("the water column does not fit in the tank (fluid and wall would overlap)")
        if c.wall_layers < 1:
            raise ConfigError("scene.wall_layers must be at least 1")


@register("dam_break", DamBreakConfig)
def build(c: DamBreakConfig, d: Discretisation) -> Scene:
    eos = Tait(rho0=c.rho0, c0=c.c0, gamma=c.gamma, p_min=None if c.tension else 0.0,
               rho_min=None if c.tension else c.rho0)
    tank = water_tank(d, eos, ((0.0, 0.0), (c.column_length, c.H)), ((0.0, 0.0), (c.tank_length, c.tank_height)),
                      rho0=c.rho0, g=c.g, min_layers=c.wall_layers)
    g = tank.gravity
    terms = (
        Continuity(),
        PressureGradient(kernel_correction=c.kernel_correction),
        ArtificialViscosity(alpha=c.alpha),
        DensityDiffusion(delta=c.delta, c0=c.c0, rho0=c.rho0, gravity=g),
        Gravity(g),
    )
    pad = tank.pad
    # open top: spray from the run-up jet may rise above the walls (at H/dx = 80 it passes 3 H at
    # t* = 4.35) and falls back; the domain box (cell grid, LOST check) extends to twice the wall height
    domain = Domain((-pad, -pad), (c.tank_length + pad, 2.0 * c.tank_height + pad))
    L, H = c.tank_length, c.H

    def diagnostics(s, t):
        fluid_x = s.pos[s.ptype == FLUID, 0]
        y0, y1 = (P1_HEIGHT - P1_HALF_SEGMENT) * H, (P1_HEIGHT + P1_HALF_SEGMENT) * H
        return {"front_x": float(fluid_x.max()),
                "p_wall_P1": segment_average(s, s.p, (L, y0), (L, y1), d.kernel, d.h)}

    def plots(outdir, scene):
        from ..plots import dam_break_plots

        dam_break_plots(outdir, c)

    return Scene(name="dam_break", dim=2, dx=d.dx, h=d.h, kernel=d.kernel, domain=domain, state=tank.state, eos=eos,
                 terms=terms, boundary=tank.boundary, t_end=c.t_end, frame_dt=c.frame_dt, rho0=c.rho0,
                 diagnostics=diagnostics, plots=plots, meta={"H": H, "g": c.g,
                                                          "expected_speed": math.sqrt(2.0 * c.g * H)})
