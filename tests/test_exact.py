"""Tests of torchsph.exact: analytic reference solutions, checked against independent solutions."""

from pathlib import Path

import numpy as np
import pytest

from torchsph import exact

A, SIGMA, C = 1.0e5, 4.0e-3, 1450.0  # pulse amplitude [Pa], width [m], sound speed [m/s]
L_BOX = 0.1  # side of the free-surface square [m]
CSV = Path(__file__).parent / "data" / "analytic_startup_poiseuille_couette_morris1997.csv"


# ---------------------------------------------------------------------------- Gaussian pulse


@pytest.mark.parametrize("n", [50, 100_000])  # direct quadrature / tabulated + spline
def test_pulse_initial_condition(n):
    r = np.linspace(0.0, 0.2, n)
    p = exact.gaussian_pulse_2d(r, 0.0, A, SIGMA, C)
    np.testing.assert_allclose(p, A * np.exp(-(r**2) / (2 * SIGMA**2)), rtol=0, atol=1e-6 * A)


def _radial_wave_fd(p0, dr, c, dt, steps_out):
    """Leapfrog (2nd order in r and t) for p_tt = c^2 (p_rr + p_r / r) on r_i = i dr, zero initial
    velocity, symmetry at r = 0 (p_rr + p_r / r -> 2 p_rr = 4 (p_1 - p_0) / dr^2), p = 0 at r = R.
    Returns p after each number of steps in steps_out (increasing)."""
    r = dr * np.arange(p0.size)

    def lap(p):
        q = np.zeros_like(p)
        q[0] = 4.0 * (p[1] - p[0]) / dr**2
        q[1:-1] = (p[2:] - 2 * p[1:-1] + p[:-2]) / dr**2 + (p[2:] - p[:-2]) / (2 * dr * r[1:-1])
        return q

    k2 = (c * dt) ** 2
    p_old, p = p0, p0 + 0.5 * k2 * lap(p0)  # first step: Taylor expansion with p_t(0) = 0
    out = []
    for n in range(1, max(steps_out) + 1):
        if n in steps_out:
            out.append(p.copy())
        p_old, p = p, 2 * p - p_old + k2 * lap(p)
    return out


def test_pulse_matches_finite_difference_wave_equation():
    dr, R = SIGMA / 100, 0.1  # the front reaches r ~ 0.05 m by 20 us: the wall at R is never hit
    r = dr * np.arange(int(round(R / dr)) + 1)
    dt = 5e-6 / np.ceil(5e-6 / (0.5 * dr / C))  # CFL <= 0.5, and 5 us is a whole number of steps
    times = [5e-6, 10e-6, 20e-6]
    fd = _radial_wave_fd(A * np.exp(-(r**2) / (2 * SIGMA**2)), dr, C, dt, [round(t / dt) for t in times])
    for t, p_fd in zip(times, fd):
        p_ex = exact.gaussian_pulse_2d(r, t, A, SIGMA, C)
        err = np.max(np.abs(p_ex - p_fd))
        assert err < 1e-3 * A, (t, err / A)  # observed ~1e-5 A
        assert np.max(np.abs(p_ex)) > 0.1 * A  # the comparison is not trivially between zeros


def test_pulse_quadrature_converged():
    r = np.linspace(0.0, 0.2, 41)
    for t in [1e-5, 1e-4]:
        p = exact._pulse_quadrature(r, np.full(r.shape, t), A, SIGMA, C)
        old = exact._PHASE_PER_PANEL
        try:
            exact._PHASE_PER_PANEL = old / 3
            p_fine = exact._pulse_quadrature(r, np.full(r.shape, t), A, SIGMA, C)
        finally:
            exact._PHASE_PER_PANEL = old
        assert np.max(np.abs(p - p_fine)) < 1e-12 * A
        # the tabulated path (many points, one time) agrees with the direct quadrature
        rr = np.linspace(0.0, 0.2, 40_001)
        np.testing.assert_allclose(exact.gaussian_pulse_2d(rr, t, A, SIGMA, C)[::1000], p, rtol=0, atol=1e-7 * A)
    # the tabulated path in t (one radius, many times) agrees as well
    tt = np.linspace(0.0, 1e-4, 50_000)
    p_t = exact.gaussian_pulse_2d(0.05, tt, A, SIGMA, C)
    p_d = exact._pulse_quadrature(np.full(40, 0.05), tt[::1250], A, SIGMA, C)
    np.testing.assert_allclose(p_t[::1250], p_d, rtol=0, atol=1e-7 * A)


