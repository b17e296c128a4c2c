"""Scenes: short declarations of geometry, materials and the physics terms each one uses.

The contract of a scene (package scenes in this folder, user scenes in any module):

- a config dataclass, its Hydra schema: fields ``name`` (default: the registered name) and
  ``t_end`` (s), the scene's parameters with SI defaults, a class attribute ``dim: ClassVar[int]``,
  a method ``spacing(self) -> float`` (the particle spacing dx in m, from the scene's resolution)
  and a static method ``validate(c)`` raising ``torchsph.config.ConfigError`` with one line;
  optionally a class attribute ``h_over_dx: ClassVar[float]``, the scene's recommended smoothing
  length h / dx, used when ``solver.h_over_dx`` is not set (``smoothing_ratio``);
- a builder ``build(c, d: Discretisation) -> Scene``, registered with ``@register(name, cfg_cls)``.

Data flow one way: config -> ``discretise`` (dx from the scene, h and kernel from ``solver.h_over_dx``
or the scene's ``h_over_dx``, and ``solver.kernel``, once) -> builder -> ``Scene`` (which carries ``h`` and ``kernel``) -> solver
-> output. Diagnostics and probes close over the scene's own ``h`` and ``kernel``.
A scene lists only the terms it needs; nothing else is computed.

Package scenes are the modules of this package (each one imported here, errors propagate); a
user's scene is a module or file named on the command line (``scene=path/to/file.py`` or
``scene=my_pkg.my_scene``, see ``resolve_scene_overrides`` and docs/scenes.md).
"""
from __future__ import annotations

import dataclasses
import hashlib
import importlib
import importlib.util
import math
import pkgutil
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional

import torch

from ..config import ConfigError
from ..domain import Domain
from ..state import FLUID, SOLID_WALL, ParticleState

SCENES: dict[str, tuple[type, Callable]] = {}  # name -> (config dataclass, builder)
SCENE_MODULES: dict[str, str] = {}  # name -> the module that registered it
DEFAULT_H_OVER_DX = 1.3  # h / dx of a scene that declares none (every package scene)


def register(name: str, cfg_cls):
    """Decorator: register ``build`` under ``name`` with its config schema ``cfg_cls``.

    Checks the contract at once (TypeError): ``cfg_cls.name`` defaults to ``name``, ``dim`` is set,
    ``spacing`` and ``validate`` exist, ``h_over_dx`` (if declared) is a positive class attribute;
    a name registered by another module is an error."""

    def deco(build):
        if getattr(cfg_cls, "name", None) != name:
            raise TypeError(f"scene {name!r}: {cfg_cls.__name__}.name must default to {name!r}")
        if getattr(cfg_cls, "dim", None) not in (1, 2, 3):
            raise TypeError(f"scene {name!r}: {cfg_cls.__name__} needs a class attribute dim: ClassVar[int] (1, 2, 3)")
        for method in ("spacing", "validate"):
            if not callable(getattr(cfg_cls, method, None)):
                raise TypeError(f"scene {name!r}: {cfg_cls.__name__} needs a method {method}() (see torchsph.scenes)")
        if dataclasses.is_dataclass(cfg_cls) and "h_over_dx" in {f.name for f in dataclasses.fields(cfg_cls)}:
            raise TypeError(f"scene {name!r}: {cfg_cls.__name__}.h_over_dx must be a class attribute "
                            f"(h_over_dx: ClassVar[float] = ...); the command line sets it as solver.h_over_dx")
        ratio = getattr(cfg_cls, "h_over_dx", None)
        if ratio is not None and not (isinstance(ratio, (int, float)) and math.isfinite(ratio) and ratio > 0):
            raise TypeError(f"scene {name!r}: {cfg_cls.__name__}.h_over_dx must be a positive number, got {ratio!r}")
        origin = build.__module__
        if name in SCENES and SCENE_MODULES[name] != origin:
            raise TypeError(f"scene {name!r} is registered twice: by {SCENE_MODULES[name]} and by {origin}")
        SCENES[name] = (cfg_cls, build)
        SCENE_MODULES[name] = origin
        return build

    return deco


