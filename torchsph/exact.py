"""Exact and analytic reference solutions for validation (pure numpy/scipy, SI units).

Every function is vectorised: array arguments broadcast against each other.

  gaussian_pulse_2d                    2D linear acoustics, Gaussian pressure pulse in free space
  gaussian_pulse_centre                its value at the centre in closed form (Dawson's integral)
  gaussian_pulse_free_space            the free-space pulse at points (x, y) about a centre
  gaussian_pulse_square_free_surface   the same pulse in an L x L square with p = 0 on all sides
  sod_shock_tube                       exact Riemann solution of the 1D Euler equations (Toro)
  poiseuille_startup, couette_startup  start-up of plane channel flows (Morris, Fox & Zhu 1997)
  taylor_green_2d                      decaying Taylor-Green vortex (periodic, incompressible)
  hydrostatic_pressure                 p = rho0 g (H - y)
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "gaussian_pulse_2d",
    "gaussian_pulse_centre",
    "gaussian_pulse_free_space",
    "gaussian_pulse_square_free_surface",
    "RiemannSolution",
    "sod_shock_tube",
    "poiseuille_startup",
    "couette_startup",
    "taylor_green_2d",
    "taylor_green_decay_rate",
    "hydrostatic_pressure",
]


# ----------------------------------------------------------------------------------------------
# 2D Gaussian acoustic pulse
# ----------------------------------------------------------------------------------------------

_GL_X, _GL_W = np.polynomial.legendre.leggauss(16)  # 16-node Gauss-Legendre rule on [-1, 1]
_K_MAX_SIGMA = 10.0  # truncate k at 10/sigma: exp(-k^2 sigma^2 / 2) = exp(-50) ~ 2e-22 there
_PHASE_PER_PANEL = 6.0  # radians of the integrand's total phase k (r + c t) per 16-node panel
_GRID_PER_SIGMA = 20  # tabulation spacing sigma/20 (cubic spline error ~2e-8 A)
_CHUNK = 2_000_000  # matrix entries per block in the quadrature


def _k_nodes(sigma: float, span: float) -> tuple[np.ndarray, np.ndarray]:
    """Composite Gauss-Legendre nodes/weights on [0, 10/sigma], fine enough for phase k*span."""
    k_max = _K_MAX_SIGMA / sigma
    n_panels = max(8, int(np.ceil(k_max * span / _PHASE_PER_PANEL)))
    edges = np.linspace(0.0, k_max, n_panels + 1)
    half = 0.5 * np.diff(edges)
    mid = 0.5 * (edges[1:] + edges[:-1])
    k = (mid[:, None] + half[:, None] * _GL_X[None, :]).ravel()
    w = (half[:, None] * _GL_W[None, :]).ravel()
    return k, w


def _pulse_quadrature(r: np.ndarray, t: np.ndarray, amplitude: float, sigma: float, c: float) -> np.ndarray:
    """Direct Hankel-integral quadrature at each (r, t) pair (1D arrays of equal length).

    Points are sorted by phase span r + c t and processed in blocks, each with its own nodes."""
    from scipy.special import j0  # scipy on first use: the package imports without it
    out = np.empty(r.shape)
    span = r + c * t
    order = np.argsort(span, kind="stable")
    s = 0
    last = lambda n: float(span[order[min(r.size, s + n) - 1]])  # noqa: E731  (largest span in block)
    while s < r.size:
        step = max(256, _CHUNK // _k_nodes(sigma, last(256))[0].size)  # block size guess
        k, w = _k_nodes(sigma, last(step))  # nodes for the block's largest span
        step = max(256, min(step, _CHUNK // k.size))  # shrinking the block keeps the nodes adequate
        idx = order[s : s + step]
        gw = amplitude * sigma**2 * w * k * np.exp(-0.5 * (k * sigma) ** 2)
        out[idx] = (np.cos(c * t[idx, None] * k) * j0(r[idx, None] * k)) @ gw
        s += step
    return out


def gaussian_pulse_2d(r, t, amplitude: float, sigma: float, c: float) -> np.ndarray:
    """Pressure [Pa] of a Gaussian pulse in 2D free-space linear acoustics.

    Solves p_tt = c^2 (p_rr + p_r / r) with p(r, 0) = A exp(-r^2 / (2 sigma^2)), p_t(r, 0) = 0.
    The zeroth-order Hankel transform of the initial data is A sigma^2 exp(-k^2 sigma^2 / 2), and
    each mode oscillates as cos(c k t), hence

        p(r, t) = A sigma^2 int_0^inf exp(-k^2 sigma^2 / 2) cos(c k t) J0(k r) k dk

    (e.g. Sneddon, "Fourier Transforms", 1951, ch. 2; Morse & Ingard, "Theoretical Acoustics",
    1968). The integral is truncated at k = 10/sigma (neglected part < 1e-20 A) and evaluated by
    composite 16-node Gauss-Legendre quadrature with panels fine enough for the oscillation
    of cos(c k t) J0(k r) (at most 6 rad of phase per panel; error ~1e-15 A). When many points share
    one time, the radial profile is tabulated on a grid of spacing sigma/20 and interpolated by a
    cubic spline (error ~1e-8 A); likewise in t when many times share one radius (a probe).

    Args:
        r: distance from the pulse centre [m] (array, >= 0).
        t: time [s] (array broadcast against r; p is even in t).
        amplitude: A, peak initial pressure [Pa].
        sigma: Gaussian width [m].
        c: sound speed [m/s].
    """
    from scipy.interpolate import CubicSpline
    r, t = np.broadcast_arrays(np.abs(np.asarray(r, float)), np.abs(np.asarray(t, float)))
    shape = r.shape
    r, t = r.ravel(), t.ravel()
    if r.size == 0:
        return np.empty(shape)
    h = sigma / _GRID_PER_SIGMA  # tabulation step in r (and h / c in t)
    times, t_inv = np.unique(t, return_inverse=True)
    radii, r_inv = np.unique(r, return_inverse=True)
    cost_t = times.size * (r.max() / h + 8)  # tabulate p(., t_i) for each distinct time
    cost_r = radii.size * (c * t.max() / h + 8)  # tabulate p(r_j, .) for each distinct radius
    if min(cost_t, cost_r) * 2 >= r.size:  # tabulating would not save much: direct quadrature
        return _pulse_quadrature(r, t, amplitude, sigma, c).reshape(shape)
    out = np.empty(r.shape)
    by_time = cost_t <= cost_r
    fixed, inv, var = (times, t_inv, r) if by_time else (radii, r_inv, c * t)
    order = np.argsort(inv, kind="stable")
    for f, sel in zip(fixed, np.split(order, np.cumsum(np.bincount(inv, minlength=fixed.size))[:-1])):
        top = max(float(var[sel].max()), h)
        grid = np.linspace(0.0, top, int(np.ceil(top / h)) + 8)  # grid in r, or in c t
        fx = np.full(grid.shape, f)
        prof = _pulse_quadrature(grid, fx, amplitude, sigma, c) if by_time else _pulse_quadrature(fx, grid / c, amplitude, sigma, c)
        # p is even in r and in t: zero slope at 0
        out[sel] = CubicSpline(grid, prof, bc_type=((1, 0.0), "not-a-knot"))(var[sel])
    return out.reshape(shape)


def gaussian_pulse_centre(t, amplitude: float, sigma: float, c: float) -> np.ndarray:
    """Pressure [Pa] at the centre r = 0 of the free-space Gaussian pulse (gaussian_pulse_2d), in
    closed form. With a = sigma^2 / 2, b = c t,
        int_0^inf k exp(-a k^2) cos(b k) dk = 1/(2a) - b/(2 a^(3/2)) D(b / (2 sqrt(a))),
    D Dawson's integral (Abramowitz & Stegun 7.4.6 differentiated in b), hence, tau = c t / sigma,

        p(0, t) = A (1 - sqrt(2) tau D(tau / sqrt(2))),

    = A (1 - tau^2 + ...) at small t (p_tt = c^2 lap p = -2 c^2 A / sigma^2 at r = 0) and
    -A sigma^2 / (c t)^2 (1 + O(tau^-2)) at large t: the 2D wake behind the pulse.

    Args: t [s] (array), amplitude A [Pa], sigma [m], c [m/s]."""
    from scipy.special import dawsn
    tau = np.abs(np.asarray(t, float)) * c / sigma
    return amplitude * (1.0 - np.sqrt(2.0) * tau * dawsn(tau / np.sqrt(2.0)))


def gaussian_pulse_free_space(x, y, t, amplitude: float, sigma: float, c: float, centre=(0.0, 0.0)) -> np.ndarray:
    """Pressure [Pa] of the Gaussian pulse centred at ``centre`` [m] in an unbounded 2D medium:
    gaussian_pulse_2d at r = |(x, y) - centre|. In the L x L square of
    gaussian_pulse_square_free_surface it is the whole solution until the nearest image's wave
    arrives, i.e. for c t < min over images (m, n) != (0, 0) of |(x, y) - (m L, n L)| minus a few
    sigma (the images' fields are then below exp(-cutoff^2/2) A).

    Args: x, y [m] (arrays, broadcast with t [s]); amplitude A [Pa]; sigma [m]; c [m/s]; centre [m]."""
    x, y, t = np.broadcast_arrays(*(np.asarray(a, float) for a in (x, y, t)))
    return gaussian_pulse_2d(np.hypot(x - centre[0], y - centre[1]), t, amplitude, sigma, c)


def gaussian_pulse_square_free_surface(
    x, y, t, amplitude: float, sigma: float, c: float, L: float, cutoff_sigmas: float = 8.0
) -> np.ndarray:
    """Pressure [Pa] of the Gaussian pulse centred in an L x L square with p = 0 on all 4 sides.

    Method of images: every free-surface (pressure-release, p = 0) wall reflects with a change of
    sign, so the images of the source lie at (m L, n L) relative to the centre with sign
    (-1)^(m + n), and

        p(x, y, t) = sum_{m,n} (-1)^(m+n) p_free(sqrt((x - m L)^2 + (y - n L)^2), t)

    with p_free = gaussian_pulse_2d (e.g. Morse & Ingard 1968, sec. 7.4). Images whose distance d
    from the point satisfies d - c t >= cutoff_sigmas * sigma are dropped (their field there is
    ~exp(-cutoff_sigmas^2 / 2) A, i.e. 1e-14 A for the default 8); the choice is made per point and
    depends only on d, so mirror pairs are kept or dropped together and p = 0 holds on the walls
    to round-off.

    Args:
        x, y: position relative to the square's centre [m] (arrays, broadcast).
        t: time [s] (array, broadcast).
        amplitude, sigma, c: as in gaussian_pulse_2d [Pa, m, m/s].
        L: side of the square [m].
        cutoff_sigmas: image truncation, in units of sigma beyond the wave front.
    """
    x, y, t = np.broadcast_arrays(*(np.asarray(a, float) for a in (x, y, t)))
    shape = x.shape
    x, y, t = x.ravel(), y.ravel(), np.abs(t.ravel())
    reach = float(np.max(c * t)) + cutoff_sigmas * sigma if t.size else 0.0
    m_max = int(np.ceil((reach + float(np.max(np.abs(x), initial=0.0))) / L)) + 1
    n_max = int(np.ceil((reach + float(np.max(np.abs(y), initial=0.0))) / L)) + 1
    pts, dists, signs = [], [], []
    for m in range(-m_max, m_max + 1):
        for n in range(-n_max, n_max + 1):
            d = np.hypot(x - m * L, y - n * L)
            keep = np.nonzero(d - c * t < cutoff_sigmas * sigma)[0]
            if keep.size:
                pts.append(keep)
                dists.append(d[keep])
                signs.append(np.full(keep.size, -1.0 if (m + n) % 2 else 1.0))
    if not pts:
        return np.zeros(shape)
    idx = np.concatenate(pts)
    vals = np.concatenate(signs) * gaussian_pulse_2d(np.concatenate(dists), t[idx], amplitude, sigma, c)
    return np.bincount(idx, weights=vals, minlength=x.size).reshape(shape)


# ----------------------------------------------------------------------------------------------
# Exact Riemann solver (Toro 2009, "Riemann Solvers and Numerical Methods for Fluid Dynamics",
# 3rd ed., ch. 4), ideal gas
# ----------------------------------------------------------------------------------------------


@dataclass
class RiemannSolution:
    """Exact Riemann solution sampled at x: density [kg/m^3], velocity [m/s], pressure [Pa],
    specific internal energy e = p / ((gamma - 1) rho) [J/kg]; star-region values; and wave
    positions [m] and speeds [m/s] keyed 'left_head', 'left_tail' (left rarefaction) or
    'left_shock', 'contact', 'right_tail', 'right_head' (right rarefaction) or 'right_shock'."""

    rho: np.ndarray
    u: np.ndarray
    p: np.ndarray
    e: np.ndarray
    p_star: float
    u_star: float
    rho_star_left: float
    rho_star_right: float
    speeds: dict = field(default_factory=dict)
    positions: dict = field(default_factory=dict)


def _f_side(p, rho_k, p_k, a_k, gamma):
    """Toro eq. (4.6)-(4.7): velocity jump f_K(p) across the K wave and its derivative."""
    if p > p_k:  # shock
        A = 2.0 / ((gamma + 1.0) * rho_k)
        B = (gamma - 1.0) / (gamma + 1.0) * p_k
        q = np.sqrt(A / (p + B))
        return (p - p_k) * q, q * (1.0 - 0.5 * (p - p_k) / (p + B))
    pr = p / p_k  # rarefaction
    f = 2.0 * a_k / (gamma - 1.0) * (pr ** ((gamma - 1.0) / (2.0 * gamma)) - 1.0)
    return f, pr ** (-(gamma + 1.0) / (2.0 * gamma)) / (rho_k * a_k)


def sod_shock_tube(
    x,
    t: float,
    x0: float = 0.5,
    left: tuple[float, float, float] = (1.0, 0.0, 1.0),
    right: tuple[float, float, float] = (0.125, 0.0, 0.1),
    gamma: float = 1.4,
) -> RiemannSolution:
    """Exact solution of the 1D Euler Riemann problem (defaults: Sod 1978 shock tube).

    Toro's exact solver (Toro 2009, ch. 4): p* is the root of
    f(p) = f_L(p) + f_R(p) + u_R - u_L = 0, with f_K the shock (Rankine-Hugoniot) or rarefaction
    (isentropic) branch, found by Newton iteration from the two-rarefaction guess (eq. 4.46);
    u* = (u_L + u_R + f_R(p*) - f_L(p*)) / 2; the similarity solution is then sampled at
    S = (x - x0) / t (Toro sec. 4.5). For Sod: p* = 0.30313, u* = 0.92745, rho*_L = 0.42632,
    rho*_R = 0.26557, shock speed 1.75216. Vacuum generation is not handled.

    Args:
        x: positions [m] (array).
        t: time [s] (scalar, >= 0; t = 0 returns the initial data).
        x0: initial discontinuity position [m].
        left, right: (rho [kg/m^3], u [m/s], p [Pa]) on either side.
        gamma: ratio of specific heats.
    """
    x = np.asarray(x, float)
    rl, ul, pl = map(float, left)
    rr, ur, pr = map(float, right)
    g = gamma
    al, ar = np.sqrt(g * pl / rl), np.sqrt(g * pr / rr)
    if 2.0 * (al + ar) / (g - 1.0) <= ur - ul:
        raise ValueError("initial data generate vacuum; not handled")

    # Newton iteration for p* (two-rarefaction initial guess, Toro eq. 4.46)
    z = (g - 1.0) / (2.0 * g)
    p = ((al + ar - 0.5 * (g - 1.0) * (ur - ul)) / (al / pl**z + ar / pr**z)) ** (1.0 / z)
    for _ in range(100):
        fl, dl = _f_side(p, rl, pl, al, g)
        fr, dr = _f_side(p, rr, pr, ar, g)
        p_new = max(p - (fl + fr + ur - ul) / (dl + dr), 1e-12 * min(pl, pr))
        converged = 2.0 * abs(p_new - p) / (p_new + p) < 1e-14
        p = p_new
        if converged:
            break
    fl, _ = _f_side(p, rl, pl, al, g)
    fr, _ = _f_side(p, rr, pr, ar, g)
    u_star = 0.5 * (ul + ur + fr - fl)
    gm = (g - 1.0) / (g + 1.0)

    speeds = {}
    if p > pl:  # left shock
        rsl = rl * (p / pl + gm) / (gm * p / pl + 1.0)
        speeds["left_shock"] = ul - al * np.sqrt((g + 1.0) / (2.0 * g) * p / pl + (g - 1.0) / (2.0 * g))
    else:  # left rarefaction
        rsl = rl * (p / pl) ** (1.0 / g)
        speeds["left_head"] = ul - al
        speeds["left_tail"] = u_star - al * (p / pl) ** z
    speeds["contact"] = u_star
    if p > pr:  # right shock
        rsr = rr * (p / pr + gm) / (gm * p / pr + 1.0)
        speeds["right_shock"] = ur + ar * np.sqrt((g + 1.0) / (2.0 * g) * p / pr + (g - 1.0) / (2.0 * g))
    else:  # right rarefaction
        rsr = rr * (p / pr) ** (1.0 / g)
        speeds["right_tail"] = u_star + ar * (p / pr) ** z
        speeds["right_head"] = ur + ar
    speeds = {k: float(v) for k, v in speeds.items()}
    positions = {k: x0 + v * t for k, v in speeds.items()}

    if t <= 0.0:
        rho = np.where(x < x0, rl, rr)
        u = np.where(x < x0, ul, ur)
        pp = np.where(x < x0, pl, pr)
    else:
        s = (x - x0) / t
        rho, u, pp = np.empty(x.shape), np.empty(x.shape), np.empty(x.shape)
        # start from the star states, then overwrite the outer regions
        lft = s < u_star
        rho[:], u[:], pp[:] = np.where(lft, rsl, rsr), u_star, p
        if "left_shock" in speeds:
            m = s < speeds["left_shock"]
            rho[m], u[m], pp[m] = rl, ul, pl
        else:
            m = s < speeds["left_head"]
            rho[m], u[m], pp[m] = rl, ul, pl
            fan = (s >= speeds["left_head"]) & (s < speeds["left_tail"])  # Toro eq. (4.56)
            w = 2.0 / (g + 1.0) + (g - 1.0) / ((g + 1.0) * al) * (ul - s[fan])
            rho[fan], u[fan], pp[fan] = rl * w ** (2.0 / (g - 1.0)), 2.0 / (g + 1.0) * (al + 0.5 * (g - 1.0) * ul + s[fan]), pl * w ** (2.0 * g / (g - 1.0))
        if "right_shock" in speeds:
            m = s >= speeds["right_shock"]
            rho[m], u[m], pp[m] = rr, ur, pr
        else:
            m = s >= speeds["right_head"]
            rho[m], u[m], pp[m] = rr, ur, pr
            fan = (s >= speeds["right_tail"]) & (s < speeds["right_head"])  # Toro eq. (4.63)
            w = 2.0 / (g + 1.0) - (g - 1.0) / ((g + 1.0) * ar) * (ur - s[fan])
            rho[fan], u[fan], pp[fan] = rr * w ** (2.0 / (g - 1.0)), 2.0 / (g + 1.0) * (-ar + 0.5 * (g - 1.0) * ur + s[fan]), pr * w ** (2.0 * g / (g - 1.0))
    e = pp / ((g - 1.0) * rho)
    return RiemannSolution(rho, u, pp, e, float(p), float(u_star), float(rsl), float(rsr), speeds, positions)


# ----------------------------------------------------------------------------------------------
# Start-up channel flows (Morris, Fox & Zhu 1997, J. Comput. Phys. 136:214-226, eqs. 21-22)
# ----------------------------------------------------------------------------------------------


def poiseuille_startup(y, t, d: float, nu: float, F: float, n_terms: int = 200) -> np.ndarray:
    """Velocity [m/s] of plane Poiseuille flow started from rest by a body force F [m/s^2].

    Plates at y = 0 and y = d [m] (no slip), kinematic viscosity nu [m^2/s], u(y, 0) = 0
    (Morris, Fox & Zhu 1997, eq. 21, written so that u > 0 for F > 0):

        u(y, t) = F y (d - y) / (2 nu)
                  - sum_{n>=0} 4 F d^2 / (nu pi^3 (2n+1)^3) sin((2n+1) pi y / d)
                                   exp(-(2n+1)^2 pi^2 nu t / d^2)

    -> F y (d - y) / (2 nu) as t -> inf (u_max = F d^2 / (8 nu)). The series terms fall off as
    (2n+1)^-3, so n_terms = 200 gives ~1e-7 u_max even at t = 0.
    """
    y, t = np.broadcast_arrays(np.asarray(y, float), np.asarray(t, float))
    u = F / (2.0 * nu) * y * (d - y)
    for n in range(n_terms):
        k = 2 * n + 1
        u = u - 4.0 * F * d**2 / (nu * np.pi**3 * k**3) * np.sin(k * np.pi * y / d) * np.exp(-(k * np.pi / d) ** 2 * nu * t)
    return u


def couette_startup(y, t, d: float, nu: float, U0: float, n_terms: int = 200) -> np.ndarray:
    """Velocity [m/s] of plane Couette flow started impulsively: upper plate (y = d [m]) moves at
    U0 [m/s] from t = 0, lower plate (y = 0) at rest, fluid at rest at t = 0, viscosity nu [m^2/s]
    (Morris, Fox & Zhu 1997, eq. 22):

        u(y, t) = U0 y / d + sum_{n>=1} 2 U0 (-1)^n / (n pi) sin(n pi y / d) exp(-n^2 pi^2 nu t / d^2)

    The series converges like 1/n only at t = 0 (Gibbs); for t > 0 the exponential makes
    n_terms = 200 ample as soon as nu t / d^2 > 1e-3.
    """
    y, t = np.broadcast_arrays(np.asarray(y, float), np.asarray(t, float))
    u = U0 * y / d
    for n in range(1, n_terms + 1):
        u = u + 2.0 * U0 * (-1) ** n / (n * np.pi) * np.sin(n * np.pi * y / d) * np.exp(-(n * np.pi / d) ** 2 * nu * t)
    return u


# ----------------------------------------------------------------------------------------------
# Taylor-Green vortex, hydrostatics
# ----------------------------------------------------------------------------------------------


def taylor_green_decay_rate(L: float, nu: float) -> float:
    """Decay rate [1/s] of the Taylor-Green velocity amplitude: 8 pi^2 nu / L^2 (see taylor_green_2d)."""
    return 8.0 * np.pi**2 * nu / L**2


def taylor_green_2d(x, y, t, L: float, U: float, nu: float, rho: float = 1.0):
    """Decaying 2D Taylor-Green vortex on the periodic square [0, L)^2: exact solution of the
    incompressible Navier-Stokes equations (Taylor & Green 1937; e.g. Adami, Hu & Adams 2013,
    J. Comput. Phys. 241:292, sec. 4.2). With b = 8 pi^2 nu / L^2,

        u = -U cos(2 pi x / L) sin(2 pi y / L) exp(-b t)
        v =  U sin(2 pi x / L) cos(2 pi y / L) exp(-b t)
        p = -rho U^2 / 4 (cos(4 pi x / L) + cos(4 pi y / L)) exp(-2 b t)

    Args: x, y [m], t [s] (arrays, broadcast), L [m], U [m/s], nu [m^2/s], rho [kg/m^3].
    Returns (u [m/s], v [m/s], p [Pa]); p is relative to the mean pressure.
    """
    x, y, t = np.broadcast_arrays(*(np.asarray(a, float) for a in (x, y, t)))
    k = 2.0 * np.pi / L
    f = np.exp(-taylor_green_decay_rate(L, nu) * t)
    u = -U * np.cos(k * x) * np.sin(k * y) * f
    v = U * np.sin(k * x) * np.cos(k * y) * f
    p = -0.25 * rho * U**2 * (np.cos(2 * k * x) + np.cos(2 * k * y)) * f**2
    return u, v, p


def hydrostatic_pressure(y, H: float, rho0: float, g: float) -> np.ndarray:
    """Hydrostatic pressure [Pa] p = rho0 g (H - y) below a free surface at height H [m]
    (y [m] upward, rho0 [kg/m^3], g [m/s^2] > 0); negative above the surface (not clipped)."""
    return rho0 * g * (H - np.asarray(y, float))