# ----------------------------------------------------------------------------- image solution


def test_square_zero_on_free_surfaces():
    s = np.linspace(-L_BOX / 2, L_BOX / 2, 201)
    h = np.full_like(s, L_BOX / 2)
    for t in [2e-5, 5e-5, 1e-4]:
        for x, y in [(h, s), (-h, s), (s, h), (s, -h)]:
            p = exact.gaussian_pulse_square_free_surface(x, y, t, A, SIGMA, C, L_BOX)
            assert np.max(np.abs(p)) < 1e-12 * A, (t, np.max(np.abs(p)) / A)
        inside = exact.gaussian_pulse_square_free_surface(s, 0.3 * s, t, A, SIGMA, C, L_BOX)
        assert np.max(np.abs(inside)) > 1e-2 * A  # the field itself is not zero


def test_square_symmetric():
    rng = np.random.default_rng(0)
    x, y = rng.uniform(-L_BOX / 2, L_BOX / 2, (2, 500))
    f = lambda a, b: exact.gaussian_pulse_square_free_surface(a, b, 6e-5, A, SIGMA, C, L_BOX)  # noqa: E731
    p = f(x, y)
    for q in (f(-x, y), f(x, -y), f(y, x), f(-y, -x)):
        np.testing.assert_allclose(q, p, rtol=0, atol=1e-10 * A)


def test_square_equals_free_space_before_reflection():
    rng = np.random.default_rng(1)
    x, y = rng.uniform(-0.02, 0.02, (2, 400))
    t = 1e-5  # c t + 8 sigma = 0.047 m < distance 0.08 m to the nearest image
    p_box = exact.gaussian_pulse_square_free_surface(x, y, t, A, SIGMA, C, L_BOX)
    p_free = exact.gaussian_pulse_2d(np.hypot(x, y), t, A, SIGMA, C)
    np.testing.assert_allclose(p_box, p_free, rtol=0, atol=1e-12 * A)
    # but after reflection it differs
    p_box = exact.gaussian_pulse_square_free_surface(x, y, 5e-5, A, SIGMA, C, L_BOX)
    assert np.max(np.abs(p_box - exact.gaussian_pulse_2d(np.hypot(x, y), 5e-5, A, SIGMA, C))) > 1e-2 * A


# -------------------------------------------------------------------------------- Sod / Riemann


def test_sod_star_values_and_waves():
    s = exact.sod_shock_tube(np.linspace(0, 1, 11), 0.2)
    assert s.p_star == pytest.approx(0.30313, abs=1e-5)
    assert s.u_star == pytest.approx(0.92745, abs=1e-5)
    assert s.rho_star_left == pytest.approx(0.42632, abs=1e-5)
    assert s.rho_star_right == pytest.approx(0.26557, abs=1e-5)
    assert s.speeds["right_shock"] == pytest.approx(1.75216, abs=1e-5)
    assert s.speeds["left_head"] == pytest.approx(-np.sqrt(1.4), rel=1e-12)
    assert set(s.positions) == {"left_head", "left_tail", "contact", "right_shock"}
    assert s.positions["contact"] == pytest.approx(0.5 + 0.2 * s.u_star)