@dataclass(frozen=True)
class Discretisation:
    """How a scene is sampled, derived once from its resolution and the solver config
    (``discretise``) and handed to its builder: particle spacing dx (m), smoothing length
    h = (h / dx) dx (m) with h / dx from ``smoothing_ratio``, the kernel (``torchsph.kernels``, of dimension ``dim``), and the
    time-step facts a scene's own terms may scale with: the acoustic CFL number and the integrator's
    right-hand-side evaluations per step (``stages``; a boundary hook runs once per stage)."""

    dim: int
    dx: float
    h: float
    kernel: object
    cfl: float
    stages: int

    def w(self, r: float) -> float:
        """Kernel value W(r, h) (1/m^dim) at distance r (m), e.g. W(dx) for the tensile correction."""
        return float(self.kernel.w(torch.tensor(r, dtype=torch.float64), self.h))


def scene_h_over_dx(name: str) -> float:
    """The smoothing length h / dx that scene ``name`` declares (its config class's ``h_over_dx``),
    else ``DEFAULT_H_OVER_DX`` (1.3; also for a name not registered)."""
    ratio = getattr(SCENES[name][0], "h_over_dx", None) if name in SCENES else None
    return float(ratio) if ratio is not None else DEFAULT_H_OVER_DX


def smoothing_ratio(c, solver_cfg) -> float:
    """h / dx for scene config ``c`` (a dataclass or its OmegaConf node) under ``solver_cfg``:
    ``solver.h_over_dx`` where set, else the scene's own (``scene_h_over_dx``). The composed config
    resolves ``solver.h_over_dx`` the same way (``${torchsph_h_over_dx:${scene.name}}`` in
    conf/solver/default.yaml), so a run's config, ``--help`` and checkpoint identity show the value."""
    ratio = getattr(solver_cfg, "h_over_dx", None)
    return float(ratio) if ratio is not None else scene_h_over_dx(c.name)


def discretise(c, solver_cfg) -> Discretisation:
    """The Discretisation of scene config ``c`` (its ``dim`` and ``spacing()``) under ``solver_cfg``
    (``kernel``, ``h_over_dx`` via ``smoothing_ratio``, ``cfl``, ``integrator``)."""
    from ..integrators import make_integrator
    from ..kernels import make_kernel

    dx = float(c.spacing())
    if not (dx > 0 and math.isfinite(dx)):
        raise ConfigError(f"scene {c.name!r}: its resolution gives the particle spacing dx={dx} m (must be > 0)")
    dim = type(c).dim
    h = smoothing_ratio(c, solver_cfg) * dx
    return Discretisation(dim=dim, dx=dx, h=h, kernel=make_kernel(str(solver_cfg.kernel), dim),
                          cfl=float(solver_cfg.cfl), stages=int(make_integrator(str(solver_cfg.integrator))[1]))


def make_scene(scene_cfg, solver_cfg) -> "Scene":
    """Build the registered scene of ``scene_cfg`` (a dataclass or its OmegaConf node, validated)."""
    from omegaconf import OmegaConf

    c = OmegaConf.to_object(scene_cfg) if OmegaConf.is_config(scene_cfg) else scene_cfg
    if c.name not in SCENES:
        raise ConfigError(f"unknown scene {c.name!r}; choose one of {sorted(SCENES)}")
    scene = SCENES[c.name][1](c, discretise(c, solver_cfg))
    check_reference_density(scene)
    return scene


def check_reference_density(scene: "Scene") -> None:
    """ConfigError when ``Scene.rho0`` (the reference of the density bounds, rho/rho0) is not the
    reference density of the scene's EOS (``eos.rho0``, where the EOS has one): typically a scene
    whose own ``rho0`` reaches the EOS but not ``Scene(rho0=...)``, left at 1000 kg/m^3."""
    eos_rho0 = getattr(scene.eos, "rho0", None)
    if eos_rho0 is None or math.isclose(float(eos_rho0), float(scene.rho0), rel_tol=1e-6):
        return
    default = " (its default)" if scene.rho0 == Scene.rho0 else ""
    raise ConfigError(f"scene {scene.name!r}: Scene.rho0={scene.rho0:g} kg/m^3{default} differs from its EOS's "
                      f"rho0={float(eos_rho0):g} kg/m^3; pass rho0={float(eos_rho0):g} (the EOS's) to Scene(...), "
                      f"the reference of the density bounds")


