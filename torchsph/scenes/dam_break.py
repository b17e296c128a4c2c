"""The report's 2D dam break (Colagrossi & Landrini 2003 / Buchner 2002 geometry).

Tank 5.366 H long (open top, walls 3 H high), water column 2 H long x H high at the left wall,
H = 1 m, rho0 = 1000 kg/m^3, g = 9.81 m/s^2, Tait EOS (gamma = 7, c0 = 50 m/s), inviscid with
artificial viscosity (alpha = 0.01) and density diffusion (delta = 0.1), dummy-particle walls. No
energy equation. The pressure term has the kernel-gradient correction (``kernel_correction``), and
the water holds no tension (``tension=false``: p >= 0, rho >= rho0, as a free-surface liquid at
ambient pressure; it removes the drag that a stretched tip otherwise feels): together they halve
the surge-front lag at H/dx = 40 (results/validation/validation_dam_break.md). ``scene.kernel_correction=false
scene.tension=true scene.alpha=0.02`` is the plain delta-SPH of the earlier runs. With
``scene.ambient_spray=true`` (the dataset recipes' choice; off by default, for its cost a step,
docs/robustness.md) spray particles (at most about two neighbours: kernel moment tr(M_i)/2 < ``spray_moment``) are held at
rho0 and p = 0 in every stage and their pairs get the extra artificial viscosity ``spray_alpha``
(torchsph.spray), so that two of them that meet coalesce instead of bouncing off each other's
continuity pressure.
The fluid starts at rest in hydrostatic equilibrium, p = rho0 g (H - y).

Diagnostics (per output frame): ``front_x`` = largest x of a fluid particle (m); ``p_wall_P1``,
``p_wall_P2`` = pressure on the right wall at Buchner's sensors P1 (y = 0.267 H) and P2
(y = 0.973 H) by the sensor ``wall_sensor`` (Pa); ``p_P1_<sensor>`` = P1 by every sensor, over the
segment y = 0.267 H +- 0.025 H of the wall face x = L_tank:
  shepard     mean of the SPH (Shepard) interpolation of the fluid pressure at 5 points on the
              segment (the default);
  shepard_2h  the same with twice the smoothing length;
  wall        mean extrapolated (Adami) pressure of the first wall layer behind the segment;
  fluid       mean pressure of the fluid particles within one kernel radius of the face;
  force       the normal force of the fluid on the wall particles behind the segment over the
              segment's length (``torchsph.probes.wall_force_pressure``): what a flush transducer
              measures, the momentum the fluid gives up against the wall;
  low         the Shepard interpolation at one point LOW_OFFSET H below the sensor's height on the
              face (P1: y = 0.2 H, where the PySPH and JAX-SPH validations of this case sample);
  span        the Shepard interpolation with 2h, mean of 5 points from the sensor's height down
              SPAN_LENGTH H, half a spacing inside the face (the shifted probe of Adami, Hu & Adams
              2012, as TrixiParticles' validation places it: the experiment's centre at its top);
(the wall-particle sensors span the segment grown by dx/2 to whole wall rows); ``runup`` = the
run-up height at the right wall, largest y of a fluid particle within one kernel radius of it (m);
``vy_P1`` = mean vertical velocity of the fluid of the ``fluid`` sensor (m/s).
``probe_every`` > 0 also writes the Shepard pressure at the P1 and P2 points every that many steps
to probes.csv. The P1 study against the experiment: scripts/validation/dam_break_p1_study.py and
docs/validation.md (dam break).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

from ..config import ConfigError, require_positive
from ..domain import Domain
from ..eos import Tait
from ..probes import box_max, box_mean, segment_average, wall_force_pressure
from ..state import FLUID, SOLID_WALL
from ..spray import DEFAULT_ALPHA, DEFAULT_MIN_MOMENT, AmbientSpray
from ..terms import ArtificialViscosity, Continuity, DensityDiffusion, Gravity, PressureGradient
from . import Discretisation, Scene, register, water_tank

P1_HEIGHT = 0.267  # probe P1 height / H (Buchner 2002: 0.16 m for H = 0.6 m)
P2_HEIGHT = 0.973  # probe P2 height / H (Buchner 2002: 0.584 m for H = 0.6 m)
P1_HALF_SEGMENT = 0.025  # half height of the averaging segment / H
# the probe conventions of published simulations of this case, relative to the transducer's height:
LOW_OFFSET = 0.067  # / H: the "low" sensor sits this far below it (P1: y = 0.2 H, where PySPH and JAX-SPH sample)
SPAN_LENGTH = 0.15  # / H: the "span" sensor covers this length below it (0.09 m at H = 0.6 m), with 2h: the
#                     shifted probe of Adami, Hu & Adams (2012) as TrixiParticles' validation sets it up
WALL_SENSORS = ("shepard", "shepard_2h", "wall", "fluid", "force", "low", "span")  # DamBreakConfig.wall_sensor


@dataclass
class DamBreakConfig:
    name: str = "dam_break"
    dim: ClassVar[int] = 2
    H_over_dx: float = 40.0  # resolution: column height / particle spacing
    t_end: float = 1.6  # s (t* = 5.0: past the impact on the right wall, t* ~ 2.4, into the P1 plateau, t* 4-5)
    H: float = 1.0  # water column height (m)
    column_length: float = 2.0  # m
    tank_length: float = 5.366  # m
    tank_height: float = 3.0  # m (open top)
    rho0: float = 1000.0  # kg/m^3
    c0: float = 50.0  # m/s
    gamma: float = 7.0
    g: float = 9.81  # m/s^2
    alpha: float = 0.01  # artificial viscosity
    beta: float = 0.0  # quadratic (Monaghan beta) artificial viscosity
    delta: float = 0.1  # density diffusion
    kernel_correction: bool = True  # Bonet-Lok corrected gradient in the pressure term
    tension: bool = False  # False: no tension, p = max(p, 0) and rho = max(rho, rho0) after each stage
    ambient_spray: bool = False  # spray (support moment < spray_moment) at rho0, p = 0 in every stage (torchsph.spray); on in the dataset recipes
    spray_moment: float = DEFAULT_MIN_MOMENT  # tr(M_i)/d below which a particle is spray (0.25: <= 2 neighbours)
    spray_alpha: float = DEFAULT_ALPHA  # extra artificial viscosity (Monaghan alpha) of the pairs with a spray particle
    wall_layers: int = 3
    frame_dt: float = 0.01  # s
    wall_sensor: str = "shepard"  # the sensor of p_wall_P1 / p_wall_P2: one of WALL_SENSORS (see the module doc)
    probe_every: int = 0  # > 0: the Shepard pressure at P1 and P2 also written to probes.csv every this many steps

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
        if c.wall_sensor not in WALL_SENSORS:
            raise ConfigError(f"scene.wall_sensor must be one of {', '.join(WALL_SENSORS)}, got {c.wall_sensor!r}")
        if c.probe_every < 0:
            raise ConfigError(f"scene.probe_every must be >= 0, got {c.probe_every}")
        if not 0.0 < c.spray_moment < 1.0:
            raise ConfigError(f"scene.spray_moment must lie between 0 and 1 (a fraction of a full support), "
                              f"got {c.spray_moment}")
        if not 0.0 <= c.spray_alpha <= 1.0:
            raise ConfigError(f"scene.spray_alpha must lie between 0 and 1, got {c.spray_alpha}")


@register("dam_break", DamBreakConfig)
def build(c: DamBreakConfig, d: Discretisation) -> Scene:
    eos = Tait(rho0=c.rho0, c0=c.c0, gamma=c.gamma, p_min=None if c.tension else 0.0,
               rho_min=None if c.tension else c.rho0)
    tank = water_tank(d, eos, ((0.0, 0.0), (c.column_length, c.H)), ((0.0, 0.0), (c.tank_length, c.tank_height)),
                      rho0=c.rho0, g=c.g, min_layers=c.wall_layers)
    g = tank.gravity
    terms = (
        Continuity(kernel_correction=False),
        PressureGradient(kernel_correction=c.kernel_correction, correction_guard="trace"),
        ArtificialViscosity(alpha=c.alpha, beta=c.beta),
        DensityDiffusion(delta=c.delta, c0=c.c0, rho0=c.rho0, gravity=g),
        Gravity(g),
    ) + ((AmbientSpray(rho_ambient=c.rho0, min_moment=c.spray_moment, alpha=c.spray_alpha),) if c.ambient_spray else ())
    pad = tank.pad
    # open top: spray from the run-up jet rises above the walls (at H/dx = 80 past 3 H at t* = 4.35,
    # at H/dx = 160 a droplet past 6 H at t* = 4.98) and falls back. The cell grid reaches twice the
    # wall height; above it a particle sits in the top cells (the search stays exact) and is not lost.
    # A droplet that flies over a side wall and out of the box sideways is retired (torchsph.outflow);
    # one through the floor is a leak, and stops the run
    domain = Domain((-pad, -pad), (c.tank_length + pad, 2.0 * c.tank_height + pad),
                    exits=("retire", "retire", "stop", "open"))
    L, H = c.tank_length, c.H
    rc = d.kernel.support * d.h  # kernel support radius (m)

    def sensors(s, y_probe):
        """Pressure on the right wall at height y_probe (m), by each sensor of WALL_SENSORS (Pa)."""
        y0, y1 = y_probe - P1_HALF_SEGMENT * H, y_probe + P1_HALF_SEGMENT * H
        return {"shepard": segment_average(s, s.p, (L, y0), (L, y1), d.kernel, d.h),
                "shepard_2h": segment_average(s, s.p, (L, y0), (L, y1), d.kernel, 2.0 * d.h),
                "wall": box_mean(s, s.p, (L, y0 - 0.5 * d.dx), (L + d.dx, y1 + 0.5 * d.dx), SOLID_WALL),
                "fluid": box_mean(s, s.p, (L - rc, y0 - 0.5 * d.dx), (L, y1 + 0.5 * d.dx), FLUID),
                "force": wall_force_pressure(s, (L, y0 - 0.5 * d.dx), (L + rc + d.dx, y1 + 0.5 * d.dx), (1.0, 0.0),
                                             d.kernel, d.h, d.dx),
                "low": segment_average(s, s.p, (L, y_probe - LOW_OFFSET * H), (L, y_probe - LOW_OFFSET * H), d.kernel,
                                       d.h, n=1),
                "span": segment_average(s, s.p, (L - 0.5 * d.dx, y_probe - SPAN_LENGTH * H), (L - 0.5 * d.dx, y_probe),
                                        d.kernel, 2.0 * d.h)}

    def diagnostics(s, t):
        fluid_x = s.pos[s.ptype == FLUID, 0]
        p1, p2 = sensors(s, P1_HEIGHT * H), sensors(s, P2_HEIGHT * H)
        out = {"front_x": float(fluid_x.max()), "p_wall_P1": p1[c.wall_sensor], "p_wall_P2": p2[c.wall_sensor]}
        out.update({f"p_P1_{k}": v for k, v in p1.items()})
        out["runup"] = box_max(s, s.pos[:, 1], (L - rc, 0.0), (L, float("inf")), FLUID)
        y0, y1 = (P1_HEIGHT - P1_HALF_SEGMENT) * H - 0.5 * d.dx, (P1_HEIGHT + P1_HALF_SEGMENT) * H + 0.5 * d.dx
        out["vy_P1"] = box_mean(s, s.vel[:, 1], (L - rc, y0), (L, y1), FLUID)
        return out

    def plots(outdir, scene):
        from ..plots import dam_break_plots

        dam_break_plots(outdir, c)

    return Scene(name="dam_break", dim=2, dx=d.dx, h=d.h, kernel=d.kernel, domain=domain, state=tank.state, eos=eos,
                 terms=terms, boundary=tank.boundary, t_end=c.t_end, frame_dt=c.frame_dt, rho0=c.rho0,
                 diagnostics=diagnostics, plots=plots,
                 probes=(("P1", (L, P1_HEIGHT * H)), ("P2", (L, P2_HEIGHT * H))) if c.probe_every else (),
                 probe_every=c.probe_every, meta={"H": H, "g": c.g,
                                                          "expected_speed": math.sqrt(2.0 * c.g * H)})