def test_sod_piecewise_profile():
    t = 0.2
    x = np.linspace(0.0, 1.0, 2001)
    s = exact.sod_shock_tube(x, t)
    pos = s.positions
    left, right = x < pos["left_head"], x > pos["right_shock"]
    star_l = (x > pos["left_tail"]) & (x < pos["contact"])
    star_r = (x > pos["contact"]) & (x < pos["right_shock"])
    fan = (x > pos["left_head"]) & (x < pos["left_tail"])
    for m, (rho, u, p) in [(left, (1.0, 0.0, 1.0)), (right, (0.125, 0.0, 0.1)),
                           (star_l, (s.rho_star_left, s.u_star, s.p_star)),
                           (star_r, (s.rho_star_right, s.u_star, s.p_star))]:
        assert m.sum() > 50
        np.testing.assert_allclose(s.rho[m], rho, rtol=1e-12)
        np.testing.assert_allclose(s.u[m], u, atol=1e-12)
        np.testing.assert_allclose(s.p[m], p, rtol=1e-12)
    assert np.all(np.diff(s.rho[fan]) < 0) and np.all(np.diff(s.u[fan]) > 0) and np.all(np.diff(s.p[fan]) < 0)
    np.testing.assert_allclose(s.e, s.p / (0.4 * s.rho), rtol=1e-14)
    np.testing.assert_allclose(s.e[left], 2.5)
    # isentropic fan: p / rho^gamma equals its left value
    np.testing.assert_allclose(s.p[fan] / s.rho[fan] ** 1.4, 1.0, rtol=1e-12)
    # t = 0 gives the initial data
    s0 = exact.sod_shock_tube(x, 0.0)
    np.testing.assert_array_equal(s0.rho, np.where(x < 0.5, 1.0, 0.125))


def test_sod_conservation():
    """Independent check of the whole profile: mass and energy are conserved on [0, 1] while the
    waves stay inside, and momentum grows by (p_L - p_R) t (integral form of the Euler equations)."""
    x = np.linspace(0.0, 1.0, 400_001)
    t, g = 0.2, 1.4
    s = exact.sod_shock_tube(x, t)
    integ = lambda f: np.trapezoid(f, x)  # noqa: E731
    E = s.rho * (s.e + 0.5 * s.u**2)
    assert integ(s.rho) == pytest.approx(0.5 * (1.0 + 0.125), abs=1e-5)
    assert integ(E) == pytest.approx(0.5 * (1.0 + 0.1) / (g - 1.0), abs=1e-5)
    assert integ(s.rho * s.u) == pytest.approx((1.0 - 0.1) * t, abs=1e-5)


@pytest.mark.parametrize(
    "left, right, p_star, u_star",
    [  # Toro (2009) Table 4.3, tests 2 (two rarefactions), 3, 4 and 5 (two shocks)
        ((1.0, -2.0, 0.4), (1.0, 2.0, 0.4), "0.00189", "0.00000"),
        ((1.0, 0.0, 1000.0), (1.0, 0.0, 0.01), "460.894", "19.5975"),
        ((1.0, 0.0, 0.01), (1.0, 0.0, 100.0), "46.0950", "-6.19633"),
        ((5.99924, 19.5975, 460.894), (5.99242, -6.19633, 46.0950), "1691.64", "8.68975"),
    ],
)
def test_riemann_toro_tests(left, right, p_star, u_star):
    s = exact.sod_shock_tube(np.linspace(0, 1, 5), 0.01, left=left, right=right)
    # to one unit of the last printed digit, or 1e-5 relative (test 5's inputs are rounded to 6 digits)
    for value, printed in [(s.p_star, p_star), (s.u_star, u_star)]:
        unit = 10.0 ** -len(printed.split(".")[1])
        assert abs(value - float(printed)) <= max(unit, 1e-5 * abs(value)), (value, printed)


# ------------------------------------------------------------------ start-up channel flows


def _read_csv():
    lines = [ln for ln in CSV.read_text().splitlines() if ln and not ln.startswith("#")]
    return lines[0].split(","), np.loadtxt(lines[1:], delimiter=",")


def test_startup_flows_match_reference_csv():
    d, nu, F, U0 = 1e-3, 1e-6, 2e-4, 2.5e-5  # Morris, Fox & Zhu (1997), see the CSV header
    u_max = F * d**2 / (8 * nu)
    names, data = _read_csv()
    y = data[:, 0] * d
    checked = {"poiseuille": 0, "couette": 0}
    for j, name in enumerate(names[1:], start=1):
        kind, t = name.split("_t")
        if kind == "poiseuille":
            u = exact.poiseuille_startup(y, float(t), d, nu, F)
        else:
            u = exact.couette_startup(y, float(t), d, nu, U0)
        np.testing.assert_allclose(u, data[:, j], rtol=0, atol=1e-3 * u_max, err_msg=name)
        checked[kind] += 1
    assert checked == {"poiseuille": 6, "couette": 6}