@dataclass
class Scene:
    """A built scene, ready for the solver (float64 CPU tensors, particles in original order)."""

    name: str
    dim: int
    dx: float  # particle spacing (m)
    h: float  # smoothing length (m): the solver's, and what diagnostics and probes interpolate with
    kernel: object  # the SPH kernel (torchsph.kernels) of dimension dim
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
    """Raise when a fluid particle sits closer than dx/2 to a wall particle (overlapping geometry).

    Linear time on a cell grid of side r = dx/2 over the walls' box grown by one cell: the fluid
    particles in that box are sorted by cell key, and each wall particle is compared with the fluid
    particles of its own and the 3^dim - 1 adjacent cells (start and end of each cell by
    ``searchsorted``), which hold every fluid particle within r of it. Fluid outside the box is
    farther than r from every wall. Work: one sort of the fluid keys, then
    O(N_wall 3^dim m) distances, m the largest number of fluid particles in one cell.
    """
    if walls is None or walls.shape[0] == 0 or fluid.shape[0] == 0:
        return
    r = 0.5 * dx
    dim = fluid.shape[1]
    lo = walls.min(dim=0).values - r  # wall cells are 1 .. shape - 2 on every axis
    shape = torch.floor((walls.max(dim=0).values - lo) / r).long() + 2
    stride = torch.ones(dim, dtype=torch.long)
    for d in range(dim - 2, -1, -1):
        stride[d] = stride[d + 1] * shape[d + 1]
    keys, index = [], []
    for start, chunk in zip(range(0, fluid.shape[0], 1 << 20), torch.split(fluid, 1 << 20)):
        c = torch.floor((chunk - lo) / r).long()
        inside = ((c >= 0) & (c < shape)).all(dim=1)
        keys.append((c[inside] * stride).sum(dim=1))
        index.append(torch.nonzero(inside).squeeze(1) + start)
    key_f, index = torch.cat(keys), torch.cat(index)
    if key_f.numel() == 0:
        return
    key_f, order = torch.sort(key_f)
    near = fluid[index[order]]
    occupancy = int(torch.unique_consecutive(key_f, return_counts=True)[1].max())
    cell_w = torch.floor((walls - lo) / r).long()
    for off in torch.cartesian_prod(*[torch.tensor([-1, 0, 1])] * dim).reshape(-1, dim):
        key = ((cell_w + off) * stride).sum(dim=1)
        first = torch.searchsorted(key_f, key)
        last = torch.searchsorted(key_f, key, right=True)
        for k in range(occupancy):
            j = first + k
            ok = j < last
            if not bool(ok.any()):
                break
            d = torch.linalg.vector_norm(walls[ok] - near[j[ok]], dim=1)
            if bool((d < r).any()):
                raise ValueError("fluid and wall particles overlap: the fluid block must lie inside the tank")


@dataclass(frozen=True)
class Tank:
    """Water at rest in a tank of dummy-particle walls (``water_tank``)."""

    state: ParticleState  # fluid rows first, then the wall rows
    fluid: torch.Tensor  # (N_f, dim) fluid positions (m)
    walls: torch.Tensor  # (N_w, dim) wall positions (m), tank walls then any extra solids
    layers: int  # wall layers
    gravity: tuple  # (0, ..., -g) along the last axis (m/s^2)
    boundary: object  # AdamiWalls with that gravity
    pad: float  # (layers + 2) dx: the margin (m) of a domain box around the tank


def water_tank(d: Discretisation, eos, water: tuple, tank: tuple, *, rho0: float, g: float, open_top: bool = True,
               min_layers: int = 3, solids: torch.Tensor | None = None) -> Tank:
    """The opening every tank scene shares: a block of water at rest in a tank.

    ``water`` and ``tank`` are boxes ``(lo, hi)`` (m; the last axis is up). Wall layers: enough
    for a full kernel support 2h next to a wall, at least ``min_layers`` (geometry.wall_layers);
    fluid on the cell-centred lattice of the water box, walls around the tank box (top open with
    ``open_top``) followed by ``solids`` (extra fixed wall particles, e.g. an obstacle); checked
    for overlap. Hydrostatic start: p = rho0 g (z_s - z), z_s the top of the water box, fluid
    density rho = EOS^-1(p), walls at rho0, masses rho dx^dim. Adami walls with g = (0, ..., -g)."""
    from ..geometry import lattice, tank_walls, wall_layers
    from ..walls import AdamiWalls

    layers = wall_layers(d.h, d.dx, min_layers)
    fluid = lattice(water[0], water[1], d.dx)
    walls = tank_walls(tank[0], tank[1], d.dx, layers=layers, open_top=open_top)
    if solids is not None:
        walls = torch.cat([walls, solids])
    check_no_overlap(fluid, walls, d.dx)
    p_hydro = rho0 * g * (water[1][-1] - fluid[:, -1])
    state = make_state(fluid, eos.density(p_hydro), eos, d.dx, walls, rho0=rho0)
    gravity = (0.0,) * (d.dim - 1) + (-g,)
    return Tank(state=state, fluid=fluid, walls=walls, layers=layers, gravity=gravity,
                boundary=AdamiWalls(eos=eos, gravity=gravity), pad=(layers + 2) * d.dx)


