"""What a careless user can do (issue 27): nothing finished is lost, nothing asked for is
silently ignored. Each test runs the command line in this process (``torchsph.__main__.main``,
the Hydra app as ``python -m torchsph`` runs it) on tiny dam breaks, or calls the module it tests.
"""
from __future__ import annotations

import io
import math
import time
from pathlib import Path

import pytest
import torch

from torchsph import limits
from torchsph import output_dir as od

from support import run_cli

SMALL = ["scene.H_over_dx=6", "scene.t_end=0.01", "scene.frame_dt=0.005", "output.progress=false",
         "output.plots=false"]


def cli(args, monkeypatch, capsys, cwd):
    """Run the app in-process from ``cwd``; (exit status, stdout, stderr)."""
    return run_cli(args, monkeypatch, capsys, cwd)


def one_error_line(code, err, *contains):
    assert code == 2, (code, err)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("torchsph: error: "), err
    for c in contains:
        assert c in lines[0], (c, lines[0])
    return lines[0]


def snapshot(folder: Path) -> dict:
    """Every file below ``folder`` with its bytes."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def finished_template(tmp_path_factory):
    """A finished run with a checkpoint (run once per module; tests get a copy)."""
    from torchsph.app import compose, run

    d = tmp_path_factory.mktemp("finished") / "run"
    run(compose(SMALL + ["run.checkpoint_every=0.005"]), d)
    return d


@pytest.fixture()
def finished(finished_template, tmp_path):
    """A copy of the finished run in tmp_path/run."""
    import shutil

    return Path(shutil.copytree(finished_template, tmp_path / "run"))


# -- 1. a sweep with output.dir: one folder per job -------------------------------------------
def test_sweep_with_output_dir_gives_each_job_its_folder(tmp_path, monkeypatch, capsys):
    code, out, err = cli(["-m", *SMALL, "scene.H_over_dx=6,7", f"output.dir={tmp_path / 'sw'}"], monkeypatch, capsys,
                         tmp_path)
    assert code == 0, err
    from torchsph.io import read_trajectory

    n = [read_trajectory(tmp_path / "sw" / str(k) / "trajectory.h5")["position"].shape[1] for k in (0, 1)]
    assert n[0] < n[1]  # job 1 (H/dx = 7) did not overwrite job 0 (H/dx = 6)
    assert not (tmp_path / "sw" / "trajectory.h5").exists()
    assert (tmp_path / "sw" / "1" / ".hydra" / "overrides.yaml").read_text().count("scene.H_over_dx=7") == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["sw"]  # no multirun/DATE folder beside it


def test_hydra_folders_follow_output_dir():
    assert od.resolve_run_dirs(None, "outputs/D/T", multirun=False) == "outputs/D/T"
    assert od.resolve_run_dirs("OUT", "outputs/D/T", multirun=False) == "."  # Hydra makes nothing
    assert od.resolve_run_dirs("OUT", "multirun/D/T", multirun=True) == "OUT"  # jobs in OUT/<k>


# -- 2. bad values never destroy a finished run --------------------------------------------------
@pytest.mark.parametrize("bad,key", [("scene.g=nan", "scene.g"), ("scene.t_end=inf", "scene.t_end"),
                                     ("run.density_bounds=[0.5,inf]", "run.density_bounds[1]")])
def test_non_finite_value_into_finished_folder_changes_nothing(finished, bad, key, monkeypatch, capsys):
    before = snapshot(finished)
    code, _, err = cli(SMALL + [bad, "run.overwrite=true", f"output.dir={finished}"], monkeypatch, capsys,
                       finished.parent)
    one_error_line(code, err, key)
    assert snapshot(finished) == before


def test_every_number_of_every_group_is_checked_finite():
    from torchsph.app import compose
    from torchsph.configure import validate
    from torchsph.errors import ConfigError

    for bad, key in [("scene=pressure_wave", "scene.material.C1"), ("scene=taylor_green", "scene.U"),
                     (None, "solver.skin"), (None, "output.frame_dt"), (None, "run.checkpoint_every")]:
        ov = [bad] if bad else []
        with pytest.raises(ConfigError, match=key.replace(".", r"\.").replace("[", r"\[")):
            validate(compose(ov + [f"{key}=nan"]))
    with pytest.raises(ConfigError, match="scene.g must be >= 0"):
        validate(compose(["scene.g=-9.81"]))


def test_new_run_into_finished_folder_needs_overwrite(finished, monkeypatch, capsys):
    before = snapshot(finished)
    code, _, err = cli(SMALL + [f"output.dir={finished}"], monkeypatch, capsys, finished.parent)
    one_error_line(code, err, "holds the results of another run", "run.overwrite=true")
    assert snapshot(finished) == before
    # resuming is not another run
    code, _, err = cli(SMALL + ["scene.t_end=0.015", "run.checkpoint_every=0.005", "run.resume=true",
                                f"output.dir={finished}"], monkeypatch, capsys, finished.parent)
    assert code == 0, err
    # run.overwrite=true: a fresh run, and nothing of the old one left beside it
    code, _, err = cli(SMALL + ["run.overwrite=true", f"output.dir={finished}"], monkeypatch, capsys,
                       finished.parent)
    assert code == 0, err
    assert not (finished / "checkpoint.pt").exists()  # the old run's, which no longer matched
    from torchsph.io import read_table

    assert read_table(finished / "diagnostics.csv")["time"][-1] == pytest.approx(0.01)


def test_python_run_into_finished_folder_needs_overwrite(finished):
    from torchsph.app import compose, run
    from torchsph.errors import ConfigError

    before = snapshot(finished)
    with pytest.raises(ConfigError, match="holds the results of another run.*run.overwrite=true"):
        run(compose(SMALL), finished)
    assert snapshot(finished) == before  # nothing of the finished run touched
    res = run(compose(SMALL + ["run.overwrite=true"]), finished)
    assert res.steps > 0 and not (finished / "checkpoint.pt").exists()


# -- 3. keys outside the schema, with or without + -------------------------------------------------
@pytest.mark.parametrize("arg,contains", [
    ("+scene.resolution=20", ["unknown key scene.resolution", "did you mean scene.H_over_dx?"]),
    ("scene.resolution=20", ["unknown key scene.resolution", "did you mean scene.H_over_dx?"]),
    ("+scene.foo=1", ["unknown key scene.foo", "H_over_dx"]),
    ("solver.kernal=cubic_spline", ["unknown key solver.kernal", "did you mean solver.kernel?"]),
    ("+output.dri=x", ["did you mean output.dir?"]),
])
def test_unknown_key_refused_with_nearest_key(arg, contains, tmp_path, monkeypatch, capsys):
    code, _, err = cli(SMALL + [arg, f"output.dir={tmp_path / 'out'}"], monkeypatch, capsys, tmp_path)
    line = one_error_line(code, err, *contains)
    assert "+scene" not in line and "append" not in line  # no hint that leads to silent ignoring
    assert not (tmp_path / "out").exists()


def test_unknown_keys_anywhere_in_the_config():
    from torchsph.app import compose
    from torchsph.configure import validate
    from torchsph.errors import ConfigError

    with pytest.raises(ConfigError, match="unknown key frobnicate: not in the top-level config"):
        validate(compose(["+frobnicate=1"]))
    with pytest.raises(ConfigError, match="unknown key scene.material.foo"):
        validate(compose(["scene=pressure_wave", "+scene.material.foo=1"]))
    with pytest.raises(ConfigError, match="did you mean scene.resolution"):
        validate(compose(["scene=taylor_green", "+scene.H_over_dx=3"]))


# -- 4. resume without the old trajectory ------------------------------------------------------------
def test_resume_without_trajectory_starts_a_new_one(finished, monkeypatch, capsys):
    from torchsph import checkpoint as ckpt
    from torchsph.io import read_table, read_trajectory

    (finished / "trajectory.h5").unlink()
    t_ck = float(ckpt.load(finished / "checkpoint.pt")["runner"]["host"]["t"])
    code, out, err = cli(SMALL + ["scene.t_end=0.02", "run.checkpoint_every=0.005", "run.resume=true",
                                  f"output.dir={finished}"], monkeypatch, capsys, finished.parent)
    assert code == 0, err
    assert "new trajectory" in out + err
    tr = read_trajectory(finished / "trajectory.h5")
    assert tr["time"][0] == pytest.approx(t_ck) and tr["time"][-1] == pytest.approx(0.02)
    assert read_table(finished / "diagnostics.csv")["time"][0] == 0.0  # the table is still whole
    # and once more: a later resume continues the new trajectory
    code, _, err = cli(SMALL + ["scene.t_end=0.025", "run.checkpoint_every=0.005", "run.resume=true",
                                f"output.dir={finished}"], monkeypatch, capsys, finished.parent)
    assert code == 0, err
    tr2 = read_trajectory(finished / "trajectory.h5")
    assert len(tr2["time"]) == len(tr["time"]) + 1 and tr2["time"][0] == pytest.approx(t_ck)


def test_resume_from_path_into_new_folder_without_old_trajectory(finished, tmp_path, monkeypatch, capsys):
    from torchsph.io import read_trajectory

    (finished / "trajectory.h5").unlink()
    (finished / "trajectory.xdmf").unlink()
    new = tmp_path / "new"
    code, out, err = cli(SMALL + ["scene.t_end=0.02", f"run.resume={finished / 'checkpoint.pt'}",
                                  f"output.dir={new}"], monkeypatch, capsys, tmp_path)
    assert code == 0, err
    assert read_trajectory(new / "trajectory.h5")["time"][-1] == pytest.approx(0.02)


# -- 5. no stray folders -----------------------------------------------------------------------------
def test_no_folder_outside_output_dir(tmp_path, monkeypatch, capsys):
    code, _, err = cli(SMALL + ["output.dir=OUT"], monkeypatch, capsys, tmp_path)
    assert code == 0, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["OUT"]
    assert not list((tmp_path / "OUT").glob("*.log"))


@pytest.mark.parametrize("bad", ["scene.H_over_dx=0", "solver.dt=0.1", "run.resume=true"])
def test_refused_run_leaves_no_folder(bad, tmp_path, monkeypatch, capsys):
    code, _, err = cli(SMALL + [bad, "output.dir=OUT"], monkeypatch, capsys, tmp_path)
    assert code == 2, err
    code, _, err = cli(SMALL + [bad], monkeypatch, capsys, tmp_path)  # Hydra's outputs/DATE/TIME
    assert code == 2, err
    assert list(tmp_path.iterdir()) == []


# -- 6. the overlap check in linear time; size and memory stated, refused when too large ---------
def test_overlap_check_agrees_with_all_pairs():
    from torchsph.scenes import check_no_overlap

    g = torch.Generator().manual_seed(1)
    hits = 0
    for trial in range(60):
        dim = 2 + trial % 2
        fluid = torch.rand(40, dim, generator=g, dtype=torch.float64) * (1 + trial % 3)
        walls = torch.rand(30, dim, generator=g, dtype=torch.float64)
        dx = 0.05 + 0.2 * float(torch.rand(1, generator=g))
        brute = bool((torch.cdist(fluid, walls) < 0.5 * dx).any())
        hits += brute
        try:
            check_no_overlap(fluid, walls, dx)
            found = False
        except ValueError:
            found = True
        assert found == brute, trial
    assert 5 < hits < 55  # both outcomes exercised


def test_overlap_check_is_fast_at_high_resolution():
    """H/dx = 500: 500,000 fluid against 17,000 wall particles (all pairs: 8.5e9 distances)."""
    from torchsph.geometry import lattice, tank_walls
    from torchsph.scenes import check_no_overlap

    dx = 1.0 / 500
    fluid = lattice((0.0, 0.0), (2.0, 1.0), dx)
    walls = tank_walls((0.0, 0.0), (5.366, 3.0), dx, layers=3, open_top=True)
    t0 = time.perf_counter()
    check_no_overlap(fluid, walls, dx)
    assert time.perf_counter() - t0 < 30.0  # ~1 s on 2 idle cores; all pairs: minutes
    with pytest.raises(ValueError, match="overlap"):
        check_no_overlap(torch.cat([fluid, walls[:1] + 0.1 * dx]), walls, dx)


def test_size_stated_before_allocating(tmp_path, monkeypatch, capsys):
    code, out, err = cli(SMALL + ["output.dir=OUT"], monkeypatch, capsys, tmp_path)
    assert code == 0, err
    line = next(ln for ln in out.splitlines() if "memory estimate" in ln)
    assert "294 particles (72 fluid)" in line


def test_run_that_does_not_fit_is_refused_with_the_figure(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(limits, "available_memory", lambda device: (10_000, "available RAM"))
    code, _, err = cli(SMALL + ["output.dir=OUT"], monkeypatch, capsys, tmp_path)
    one_error_line(code, err, "does not fit", "294 particles need about", "10 kB available RAM")
    assert not (tmp_path / "OUT").exists()


def test_memory_estimate_scales_with_particles_and_path():
    d32, h = limits.memory_estimate(10_000, 2, 40, 4, pairs=False, s=12)
    d32p, _ = limits.memory_estimate(10_000, 2, 40, 4, pairs=True, s=12)
    d64, _ = limits.memory_estimate(20_000, 2, 40, 8, pairs=False, s=12)
    assert d32p > 4 * d32 and d64 > 2 * d32 and h == 10_000 * 9 * 8


# -- 8. physics outside the valid range: one warning with the number -----------------------------------
def test_lattice_neighbour_counts():
    assert limits.lattice_neighbours(2, 1.01) == 4 and limits.lattice_neighbours(2, 1.5) == 8
    assert limits.lattice_neighbours(3, 1.01) == 6 and limits.lattice_neighbours(1, 2.6) == 4
    assert limits.lattice_neighbours(2, 0.6) == 0


@pytest.mark.parametrize("arg,contains", [
    ("solver.h_over_dx=0.3", ["solver.h_over_dx=0.3", "0 neighbours", "fewer than 10"]),
    ("scene.c0=3", ["c0=3 m/s", "4.43 m/s"]),
])
def test_out_of_range_physics_warns_once(arg, contains, tmp_path, monkeypatch, capsys):
    limits._warned.clear()
    code, _, err = cli(SMALL + [arg, "run.max_steps=2", "run.density_bounds=[0.01,100]", "output.dir=OUT"],
                       monkeypatch, capsys, tmp_path)
    warned = [ln for ln in err.splitlines() if ln.startswith("torchsph: warning:")]
    assert len(warned) == 1, err
    for c in contains:
        assert c in warned[0], (c, warned[0])


def test_default_settings_do_not_warn():
    from torchsph.app import build_scene, compose

    for scene in ("dam_break", "hydrostatic"):
        cfg = compose([f"scene={scene}"])
        assert limits.physics_warnings(build_scene(compose([f"scene={scene}", *_coarse(scene)])), cfg.solver) == []


def _coarse(scene):
    return {"dam_break": ["scene.H_over_dx=8"], "hydrostatic": ["scene.resolution=8"],
            "taylor_green": ["scene.resolution=10"], "poiseuille": ["scene.resolution=8"]}[scene]


# -- 9. what a newcomer sees ----------------------------------------------------------------------------
def test_default_dam_break_shows_the_impact():
    """The surge reaches the right wall at t sqrt(g/H) ~ 2.4; the default run goes past the peak."""
    from torchsph.app import compose

    c = compose([]).scene
    assert c.name == "dam_break" and c.t_end * math.sqrt(c.g / c.H) > 3.0


def test_help_lists_scenes_and_keys(tmp_path, monkeypatch, capsys):
    code, out, err = cli(["--help"], monkeypatch, capsys, tmp_path)
    assert code == 0 and err == ""
    for word in ("dam_break", "pressure_wave", "taylor_green", "scene.H_over_dx=", "solver.h_over_dx=1.3",
                 "output.dir=", "run.resume=", "run.overwrite=", "smoothing length"):
        assert word in out, word
    assert "base_" not in out
    code, out, _ = cli(["scene=taylor_green", "--help"], monkeypatch, capsys, tmp_path)
    assert code == 0 and "scene.resolution=" in out and "scene.H_over_dx" not in out
    assert list(tmp_path.iterdir()) == []


def test_progress_off_a_terminal_is_a_few_lines():
    from torchsph.progress import LineProgress, make_progress

    buf = io.StringIO()
    bar = make_progress(1.0, 0.0, "dam_break", file=buf)
    assert isinstance(bar, LineProgress)
    for _ in range(1000):
        bar.update(0.001)
        bar.set_postfix_str("step 1")
    bar.close()
    lines = buf.getvalue().splitlines()
    assert 10 <= len(lines) <= 11 and lines[-1].startswith("dam_break: 100%")


def test_cli_progress_to_a_file_does_not_flood(tmp_path, monkeypatch, capsys):
    code, _, err = cli([*SMALL[:3], "scene.t_end=0.05", "output.progress=true", "output.plots=false",
                        "output.dir=OUT"], monkeypatch, capsys, tmp_path)
    assert code == 0, err
    assert "\r" not in err and len([ln for ln in err.splitlines() if "dam_break:" in ln]) <= 11