def test_startup_flow_limits():
    d, nu, F, U0 = 1e-3, 1e-6, 2e-4, 2.5e-5
    y = np.linspace(0, d, 101)
    steady = F * y * (d - y) / (2 * nu)
    np.testing.assert_allclose(exact.poiseuille_startup(y, 100.0, d, nu, F), steady, atol=1e-12)
    assert np.max(np.abs(exact.poiseuille_startup(y, 0.0, d, nu, F))) < 1e-6 * steady.max()
    assert np.all(exact.poiseuille_startup(y[1:-1], 0.05, d, nu, F) > 0)
    np.testing.assert_allclose(exact.couette_startup(y, 100.0, d, nu, U0), U0 * y / d, atol=1e-15)
    np.testing.assert_allclose(exact.couette_startup(d, [0.01, 0.1], d, nu, U0), U0, rtol=1e-12)


# ----------------------------------------------------------------- Taylor-Green, hydrostatic


def test_taylor_green():
    L, U, nu, rho = 1.0, 1.0, 1e-2, 1000.0
    rate = exact.taylor_green_decay_rate(L, nu)
    assert rate == pytest.approx(8 * np.pi**2 * nu / L**2)
    rng = np.random.default_rng(2)
    x, y = rng.uniform(0, L, (2, 200))
    t, h, dt = 0.3, 1e-4, 1e-5
    u0, v0, p0 = exact.taylor_green_2d(x, y, 0.0, L, U, nu, rho)
    u, v, p = exact.taylor_green_2d(x, y, t, L, U, nu, rho)
    np.testing.assert_allclose(u, u0 * np.exp(-rate * t), atol=1e-14)
    np.testing.assert_allclose(v, v0 * np.exp(-rate * t), atol=1e-14)
    np.testing.assert_allclose(p, p0 * np.exp(-2 * rate * t), atol=1e-10)
    np.testing.assert_allclose(exact.taylor_green_2d(x + L, y - L, t, L, U, nu, rho)[0], u, atol=1e-12)

    def f(dx=0.0, dy=0.0, dtt=0.0):
        return exact.taylor_green_2d(x + dx, y + dy, t + dtt, L, U, nu, rho)

    (uxp, vxp, pxp), (uxm, vxm, pxm) = f(dx=h), f(dx=-h)
    (uyp, vyp, pyp), (uym, vym, pym) = f(dy=h), f(dy=-h)
    (utp, vtp, _), (utm, vtm, _) = f(dtt=dt), f(dtt=-dt)
    ux, vx, px = (uxp - uxm) / (2 * h), (vxp - vxm) / (2 * h), (pxp - pxm) / (2 * h)
    uy, vy, py = (uyp - uym) / (2 * h), (vyp - vym) / (2 * h), (pyp - pym) / (2 * h)
    # divergence-free
    assert np.max(np.abs(ux + vy)) < 1e-6 * U * 2 * np.pi / L
    # momentum: u_t + (u . grad) u = -grad p / rho + nu lap u
    lap_u = (uxp + uxm + uyp + uym - 4 * u) / h**2
    lap_v = (vxp + vxm + vyp + vym - 4 * v) / h**2
    res_x = (utp - utm) / (2 * dt) + u * ux + v * uy + px / rho - nu * lap_u
    res_y = (vtp - vtm) / (2 * dt) + u * vx + v * vy + py / rho - nu * lap_v
    scale = U**2 * 2 * np.pi / L
    assert np.max(np.abs(res_x)) < 1e-5 * scale and np.max(np.abs(res_y)) < 1e-5 * scale


def test_hydrostatic_pressure():
    y = np.array([0.0, 0.3, 0.6])
    np.testing.assert_allclose(exact.hydrostatic_pressure(y, 0.6, 1000.0, 9.81), [5886.0, 2943.0, 0.0], atol=1e-9)
