"""Command line: ``python -m ppo_jax.train [--env NAME] [--FLAG VALUE ...] [--FLAG | --no-FLAG ...]``.

Defaults come from the preset of the algorithm (``--algo``, default ppo) on the
task (``ppo_jax.presets``) in the layout ``--preset`` names: ``cpu`` (few envs, many
small updates: the soonest to the score on a CPU), ``parallel`` (thousands of envs per
update: an accelerator's layout) or ``auto`` (the default: ``parallel`` where JAX runs
on an accelerator with MJX, ``cpu`` otherwise; the run says which and why). With
``--resume RUN_DIR`` they come from that run's saved ``config.json``; flags override
them. Run with ``--help`` for every flag.

A resumed run that names a task of one's own by its path (``--env my_tasks.py:MyTask``)
imports it only when told to: pass ``--env`` with the same path, or ``--trust-task``
(a run directory is data, and importing a task runs its code; docs/TASKS.md).
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

import ppo_jax  # noqa: F401  (sets the XLA:CPU thread default before jax starts)
from ppo_jax.cli import BOOL_HELP, bool_flags, enable_compilation_cache, flag_value, make_callable


def parse(argv: Sequence[str], log: Callable[[str], None] = print):
    """Builds the :class:`TrainConfig` the command line asks for, its task's class found and its
    ``--env-kwargs`` checked against it (raises ``ValueError``); ``log`` gets the preset
    ``--preset auto`` chose and why."""
    import tyro

    import envs
    from ppo_jax.config import TrainConfig, check_task, deferred_validation
    from ppo_jax.presets import LAYOUT_CHOICES, preset

    argv, layout = _preset_flag(argv)
    argv, trust_task = _trust_flag(argv)
    resume = flag_value(argv, "--resume")
    if resume and layout is not None:
        raise ValueError(f"--preset {layout} with --resume: a resumed run keeps its saved settings; drop --preset")
    layout = layout or "auto"
    if layout not in LAYOUT_CHOICES:
        raise ValueError(f"--preset {layout}: unknown; use one of {', '.join(LAYOUT_CHOICES)}")

    def command_line(base: TrainConfig) -> TrainConfig:
        with deferred_validation():
            return tyro.cli(
                TrainConfig,
                default=base,
                args=bool_flags(TrainConfig, argv),
                description=f"{__doc__}\n{BOOL_HELP}",
                config=(tyro.conf.FlagConversionOff,),
            )

    if resume:
        cfg_path = Path(resume) / "config.json"
        if not cfg_path.exists():
            raise FileNotFoundError(
                f"--resume {resume}: no run there ({cfg_path} is missing); pass a run directory made by ppo_jax.train"
            )
        base = TrainConfig.load(cfg_path, trust_task=trust_task)
        for flag, saved in (("--env", base.env), ("--algo", base.algo)):
            given = flag_value(argv, flag)
            if given and given != saved:
                raise ValueError(
                    f"{flag} {given} differs from the resumed run's {flag[2:]} {saved!r}; drop {flag} to continue it"
                )
        if flag_value(argv, "--env"):  # the user named the run's task: they trust it
            envs.trust(base.env)
        envs.require_trusted(base.env)  # before anything is built or written
        return check_task(command_line(base).replace())  # validates, then imports the task
    env, algo = flag_value(argv, "--env") or TrainConfig.env, flag_value(argv, "--algo") or TrainConfig.algo
    envs.trust(env)  # a fresh run's task is the one the command line names
    if layout == "auto":
        layout, why, primary = _auto_layout(command_line(preset(env, algo)))
        if primary:
            log(f"preset: {layout} ({why}; --preset cpu or parallel chooses)")
    return check_task(command_line(preset(env, algo, layout)).replace())  # validates, then imports the task


def _preset_flag(argv: Sequence[str]) -> tuple[list[str], str | None]:
    """``argv`` without ``--preset L`` (or ``--preset=L``), and ``L`` (``None`` if absent)."""
    rest, layout = [], None
    it = iter(argv)
    for arg in it:
        if arg == "--preset":
            layout = next(it, "")
        elif arg.startswith("--preset="):
            layout = arg.split("=", 1)[1]
        else:
            rest.append(arg)
    return rest, layout


def _trust_flag(argv: Sequence[str]) -> tuple[list[str], bool]:
    """``argv`` without ``--trust-task`` (not a setting: it is not saved in config.json), and
    whether it was there."""
    rest = [a for a in argv if a != "--trust-task"]
    return rest, len(rest) < len(argv)


def _auto_layout(cfg) -> tuple[str, str, bool]:
    """``--preset auto``'s pick for ``cfg`` (:func:`ppo_jax.presets.choose_layout`), and
    whether this is the process that says so. Asks JAX for its platform only where there is
    a choice, and joins a multi-process launch first (``jax.distributed`` must start before
    JAX's backends)."""
    from ppo_jax.host import distributed
    from ppo_jax.presets import PARALLEL_PRESETS, choose_layout

    if cfg.env not in PARALLEL_PRESETS.get(cfg.algo, {}):  # no choice: JAX stays unstarted
        return (*choose_layout(cfg.env, cfg.algo, "cpu"), cfg.process_id in (None, 0))
    import jax

    distributed.initialize(cfg)
    return (*choose_layout(cfg.env, cfg.algo, jax.default_backend(), cfg.backend), distributed.is_primary())


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    from ppo_jax.host import distributed
    from ppo_jax.host.checkpoint import CheckpointError
    from ppo_jax.host.loop import TrainingDiverged
    from ppo_jax.host.run import train_run

    try:
        cfg = parse(argv)
    except (ValueError, FileNotFoundError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    enable_compilation_cache()
    try:
        result = train_run(cfg)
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
    except KeyboardInterrupt as err:  # saved; the loop said where (128 + the signal, as a shell reports it)
        return 128 + getattr(err, "signum", 2)
    if result.run_dir is not None and distributed.is_primary():
        print(f"run directory: {result.run_dir}")
    return 0


def _train(config, progress_fn=None, *, log=print):
    from ppo_jax.host.run import train_run

    return train_run(config, progress_fn, log=log)


if __name__ == "__main__":
    sys.exit(main())
else:
    make_callable(__name__, _train)
