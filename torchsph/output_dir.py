"""The output folder of a run: which folder a job writes, and that a new run never silently
replaces another run's results.

Rules (docs/robustness.md, "Output folders"):

* ``output.dir=OUT`` in a single run: the run writes into ``OUT`` and nothing outside it; Hydra
  creates no folder of its own (``hydra.run.dir`` is ``.``; conf/config.yaml).
* a multirun (``-m``) with ``output.dir=OUT``: job k writes into ``OUT/k`` (``hydra.sweep.dir`` is
  ``OUT``, ``hydra.sweep.subdir`` the job number); Hydra keeps its ``multirun.yaml`` in ``OUT``.
* without ``output.dir``: Hydra's folder, ``outputs/DATE/TIME`` (``multirun/DATE/TIME/k``).
* a folder that holds another run's results (``RESULT_FILES``) is refused unless
  ``run.overwrite=true``; a resume (``run.resume``) continues its folder's run and is not another run.
* a run that is refused (bad input, exit status 2) leaves no folder that it or Hydra created.

The folder itself is created by ``prepare`` when the run starts, after every check of the config.
"""
from __future__ import annotations

import os
from pathlib import Path

from .config import ConfigError

# what a torchsph run writes into its folder (any of them present: the folder holds a run)
RESULT_FILES = ("trajectory.h5", "trajectory.xdmf", "diagnostics.csv", "probes.csv", "checkpoint.pt",
                "last_good.pt", "run_summary.json", "config.yaml", "pressure_field.png", "front_position.png",
                "wall_pressure_P1.png", "wall_pressure_P2.png", "probes.png")
HYDRA_FILES = (".hydra/config.yaml", ".hydra/hydra.yaml", ".hydra/overrides.yaml")


def resolve_run_dirs(output_dir, default: str, multirun: bool) -> str:
    """Hydra resolver for ``hydra.run.dir`` (``multirun`` False) and ``hydra.sweep.dir`` (True):
    a single run with ``output.dir`` set gets ``.`` (Hydra creates nothing), a sweep gets
    ``output.dir`` (its jobs then go to ``output.dir/<job number>``); without it, ``default``."""
    if output_dir is None or str(output_dir) == "":
        return default
    return str(output_dir) if multirun else "."


def register_resolvers() -> None:
    """The two resolvers named in conf/config.yaml."""
    from omegaconf import OmegaConf

    OmegaConf.register_new_resolver("torchsph_run_dir", lambda d, default: resolve_run_dirs(d, default, False),
                                    replace=True)
    OmegaConf.register_new_resolver("torchsph_sweep_dir", lambda d, default: resolve_run_dirs(d, default, True),
                                    replace=True)


def job_dir(cfg, hydra_cfg=None) -> Path:
    """The folder of this job: ``output.dir`` in a single run, else Hydra's job folder (in a
    multirun with ``output.dir``, that is ``output.dir/<job number>``)."""
    if hydra_cfg is None:
        return Path(cfg.output.dir)
    from hydra.types import RunMode

    if cfg.output.dir and hydra_cfg.mode != RunMode.MULTIRUN:
        return Path(cfg.output.dir)
    return Path(hydra_cfg.runtime.output_dir)


def results_in(outdir: Path) -> list[str]:
    """The names of ``RESULT_FILES`` present in ``outdir``."""
    outdir = Path(outdir)
    if not outdir.is_dir():
        return []
    return [name for name in RESULT_FILES if (outdir / name).exists()]


def is_resume(cfg, outdir: Path) -> bool:
    """Whether ``run.resume`` continues a run (true, a path, or auto with a checkpoint in ``outdir``)."""
    from .checkpoint import CHECKPOINT, LAST_GOOD

    r = cfg.run.resume
    if r is None or r is False or (isinstance(r, str) and r.strip().lower() in ("false", "no", "")):
        return False
    if isinstance(r, str) and r.strip().lower() == "auto":
        return any((Path(outdir) / n).exists() for n in (CHECKPOINT, LAST_GOOD))
    return True


def check_not_another_run(cfg, outdir: Path) -> None:
    """ConfigError when a new run (not a resume) would write into a folder holding another run's
    results, unless ``run.overwrite=true``."""
    found = results_in(outdir)
    if not found or is_resume(cfg, outdir) or cfg.run.get("overwrite", False):
        return
    shown = ", ".join(found[:3]) + (", ..." if len(found) > 3 else "")
    raise ConfigError(f"output folder {outdir} holds the results of another run ({shown}); add run.overwrite=true "
                      f"to replace them, run.resume=true to continue that run, or choose another output.dir")


