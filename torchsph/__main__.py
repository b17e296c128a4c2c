"""Command line: ``python -m torchsph scene=dam_break [key=value ...]`` (a Hydra app; ``-m`` sweeps).

Errors in the config or the input print one line and exit with status 2; a blow-up during the
run prints one line and exits with status 3. ``run.traceback=true`` shows the full trace.
"""
from __future__ import annotations

import sys
from pathlib import Path

CONF_DIR = Path(__file__).resolve().parent.parent / "conf"


def _app(cfg) -> None:
    from hydra.core.hydra_config import HydraConfig

    from .app import run
    from .config import ConfigError
    from .runner import SimulationError

    outdir = cfg.output.dir or HydraConfig.get().runtime.output_dir
    try:
        res = run(cfg, outdir)
    except (ConfigError, ValueError, FileNotFoundError) as err:
        if cfg.run.traceback:
            raise
        print(f"torchsph: error: {err}", file=sys.stderr)
        sys.exit(2)
    except SimulationError as err:
        if cfg.run.traceback:
            raise
        print(f"torchsph: {err}", file=sys.stderr)
        sys.exit(3)
    print(f"torchsph: {res.fluid_particles} fluid / {res.particles} particles, {res.steps} steps, "
          f"{res.frames} frames in {res.wall_s:.1f} s -> {res.outdir}")


def main() -> None:
    import hydra

    from .config import register_configs

    register_configs()
    hydra.main(config_path=str(CONF_DIR), config_name="config", version_base=None)(_app)()


if __name__ == "__main__":
    main()
