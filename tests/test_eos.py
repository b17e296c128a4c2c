"""Tait equation of state: hand values, inverse, sound speed."""
import torch

from torchsph.eos import Tait


def test_tait_hand_values():
    eos = Tait(rho0=1000.0, c0=50.0, gamma=7.0)
    rho = torch.tensor([1000.0, 1010.0, 990.0], dtype=torch.float64)
    B = 1000.0 * 50.0**2 / 7.0
    expect = B * ((rho / 1000.0) ** 7 - 1.0)
    assert torch.allclose(eos.pressure(rho), expect)
    assert float(eos.pressure(rho)[0]) == 0.0
    assert abs(float(eos.pressure(rho)[1]) - 25762.6) < 1.0  # 357142.857 * (1.01^7 - 1) = 25762.6 Pa


def test_tait_inverse_and_sound_speed():
    eos = Tait(rho0=1000.0, c0=50.0)
    p = torch.linspace(-2e4, 3e5, 50, dtype=torch.float64)
    assert torch.allclose(eos.pressure(eos.density(p)), p, rtol=1e-10, atol=1e-6)
    rho = torch.linspace(990, 1020, 7, dtype=torch.float64)
    # c^2 = dp/drho
    eps = 1e-4
    dpdrho = (eos.pressure(rho + eps) - eos.pressure(rho - eps)) / (2 * eps)
    assert torch.allclose(eos.sound_speed(rho) ** 2, dpdrho, rtol=1e-6)


def test_tait_tension_cut_off_and_density_floor():
    """p_min clips the pressure (no tension below it), leaves compression alone; rho_min is the
    floor that Solver.apply_eos puts on the evolved density."""
    from torchsph.app import build_scene, compose
    from torchsph.solver import Solver

    eos = Tait(rho0=1000.0, c0=50.0, p_min=0.0)
    rho = torch.tensor([980.0, 1000.0, 1010.0], dtype=torch.float64)
    p = eos.pressure(rho)
    assert float(p[0]) == 0.0 and float(p[1]) == 0.0
    assert float(p[2]) == float(Tait(rho0=1000.0, c0=50.0).pressure(rho)[2]) > 0
    cfg = compose(["scene.H_over_dx=8", "scene.tension=false"])
    sol = Solver(build_scene(cfg), cfg.solver, "cpu", torch.float64)
    s = sol.initial_state()
    s = sol.apply_eos(s.replace(rho=s.rho * 0.97))
    assert float(s.rho.min()) >= 1000.0 and float(s.p.min()) >= 0.0