# -- discovery ---------------------------------------------------------------------------------
def _load_package_scenes() -> None:
    """Import every module of this package; each registers its scene(s). Errors propagate."""
    for mod in pkgutil.iter_modules(__path__):
        importlib.import_module(f"{__name__}.{mod.name}")


def load_scene_module(spec: str) -> list[str]:
    """Import a user's scene module and return the scene names it registered.

    ``spec`` is a path to a ``.py`` file (imported once per resolved path) or a dotted module name
    importable from ``sys.path``. ConfigError when it cannot be found, fails to import, or
    registers no scene."""
    if spec.endswith(".py"):
        path = Path(spec).expanduser().resolve()
        if not path.is_file():
            raise ConfigError(f"scene file {spec} does not exist")
        modname = f"torchsph_user_scene_{path.stem}_{hashlib.sha1(str(path).encode()).hexdigest()[:8]}"
        module = sys.modules.get(modname)
        if module is None:
            loader_spec = importlib.util.spec_from_file_location(modname, path)
            module = importlib.util.module_from_spec(loader_spec)
            sys.modules[modname] = module  # dataclasses and OmegaConf resolve annotations through it
            try:
                loader_spec.loader.exec_module(module)
            except Exception as err:
                del sys.modules[modname]
                raise ConfigError(f"importing the scene file {spec} failed: {type(err).__name__}: {err}") from err
    else:
        try:
            module = importlib.import_module(spec)
        except ModuleNotFoundError as err:
            if err.name and spec.startswith(err.name):
                raise ConfigError(f"no scene {spec!r}: neither a scene in conf/scene nor an importable module "
                                  f"(choose one of {sorted(SCENES)}, or name a .py file)") from err
            raise ConfigError(f"importing the scene module {spec} failed: {err}") from err
        except Exception as err:
            raise ConfigError(f"importing the scene module {spec} failed: {type(err).__name__}: {err}") from err
    names = [n for n, origin in SCENE_MODULES.items() if origin == module.__name__]
    if not names:
        raise ConfigError(f"{spec} registers no scene (decorate its builder with @torchsph.scenes.register)")
    return names


def _is_module_spec(choice: str) -> bool:
    return "(" not in choice and (choice.endswith(".py") or any(ch in choice for ch in "./:"))


def scene_name(choice: str) -> str:
    """The registered scene name for a command-line choice: a package scene name unchanged, or a
    user module ``SPEC`` / ``SPEC:NAME`` (``load_scene_module``; NAME picks one of several)."""
    if choice in SCENES or not _is_module_spec(choice):
        return choice
    spec, pick = choice, None
    if ":" in choice and not choice.endswith(".py"):
        spec, pick = choice.rsplit(":", 1)
    names = load_scene_module(spec)
    if pick is not None:
        if pick not in names:
            raise ConfigError(f"{spec} registers no scene {pick!r}; it registers {', '.join(names)}")
        return pick
    if len(names) > 1:
        raise ConfigError(f"{spec} registers several scenes ({', '.join(names)}): choose one with scene={spec}:NAME")
    return names[0]


def resolve_scene_overrides(overrides: list[str]) -> list[str]:
    """Command-line overrides with every user scene choice ``scene=SPEC[:NAME]`` (also inside a
    sweep's comma list) replaced by its registered name, after importing the module, so that
    Hydra composes it like a package scene (``configure.register_configs`` then stores its schema).
    Call before ``register_configs`` and composition."""
    out = []
    for o in overrides:
        key, sep, value = o.partition("=")
        if sep and key == "scene":
            o = "scene=" + ",".join(scene_name(v) for v in value.split(","))
        out.append(o)
    return out


_load_package_scenes()
