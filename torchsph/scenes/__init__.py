"""Scenes: short declarations of geometry, materials and the physics terms each one uses.

A scene module defines a config dataclass (its Hydra schema, with ``name``, ``t_end`` and its
resolution) and a builder ``build(cfg, solver_cfg) -> Scene``, registered with ``@register``.
A scene lists only the terms it needs; nothing else is computed.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Optional

import torch

from ..domain import Domain
from ..state import FLUID, SOLID_WALL, ParticleState

SCENES: dict[str, tuple[type, Callable]] = {}


def register(name: str, cfg_cls):
    """Decorator: register ``build`` under ``name`` with its config schema ``cfg_cls``."""

    def deco(build):
        SCENES[name] = (cfg_cls, build)
        return build

    return deco


@dataclass
class Scene:
    """A built scene, ready for the solver (float64 CPU tensors, particles in original order)."""

    name: str
    dim: int
    dx: float  # particle spacing (m)
    domain: Domain  # box of the cell grid (m); particles outside are flagged as lost
    state: ParticleState
    eos: object
    terms: tuple
    t_end: float  # s
    frame_dt: float  # s
    boundary: Optional[object] = None  # e.g. AdamiWalls
    nu: float = 0.0  # kinematic viscosity (m^2/s) for the viscous time-step limit
    rho0: float = 1000.0  # reference density (kg/m^3) for the density bounds
    diagnostics: Optional[Callable] = None  # (state, t) -> dict of extra CSV columns
    plots: Optional[Callable] = None  # (outdir: Path, scene) -> None, after the run
    probes: tuple = ()  # ((name, point), ...): Shepard-interpolated pressure (Pa) written to probes.csv
    probe_every: int = 0  # steps between probe samples (0: at output frames only)
    meta: dict = field(default_factory=dict)  # extra attributes for the output files


def make_state(fluid_pos: torch.Tensor, fluid_rho: torch.Tensor, eos, dx: float, wall_pos: torch.Tensor | None = None,
               rho0: float | None = None, fluid_vel: torch.Tensor | None = None, energy: torch.Tensor | None = None) -> ParticleState:
    """Assemble fluid (+ wall) particles: masses rho dx^dim (walls rho0 dx^dim), zero velocity unless given."""
    dim = fluid_pos.shape[1]
    if fluid_pos.shape[0] == 0:
        raise ValueError("the scene geometry yields no fluid particles")
    vol = dx**dim
    parts_pos = [fluid_pos]
    parts_rho = [fluid_rho]
    ptype = [torch.full((fluid_pos.shape[0],), FLUID, dtype=torch.int8)]
    if wall_pos is not None and wall_pos.shape[0]:
        parts_pos.append(wall_pos)
        parts_rho.append(torch.full((wall_pos.shape[0],), rho0 if rho0 is not None else float(fluid_rho.mean()),
                                    dtype=fluid_rho.dtype))
        ptype.append(torch.full((wall_pos.shape[0],), SOLID_WALL, dtype=torch.int8))
    pos = torch.cat(parts_pos)
    rho = torch.cat(parts_rho)
    n = pos.shape[0]
    vel = torch.zeros_like(pos)
    if fluid_vel is not None:
        vel[: fluid_pos.shape[0]] = fluid_vel
    e = None
    if energy is not None:
        e = torch.zeros(n, dtype=pos.dtype)
        e[: fluid_pos.shape[0]] = energy
    p = eos.pressure(rho, e)
    return ParticleState(pos=pos, vel=vel, rho=rho, p=p, cs=eos.sound_speed(rho, e), m=rho * vol,
                         ptype=torch.cat(ptype), pid=torch.arange(n), e=e)


def check_no_overlap(fluid: torch.Tensor, walls: torch.Tensor, dx: float) -> None:
    """Raise when a fluid particle sits closer than dx/2 to a wall particle (overlapping geometry)."""
    if walls is None or walls.shape[0] == 0:
        return
    for chunk in torch.split(fluid, 4096):
        d = torch.cdist(chunk, walls).min(dim=1).values
        if bool((d < 0.5 * dx).any()):
            raise ValueError("fluid and wall particles overlap: the fluid block must lie inside the tank")


def _load_all():
    from . import dam_break  # noqa: F401

    for mod in ("pressure_wave", "taylor_green", "poiseuille", "hydrostatic", "shock_tube", "dam_break_3d"):
        try:
            __import__(f"{__name__}.{mod}")
        except ModuleNotFoundError as err:  # a scene module not written yet
            if err.name != f"{__name__}.{mod}":
                raise


_load_all()