def clear_previous(outdir: Path) -> list[str]:
    """Remove the files of an earlier run from ``outdir`` when a new run (not a resume) starts
    writing there (on the command line only with ``run.overwrite=true``), so no checkpoint,
    picture or summary of that run is left beside the new results. Only torchsph's own file names
    are touched (``.hydra/`` is rewritten by the command line). Returns the names removed."""
    gone = []
    for name in RESULT_FILES:
        p = Path(outdir) / name
        if p.is_file():
            p.unlink()
            gone.append(name)
    return gone


def prepare(outdir: Path) -> None:
    """Create ``outdir`` (and parents) and check that it can be written: ConfigError otherwise."""
    outdir = Path(outdir)
    try:
        outdir.mkdir(parents=True, exist_ok=True)
        probe = outdir / ".write_test"
        probe.write_text("")
        probe.unlink()
    except OSError as err:
        raise ConfigError(f"output folder {outdir} cannot be written: {err.strerror or err}") from err


def write_hydra_record(outdir: Path, hydra_cfg, task_cfg) -> None:
    """``.hydra/{config,hydra,overrides}.yaml`` in the run's folder, as Hydra writes them (Hydra's
    own writing is off, ``hydra.output_subdir: null``, so that a refused run writes nothing)."""
    from omegaconf import OmegaConf

    from .io import atomic_write_text

    d = Path(outdir) / ".hydra"
    try:
        d.mkdir(parents=True, exist_ok=True)
        atomic_write_text(d / "config.yaml", OmegaConf.to_yaml(task_cfg, resolve=True))  # solver.h_over_dx as used
        atomic_write_text(d / "hydra.yaml", OmegaConf.to_yaml({"hydra": hydra_cfg}))
        atomic_write_text(d / "overrides.yaml", OmegaConf.to_yaml(list(hydra_cfg.overrides.task)))
    except OSError as err:
        raise ConfigError(f"output folder {outdir} cannot be written: {err.strerror or err}") from err


class FolderRecord:
    """What existed before a run, so that a refused run can remove the folders it (or Hydra) made:
    ``outdir`` when it is empty afterwards and was absent or empty before, and its empty parents
    up to ``stop`` (exclusive) when they were made for it (Hydra's ``outputs/DATE``)."""

    def __init__(self, outdir: Path, stop: Path | None = None, parents: bool = False):
        self.outdir = Path(outdir).absolute()
        self.stop = Path(stop).absolute() if stop is not None else None
        self.parents = parents
        self.was_empty = not self.outdir.exists() or (self.outdir.is_dir() and not any(self.outdir.iterdir()))

    def remove_if_unused(self, also: tuple[str, ...] = ()) -> None:
        """Remove the folder (and its made-for-it parents) if nothing but ``also`` (files, then
        empty folders, relative to it, written for this run) is in it."""
        if not self.was_empty:
            return
        for name in also:
            p = self.outdir / name
            try:
                p.rmdir() if p.is_dir() else p.unlink(missing_ok=True)
            except OSError:
                pass
        d = self.outdir
        while True:
            try:
                if not d.is_dir() or any(d.iterdir()):
                    return
                os.rmdir(d)
            except OSError:
                return
            d = d.parent
            if not self.parents or self.stop is None or d == self.stop or self.stop not in d.parents:
                return


# -- resuming: the trajectory to continue -------------------------------------------------------
FIRST_FRAME = "first_frame"  # trajectory.h5 attribute: the run's frame number of the file's frame 0


def trajectory_to_continue(path: Path, frames: int) -> tuple[int | None, int, str]:
    """How a resume at a checkpoint with ``frames`` frames written continues the trajectory file
    ``path``: (frames of the file to keep, the file's first frame number, why not). The first
    value is None when the file is missing, unreadable or shorter than the checkpoint; the run
    then starts a new trajectory at the checkpoint's frame (``first_frame = frames - 1``)."""
    import h5py

    path = Path(path)
    if not path.exists():
        return None, frames - 1, f"{path} is missing"
    try:
        with h5py.File(path, "r", locking=False) as f:
            first = int(f.attrs.get(FIRST_FRAME, 0))
            have = int(f.attrs.get("num_frames", f["00000"]["time"].shape[0]))
    except (OSError, KeyError, ValueError) as err:
        return None, frames - 1, f"{path} cannot be read ({type(err).__name__})"
    keep = frames - first
    if keep < 1 or have < keep:
        return None, frames - 1, f"{path} holds {have} frame(s), fewer than the checkpoint's {keep}"
    return keep, first, ""
