"""Sod shock tube in 1D (compressible verification: IdealGas EOS, energy equation, shocks).

Left state (rho, u, p) = (1, 0, 1) on x < 0.5 m, right (0.125, 0, 0.1), gamma = 1.4, t_end =
0.2 s, exact solution ``exact.sod_shock_tube``. Particles of equal mass: spacing dx_L on the left
and dx_R = 8 dx_L on the right (density ratio). The smoothing length is uniform (the solver has one
h): h = h_over_dx * dx_R, so the coarse side has the usual neighbour count and the dense side 8x
more. The tube is [0, 1] m; beyond each end, frozen particles (ptype SOLID_WALL, never advanced)
continue the initial state over 3 h, so the end waves do not reach the solution by t = 0.2 s.
Terms: Continuity, PressureGradient, ArtificialViscosity (Monaghan alpha = 1, beta = 2),
InternalEnergy (with the same AV heating), ArtificialConductivity (Price 2008, alpha_u = 1).
``resolution`` = particles per metre on the left (dense) side.

Diagnostics (at each frame): positions (m) of the rarefaction head, the contact and the shock
measured from the SPH profile (``x_head``, ``x_contact``, ``x_shock``), their errors in units of h
against the exact ones (``err_head_h`` ...), and ``osc`` = the largest overshoot of the density
and velocity profiles beyond the exact range of values in the plateaus, relative to the jump.

Run config: the density leaves the default bounds 0.5..2 rho0, so this scene's config selects
``run: shock_tube`` (density_bounds 0.05..20).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..config import ConfigError
from ..domain import Domain
from ..eos import IdealGas
from ..exact import sod_shock_tube
from ..state import FLUID, SOLID_WALL, ParticleState
from ..terms import ArtificialConductivity, ArtificialViscosity, Continuity, InternalEnergy, PressureGradient
from . import Scene, register


@dataclass
class ShockTubeConfig:
    name: str = "shock_tube"
    resolution: int = 800  # particles per metre on the left side
    t_end: float = 0.2  # s
    x0: float = 0.5  # m
    rho_l: float = 1.0
    p_l: float = 1.0
    rho_r: float = 0.125
    p_r: float = 0.1
    gamma: float = 1.4
    alpha: float = 1.0
    beta: float = 2.0
    alpha_u: float = 1.0  # artificial conductivity (0: off)
    frame_dt: float = 0.02  # s

    @staticmethod
    def validate(c) -> None:
        if not isinstance(c.resolution, int) or c.resolution < 50:
            raise ConfigError(f"scene.resolution must be an integer >= 50, got {c.resolution}")
        if c.resolution > 10**6:
            raise ConfigError(f"scene.resolution={c.resolution} is absurdly fine")
        for k in ("rho_l", "p_l", "rho_r", "p_r", "frame_dt"):
            if not getattr(c, k) > 0:
                raise ConfigError(f"scene.{k} must be positive, got {getattr(c, k)}")
        if not c.gamma > 1:
            raise ConfigError(f"scene.gamma must be > 1, got {c.gamma}")
        if not 0 < c.x0 < 1:
            raise ConfigError("scene.x0 must lie inside the tube (0, 1) m")
        if min(c.alpha, c.beta, c.alpha_u) < 0:
            raise ConfigError("scene.alpha, beta, alpha_u must be >= 0")


def _wave_positions(x: np.ndarray, rho: np.ndarray, u: np.ndarray, p: np.ndarray, ex) -> dict:
    """Rarefaction head: first x where p drops below p_L - 5 % of (p_L - p*); shock: last x where
    u exceeds half u*; contact: where rho crosses (rho*_L + rho*_R)/2 between the two."""
    pl = p[0]
    head = x[np.argmax(p < pl - 0.05 * (pl - ex.p_star))]
    shock_idx = np.nonzero(u > 0.5 * ex.u_star)[0]
    shock = x[shock_idx[-1]] if len(shock_idx) else np.nan
    rmid = 0.5 * (ex.rho_star_left + ex.rho_star_right)
    sel = (x > head) & (x < shock) & (rho < rmid)
    contact = x[np.nonzero(sel)[0][0]] if sel.any() else np.nan
    return {"head": float(head), "contact": float(contact), "shock": float(shock)}


@register("shock_tube", ShockTubeConfig)
def build(c: ShockTubeConfig, solver) -> Scene:
    dxl = 1.0 / c.resolution
    dxr = dxl * c.rho_l / c.rho_r
    h = solver.h_over_dx * dxr
    ext = 3.0 * h  # frozen continuation beyond each end
    xl = np.arange(c.x0 - 0.5 * dxl, -ext, -dxl)[::-1]
    xr = np.arange(c.x0 + 0.5 * dxr, 1.0 + ext, dxr)
    x = np.concatenate([xl, xr])
    left = x < c.x0
    n = len(x)
    rho = np.where(left, c.rho_l, c.rho_r)
    p = np.where(left, c.p_l, c.p_r)
    e = p / ((c.gamma - 1.0) * rho)
    frozen = (x < 0.0) | (x > 1.0)
    eos = IdealGas(gamma=c.gamma)
    t = lambda a: torch.tensor(a, dtype=torch.float64)  # noqa: E731
    rho_t, e_t = t(rho), t(e)
    state = ParticleState(pos=t(x)[:, None], vel=torch.zeros(n, 1, dtype=torch.float64), rho=rho_t,
                          p=eos.pressure(rho_t, e_t), cs=eos.sound_speed(rho_t, e_t),
                          m=torch.full((n,), c.rho_l * dxl, dtype=torch.float64),
                          ptype=torch.tensor(np.where(frozen, SOLID_WALL, FLUID), dtype=torch.int8),
                          pid=torch.arange(n), e=e_t)
    terms = [Continuity(), PressureGradient(), ArtificialViscosity(alpha=c.alpha, beta=c.beta),
             InternalEnergy(alpha=c.alpha, beta=c.beta)]
    if c.alpha_u > 0:
        terms.append(ArtificialConductivity(alpha_u=c.alpha_u))
    domain = Domain((-ext - 4 * h,), (1.0 + ext + 4 * h,))
    left_s = (c.rho_l, 0.0, c.p_l)
    right_s = (c.rho_r, 0.0, c.p_r)

    def diagnostics(s, tt, kernel, hh):
        fl = (s.ptype == FLUID).cpu().numpy()
        xs = s.pos[:, 0].double().cpu().numpy()[fl]
        order = np.argsort(xs)
        xs = xs[order]
        r = s.rho.double().cpu().numpy()[fl][order]
        u = s.vel[:, 0].double().cpu().numpy()[fl][order]
        pp = s.p.double().cpu().numpy()[fl][order]
        ex = sod_shock_tube(xs, max(tt, 1e-12), c.x0, left_s, right_s, c.gamma)
        out = {}
        if tt <= 0:
            for k in ("x_head", "x_contact", "x_shock", "err_head_h", "err_contact_h", "err_shock_h", "osc", "rho_l1"):
                out[k] = 0.0
            return out
        got = _wave_positions(xs, r, u, pp, ex)
        exact = {"head": ex.positions["left_head"], "contact": ex.positions["contact"],
                 "shock": ex.positions["right_shock"]}
        for k in ("head", "contact", "shock"):
            out[f"x_{k}"] = got[k]
        for k in ("head", "contact", "shock"):
            out[f"err_{k}_h"] = abs(got[k] - exact[k]) / hh
        # overshoots beyond the exact plateau values, away (2h) from the wave fronts
        far = np.ones_like(xs, dtype=bool)
        for k in ("head", "contact", "shock"):
            far &= np.abs(xs - exact[k]) > 3 * hh
        far &= np.abs(xs - ex.positions["left_tail"]) > 3 * hh
        osc = 0.0
        for a, b, jump in ((u, ex.u, ex.u_star), (r, ex.rho, c.rho_l - c.rho_r), (pp, ex.p, c.p_l - c.p_r)):
            osc = max(osc, float(np.abs(a - b)[far].max() / jump))
        out["osc"] = osc
        out["rho_l1"] = float(np.abs(r - ex.rho)[(xs > 0.1) & (xs < 0.95)].mean())
        return out

    return Scene(name="shock_tube", dim=1, dx=dxr, domain=domain, state=state, eos=eos, terms=tuple(terms),
                 t_end=c.t_end, frame_dt=c.frame_dt, rho0=(c.rho_l * c.rho_r) ** 0.5, diagnostics=diagnostics,
                 meta={"resolution": c.resolution, "dx_left": dxl, "dx_right": dxr})
