"""Command line: ``python -m torchsph scene=dam_break [key=value ...]`` (a Hydra app; ``-m`` sweeps).

Every error prints one line on stderr, never a traceback (``run.traceback=true`` shows the full
trace). Exit status: 2 for bad input (config, override, checkpoint, output folder), 3 for a
blow-up during the run (the last good state is saved as ``last_good.pt``), 1 for an internal
error, 130 when interrupted. See docs/robustness.md.
"""
from __future__ import annotations

import os
import sys
from pathlib import Path


EXIT_INPUT, EXIT_BLOWUP, EXIT_INTERNAL, EXIT_INTERRUPTED = 2, 3, 1, 130


def one_line(err: BaseException) -> str:
    """A one-line message for an exception (and its cause, for Hydra / OmegaConf errors)."""
    try:
        from hydra.errors import MissingConfigException
    except ImportError:  # pragma: no cover
        MissingConfigException = ()
    text = str(err).strip()
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    skip = ("full_key:", "object_type=", "reference_type=", "Set the environment variable", "Config search path",
            "provider=", "Available options")
    lines = [ln for ln in lines if not ln.startswith(skip)]
    if MissingConfigException and isinstance(err, MissingConfigException):
        head = lines[0] if lines else "missing config"
        if head.startswith("In '") and "': " in head:
            head = head.split("': ", 1)[1]
        opts = [o for o in (err.options or []) if not o.startswith("base_")]
        return head + (f"; choose one of {', '.join(opts)}" if opts else "")
    from .errors import ConfigError

    if isinstance(err, ConfigError):  # already one line for the user
        return lines[0] if lines else type(err).__name__
    from .cli_help import unknown_override_message

    unknown = unknown_override_message(f"{text}\n{err.__cause__ or ''}")
    if unknown is not None:  # not Hydra's hint to append the key with "+": that is refused too
        return unknown
    hints = [ln for ln in lines[1:] if ln.startswith("To ")]
    rest = [ln for ln in lines[1:] if not ln.startswith("To ")]
    msg = (lines[0].rstrip(".") if lines else type(err).__name__)
    if rest:
        msg += f": {rest[0]}"
    cause = err.__cause__
    if cause is not None and str(cause).strip():
        first = str(cause).strip().splitlines()[0].strip()
        if first and first not in msg:
            msg += f": {first}"
    if hints:
        msg += f" ({hints[0][0].lower()}{hints[0][1:]})"
    return msg


def _traceback_requested(argv) -> bool:
    return any(a.replace(" ", "").lower().lstrip("+") in ("run.traceback=true", "run.traceback=1", "run.traceback=yes",
                                                          "traceback=true") for a in argv)


def _classify(err: BaseException) -> int:
    from omegaconf.errors import OmegaConfBaseException

    from .errors import ConfigError, SimulationError

    if isinstance(err, SimulationError):
        return EXIT_BLOWUP
    if isinstance(err, (ConfigError, ValueError, OSError, KeyError, OmegaConfBaseException)):
        return EXIT_INPUT
    try:
        from hydra.errors import HydraException

        if isinstance(err, HydraException):
            return EXIT_INPUT
    except ImportError:  # pragma: no cover
        pass
    return EXIT_INTERNAL


def report(err: BaseException) -> int:
    """Print one line for ``err`` on stderr; the exit status."""
    code = _classify(err)
    if code == EXIT_BLOWUP:
        print(f"torchsph: {one_line(err)}", file=sys.stderr)
    elif code == EXIT_INPUT:
        print(f"torchsph: error: {one_line(err)}", file=sys.stderr)
    else:
        print(f"torchsph: internal error: {type(err).__name__}: {one_line(err)} "
              f"(run.traceback=true shows the full trace)", file=sys.stderr)
    return code


def _app(cfg) -> None:
    from hydra.core.hydra_config import HydraConfig

    from .app import run

    from .configure import validate
    from .output_dir import HYDRA_FILES, FolderRecord, check_not_another_run, job_dir, write_hydra_record

    hc = HydraConfig.get()
    outdir = job_dir(cfg, hc)  # output.dir, or Hydra's job folder (output.dir/<job number> in a sweep)
    made = FolderRecord(outdir, stop=Path.cwd(), parents=not cfg.output.dir)
    try:
        validate(cfg)  # every key and number, before a folder is made or a file written
        check_not_another_run(cfg, outdir)
        write_hydra_record(outdir, hc, cfg)
        res = run(cfg, outdir)
    except KeyboardInterrupt:
        if cfg.run.traceback:
            raise
        print("torchsph: interrupted; resume with run.resume=true (from the last checkpoint, if any)", file=sys.stderr)
        sys.exit(EXIT_INTERRUPTED)
    except Exception as err:
        if _classify(err) == EXIT_INPUT:  # refused: leave no folder behind that was made for this run
            made.remove_if_unused(also=(*HYDRA_FILES, ".hydra"))
        if cfg.run.traceback:
            raise
        sys.exit(report(err))
    print(f"torchsph: {res.fluid_particles} fluid / {res.particles} particles, {res.steps} steps, "
          f"{res.frames} frames in {res.wall_s:.1f} s -> {res.outdir}")


def main() -> None:
    from .cli_help import help_text, scene_from_argv, wants_help

    if wants_help(sys.argv[1:]):  # the scenes and keys (Hydra's own help: --hydra-help)
        argv = sys.argv[1:]
        try:  # a user's scene (scene=FILE.py) is listed too
            from .scenes import resolve_scene_overrides

            argv = resolve_scene_overrides(argv)
        except Exception:  # noqa: BLE001 - the help prints regardless
            pass
        print(help_text(scene_from_argv(argv)))
        return

    def prepare():
        from .configure import register_configs
        from .scenes import resolve_scene_overrides

        sys.argv[1:] = resolve_scene_overrides(sys.argv[1:])  # scene=FILE.py or scene=MODULE: import it
        register_configs()

    from .config import conf_dir

    run_hydra_app(_app, str(conf_dir()), "config", prepare=prepare)


def run_hydra_app(app, config_path: str, config_name: str, prepare=None, interrupted: str = "interrupted") -> None:
    """Run a Hydra app (this one, the dataset and the surrogate apps) with one way of failing:
    Hydra's own errors (unknown option, bad override) reach ``report`` as exceptions
    (HYDRA_FULL_ERROR is set for the call and restored after it); every error is one line on
    stderr and an exit status; ``run.traceback=true`` (``traceback=true``) or HYDRA_FULL_ERROR=1
    shows the full trace. ``prepare`` runs first, inside the same handling."""
    full = _traceback_requested(sys.argv[1:]) or os.environ.get("HYDRA_FULL_ERROR") == "1"
    saved = os.environ.get("HYDRA_FULL_ERROR")
    os.environ["HYDRA_FULL_ERROR"] = "1"
    try:
        import hydra

        if prepare is not None:
            prepare()
        hydra.main(config_path=config_path, config_name=config_name, version_base=None)(app)()
    except KeyboardInterrupt:
        if full:
            raise
        print(f"torchsph: {interrupted}", file=sys.stderr)
        sys.exit(EXIT_INTERRUPTED)
    except Exception as err:
        if full:
            raise
        sys.exit(report(err))
    finally:
        if saved is None:
            os.environ.pop("HYDRA_FULL_ERROR", None)
        else:
            os.environ["HYDRA_FULL_ERROR"] = saved


if __name__ == "__main__":
    main()
