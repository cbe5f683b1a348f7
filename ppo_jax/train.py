"""Command line: ``python -m ppo_jax.train [--env NAME] [--FLAG VALUE ...] [--FLAG | --no-FLAG ...]``.

Defaults come from the preset of the algorithm (``--algo``, default ppo) on the
task (``ppo_jax.presets.PRESETS``), or, with
``--resume RUN_DIR``, from that run's saved ``config.json``; flags override
them. Run with ``--help`` for every flag.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Sequence
from pathlib import Path

import ppo_jax  # noqa: F401  (sets the XLA:CPU thread default before jax starts)
from ppo_jax.cli import BOOL_HELP, bool_flags, enable_compilation_cache, flag_value, make_callable


def parse(argv: Sequence[str]):
    """Builds the :class:`TrainConfig` the command line asks for (raises ``ValueError``)."""
    import tyro

    from ppo_jax.config import TrainConfig, deferred_validation
    from ppo_jax.presets import preset

    resume = flag_value(argv, "--resume")
    if resume:
        cfg_path = Path(resume) / "config.json"
        if not cfg_path.exists():
            raise FileNotFoundError(
                f"--resume {resume}: no run there ({cfg_path} is missing); pass a run directory made by ppo_jax.train"
            )
        base = TrainConfig.load(cfg_path)
        for flag, saved in (("--env", base.env), ("--algo", base.algo)):
            given = flag_value(argv, flag)
            if given and given != saved:
                raise ValueError(
                    f"{flag} {given} differs from the resumed run's {flag[2:]} {saved!r}; drop {flag} to continue it"
                )
    else:
        base = preset(flag_value(argv, "--env") or TrainConfig.env, algo=flag_value(argv, "--algo") or TrainConfig.algo)
    with deferred_validation():
        cfg = tyro.cli(
            TrainConfig,
            default=base,
            args=bool_flags(TrainConfig, argv),
            description=f"{__doc__}\n{BOOL_HELP}",
            config=(tyro.conf.FlagConversionOff,),
        )
    return cfg.replace()  # validates


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    from ppo_jax.host import distributed
    from ppo_jax.host.checkpoint import CheckpointError
    from ppo_jax.host.loop import TrainingDiverged
    from ppo_jax.host.run import run

    try:
        cfg = parse(argv)
    except (ValueError, FileNotFoundError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    enable_compilation_cache()
    try:
        result = run(cfg)
    except (ValueError, FileNotFoundError, FileExistsError, CheckpointError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except TrainingDiverged as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    except distributed.ProcessLost as err:
        print(f"error: {err}", file=sys.stderr, flush=True)
        sys.stdout.flush()
        # jax.distributed's shutdown would wait for the lost process until its heartbeat
        # times out (about 100 s) and then abort; there is nothing left to wait for.
        os._exit(1)
    except KeyboardInterrupt as err:  # saved; the runner said where (128 + the signal, as a shell reports it)
        return 128 + getattr(err, "signum", 2)
    if result.run_dir is not None and distributed.is_primary():
        print(f"run directory: {result.run_dir}")
    return 0


def _train(config, progress_fn=None, *, log=print):
    from ppo_jax.host.run import run

    return run(config, progress_fn, log=log)


if __name__ == "__main__":
    sys.exit(main())
else:
    make_callable(__name__, _train)
