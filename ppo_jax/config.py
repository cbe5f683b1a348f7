"""Training configuration: one frozen dataclass, validated on construction.

Each field declares its kind (:mod:`ppo_jax.algos.fields`: traced, static or host), which
:data:`TRACED_FIELDS`, :data:`STATIC_FIELDS` and :data:`HOST_FIELDS` are read from. ``algo``
picks the update rule (:mod:`ppo_jax.algos`); each algorithm declares the fields only it reads
(its ``ConfigFields``, a base class of :class:`TrainConfig`), its ``DEFAULTS`` (they fill the
fields left ``None``; another algorithm's stay unset) and its ``check``. Building a config
imports no task: :func:`check_task` does, as the commands and ``ppo_jax.train`` do before
anything compiles. Presets live in :mod:`ppo_jax.presets`.
"""

from __future__ import annotations

import contextlib
import contextvars
import dataclasses
import json
import math
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from ppo_jax import algos
from ppo_jax.algos.fields import (
    OptimisationFields,
    check_optimisation,
    check_positive_int,
    names_of_kind,
    need,
    setting,
)

Activation = Literal["tanh", "relu", "silu", "elu"]
Backend = Literal["auto", "mjx", "native"]
Algo = Literal[algos.names()]  # the registered algorithms (--help lists them)


@dataclass(frozen=True)
class _RunFields:
    """The first fields of :class:`TrainConfig` (``--help`` lists the fields in their order):
    the algorithm, the task, the sizes and the processes."""

    # ---- algorithm
    algo: Algo = setting("ppo", kind="static")
    """Update rule: ``ppo`` (clipped surrogate, minibatch Adam epochs), ``a2c`` (one
    RMSprop step per rollout) or ``trpo`` (natural-gradient step in a KL trust region)."""

    # ---- task
    env: str = setting("halfcheetah", kind="static")
    """Task name (see ``envs.names()``) or its Gymnasium id (``Walker2d-v5``), kept as the name."""
    backend: Backend = setting("auto", kind="static")
    """Physics of the MuJoCo tasks: ``mjx`` (MuJoCo's JAX port; runs on any device, GPUs
    included), ``native`` (MuJoCo's C engine through ``mujoco.batch``, stepped from inside
    the compiled program: several times faster on a CPU, and Gymnasium's physics exactly) or
    ``auto``: native where JAX sees only a CPU, mjx on an accelerator (a run resolves it when
    it starts, says which and why, and saves the resolved one in its ``config.json``)."""
    env_kwargs: dict[str, bool | int | float | str] = setting(kind="static", default_factory=dict)
    """Overrides of the task's constructor options: ``--env-kwargs iterations 2 terminate_when_unhealthy False``
    on the command line, ``{"iterations": 2}`` in Python."""
    episode_length: int | None = setting(None, kind="static")
    """Time limit in steps; ``None`` uses the task's Gymnasium limit."""
    seed: int = setting(0, kind="host")
    """PRNG seed: the same seed gives the same numbers on the same machine."""

    # ---- budget and sizes
    total_timesteps: int = setting(2_000_000, kind="host")
    """Env steps to train for; rounded up to whole compiled chunks."""
    num_envs: int = setting(256, kind="static")
    """Parallel environments stepped in one batch."""
    unroll_length: int | None = setting(None, kind="static")
    """Steps per environment in each rollout; batch = num_envs * unroll_length (default:
    ppo 32, a2c 5, trpo 32)."""
    num_minibatches: int | None = setting(None, kind="static")
    """Minibatches per epoch; must divide the batch (ppo 8; trpo: of the value function's
    epochs, 64; a2c takes one step on the whole batch and has none)."""
    update_epochs: int | None = setting(None, kind="static")
    """Passes over each rollout batch (ppo 4; trpo: the value function's epochs, 10)."""
    iterations_per_chunk: int = setting(10, kind="host")
    """Training iterations run by one call of the compiled chunk (host syncs in between)."""
    num_devices: int | None = setting(None, kind="host")
    """Devices of each process to split the env batch over (each of the run's devices steps
    num_envs/(its device count) envs; gradients are averaged); ``None``: as many local devices
    as divide the sizes. On a CPU, ppo_jax exposes one host device per core (see
    ``ppo_jax/__init__.py``)."""

    # ---- several processes (hosts), on jax.distributed (docs/DISTRIBUTED.md)
    coordinator_address: str | None = setting(None, kind="host")
    """``HOST:PORT`` of process 0, where the processes of a multi-process run meet (the same on
    every process); ``None``: one process, or what a cluster launcher (SLURM's ``srun``) sets."""
    num_processes: int | None = setting(None, kind="host")
    """Processes of a multi-process run (the same on every process); the env batch is split
    over all their devices. ``None``: one, or the cluster launcher's count."""
    process_id: int | None = setting(None, kind="host")
    """This process's id, 0 to num_processes-1 (process 0 writes the logs and prints);
    ``None``: one process, or the cluster launcher's id."""
    distributed_timeout: float = setting(300.0, kind="host")
    """Seconds a process waits for every process to join before it gives up with a message;
    also, up to 100, how long a silent process may go before the others count it as lost."""


#: Each algorithm's own fields (its ``ConfigFields``), bases of :class:`TrainConfig`, whose fields
#: come last base first: _RunFields's, OptimisationFields's, each algorithm's in registry order.
_ALGORITHM_FIELDS = tuple(reversed([algos.get(name).ConfigFields for name in algos.names()]))


@dataclass(frozen=True)
class TrainConfig(*_ALGORITHM_FIELDS, OptimisationFields, _RunFields):
    """One run's settings (its algorithm, task, sizes, numbers and host side); every field
    is a command-line flag of ``ppo_jax.train``."""

    # ---- networks
    normalize_observations: bool = setting(True, kind="static")
    """Keep running observation statistics and feed normalised observations."""
    policy_hidden: tuple[int, ...] = setting((64, 64), kind="static")
    """Hidden layer widths of the policy network."""
    value_hidden: tuple[int, ...] = setting((64, 64), kind="static")
    """Hidden layer widths of the value network."""
    activation: Activation = setting("tanh", kind="static")
    """Hidden activation of both networks."""
    init_log_std: float = setting(0.0, kind="static")
    """Initial log standard deviation of the Gaussian policy."""
    state_dependent_std: bool = setting(False, kind="static")
    """Let the policy network output the log-std (default: one learned vector)."""
    squash: bool = setting(False, kind="static")
    """Squash actions with tanh into the action box (default: clip Gaussian samples)."""

    # ---- evaluation, logging, checkpoints
    eval_every: int = setting(10, kind="host")
    """Evaluate the deterministic policy every this many chunks (0: only at start and end)."""
    num_eval_envs: int = setting(64, kind="host")
    """Episodes per evaluation (one per env)."""
    checkpoint_every: int = setting(0, kind="host")
    """Save a checkpoint every this many iterations (rounded up to a chunk; 0: by time only)."""
    checkpoint_minutes: float = setting(10.0, kind="host")
    """Also save when this many minutes of training passed since the last save (0: never by time).
    A run always saves at its end and when interrupted (Ctrl-C, SIGTERM)."""
    output_dir: str | None = setting("runs", kind="host")
    """Parent of the run directory; ``None`` writes nothing (notebooks)."""
    run_name: str | None = setting(None, kind="host")
    """Run directory name; default ``{env}_s{seed}_{time}``."""
    resume: str | None = setting(None, kind="host")
    """Run directory to continue from its latest checkpoint."""
    restart: bool = setting(False, kind="host")
    """With ``resume``: start that run again from iteration 0 when it has no checkpoint to
    continue from (without it such a resume is refused); its old files are kept in
    ``RUN/previous-<time>/``."""
    progress: bool = setting(True, kind="host")
    """Show a progress bar."""
    wandb: bool = setting(False, kind="host")
    """Also log to Weights & Biases (``pip install 'ppo-jax[wandb]'``; with ``WANDB_MODE=offline``
    it logs into the run directory without a network, for ``wandb sync`` later)."""
    wandb_project: str = setting("ppo_jax", kind="host")
    """The Weights & Biases project of ``--wandb``."""

    def __post_init__(self) -> None:
        # A Gymnasium id of a task (Walker2d-v5) becomes its name, so that config.json, presets
        # and logs name each task one way; an unknown name is left for the validation to refuse.
        with contextlib.suppress(ValueError):
            object.__setattr__(self, "env", canonical_task(self.env))
        _resolve_algorithm_defaults(self)
        if _VALIDATING.get():
            _validate(self)

    # ---- derived sizes
    @property
    def batch_size(self) -> int:
        """Transitions per iteration (``num_envs * unroll_length``)."""
        return self.num_envs * self.unroll_length

    @property
    def minibatch_size(self) -> int:
        """Transitions per gradient step (the whole batch where there are no minibatches)."""
        return self.batch_size // (self.num_minibatches or 1)

    @property
    def num_chunks(self) -> int:
        """Compiled chunks needed to reach ``total_timesteps``."""
        return max(1, math.ceil(self.total_timesteps / (self.batch_size * self.iterations_per_chunk)))

    @property
    def num_iterations(self) -> int:
        return self.num_chunks * self.iterations_per_chunk

    @property
    def steps_per_chunk(self) -> int:
        return self.batch_size * self.iterations_per_chunk

    def replace(self, **changes: Any) -> TrainConfig:
        """A copy with ``changes`` applied (and validated). A change of ``algo`` also moves every
        setting still at the old algorithm's default to the new one's (a value of one's own stays)."""
        if changes.get("algo", self.algo) != self.algo and self.algo in algos.names():
            for name, default in algos.get(self.algo).DEFAULTS.items():
                if name not in changes and getattr(self, name) == default:
                    changes[name] = None
        return dataclasses.replace(self, **changes)

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), indent=2, sort_keys=True)

    @classmethod
    def from_json(cls, text: str, *, trust_task: bool = False) -> TrainConfig:
        """The config saved as ``text`` (a run's config.json, a sweep's base). A saved config does not
        trust a task named by its path (``dir/file.py:Class``; ``envs.distrust``) unless ``trust_task``
        or this process trusted that path already (``envs.trust``, ``--env PATH``): nothing imports
        it (:func:`check_task`, ``envs.make``) until then."""
        import envs

        data = json.loads(text)
        if not isinstance(data, dict):
            raise ValueError(f"a config is a JSON object of settings, not {type(data).__name__} {text.strip()[:40]!r}")
        known = {f.name: f for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - set(known))
        if unknown:
            raise ValueError(f"config has unknown fields {unknown}; known fields: {sorted(known)}")
        for name in ("policy_hidden", "value_hidden"):
            if name in data:
                data[name] = tuple(data[name])
        if isinstance(data.get("env"), str):  # before the config is built: its validation must not import
            (envs.trust if trust_task else envs.distrust)(data["env"])
        return cls(**data)

    @classmethod
    def load(cls, path: str | Path, *, trust_task: bool = False) -> TrainConfig:
        """:meth:`from_json` of the file ``path``; raises ``ValueError`` naming the file for one
        that is not a config (not JSON, not an object, unknown fields, values of the wrong kind)."""
        try:
            return cls.from_json(Path(path).read_text(), trust_task=trust_task)
        except (ValueError, TypeError) as err:
            raise ValueError(f"{path}: {err}") from err


#: The traced fields: numbers in the train state (each algorithm's ``TracedParams`` holds those it
#: reads; ``anneal_lr`` as ``anneal_iterations``), which a resumed run takes new values of.
TRACED_FIELDS = names_of_kind(TrainConfig, "traced")
#: The fields compiled into the program: a resumed run may not change them.
STATIC_FIELDS = names_of_kind(TrainConfig, "static")
#: The host-side fields, which never enter the compiled program.
HOST_FIELDS = names_of_kind(TrainConfig, "host")


# On import: an algorithm whose fields, defaults or traced numbers disagree with the config's is refused.
algos.check_declarations(
    TrainConfig, {*_RunFields.__annotations__, *OptimisationFields.__annotations__, *TrainConfig.__annotations__}
)


def _resolve_algorithm_defaults(c: TrainConfig) -> None:
    """Fills the unset (``None``) settings of ``c.algo`` with that algorithm's defaults."""
    if c.algo not in algos.names():
        return  # an unknown algorithm; validation names the known ones
    for name, default in algos.get(c.algo).DEFAULTS.items():
        if getattr(c, name) is None:
            object.__setattr__(c, name, default)


#: Whether a config validates itself when built (off inside :func:`deferred_validation`,
#: for this thread or task only).
_VALIDATING: contextvars.ContextVar[bool] = contextvars.ContextVar("ppo_jax_validating", default=True)


@contextlib.contextmanager
def deferred_validation() -> Iterator[None]:
    """Builds configs without validating them (the CLI validates once parsing is done,
    so that its errors are ours, not the parser's)."""
    token = _VALIDATING.set(False)
    try:
        yield
    finally:
        _VALIDATING.reset(token)


def _divisor_near(n: int, target: int) -> int:
    """The divisor of ``n`` closest to ``target`` (ties: the larger)."""
    divisors = [d for d in range(1, n + 1) if n % d == 0]
    return min(divisors, key=lambda d: (abs(d - target), -d))


def canonical_task(env: str) -> str:
    """The registered task that ``env`` names (``envs.canonical``: a name, a Gymnasium id such as
    ``Walker2d-v5``, or a task's path); raises ``ValueError`` naming the closest for unknown ones."""
    import envs

    return envs.canonical(env)


def _validate(c: TrainConfig) -> None:
    """Raises ``ValueError`` naming the field, the value and what would work. The task's
    class is not imported here (:func:`check_task`)."""
    _check_finite(c)
    _check_algorithm(c)
    _check_sizes(c)
    _check_launch(c)
    algos.get(c.algo).check(c)  # before the shared numbers: an algorithm's own message goes first
    check_optimisation(c)
    _check_host(c)
    _check_task_name(c)


def _check_finite(c: TrainConfig) -> None:
    """nan and inf pass every comparison of the checks, or pass none."""
    for f in dataclasses.fields(c):
        value = getattr(c, f.name)
        if isinstance(value, float) and not math.isfinite(value) and not (f.name == "reward_clip" and value > 0):
            raise ValueError(f"{f.name}={value!r} must be a finite number (reward_clip alone takes inf)")


def _check_algorithm(c: TrainConfig) -> None:
    """A registered ``algo``, and no setting that only other algorithms read."""
    own = algos.get(c.algo).DEFAULTS  # refuses an unknown one, naming the known ones
    defaults = {name: algos.get(name).DEFAULTS for name in algos.names()}
    for name in sorted({k for d in defaults.values() for k in d} - set(own)):
        if getattr(c, name) is not None:
            users = [a for a, d in defaults.items() if name in d]
            raise ValueError(
                f"{name}={getattr(c, name)!r} is a setting of {' and '.join(users)}, not of algo={c.algo!r}; "
                f"drop it, or use --algo {users[0]}"
            )


def _check_sizes(c: TrainConfig) -> None:
    """The batch, its minibatches and devices, the networks and the episodes."""
    for name in ("num_envs", "unroll_length", "iterations_per_chunk", "num_eval_envs", "total_timesteps"):
        check_positive_int(c, name)
    for name in ("num_minibatches", "update_epochs"):  # None where the algorithm has none
        if getattr(c, name) is not None:
            check_positive_int(c, name)
    need(
        c.num_devices is None or (isinstance(c.num_devices, int) and c.num_devices >= 1),
        f"num_devices={c.num_devices!r} must be a positive integer or None (every local device)",
    )
    if c.num_minibatches is not None and c.batch_size % c.num_minibatches:
        good_envs = max(c.num_minibatches, round(c.num_envs / c.num_minibatches) * c.num_minibatches)
        raise ValueError(
            f"batch num_envs*unroll_length={c.num_envs}*{c.unroll_length}={c.batch_size} is not divisible by "
            f"num_minibatches={c.num_minibatches}; try num_minibatches={_divisor_near(c.batch_size, c.num_minibatches)} "
            f"or num_envs={good_envs}"
        )
    if c.num_devices is not None and (c.num_envs % c.num_devices or c.minibatch_size % c.num_devices):
        raise ValueError(
            f"num_devices={c.num_devices} must divide num_envs={c.num_envs} and the minibatch size "
            f"{c.minibatch_size} (num_envs*unroll_length/num_minibatches); change num_envs or num_devices"
        )
    for name, sizes in (("policy_hidden", c.policy_hidden), ("value_hidden", c.value_hidden)):
        widths = all(isinstance(s, int) and s >= 1 for s in sizes)
        need(widths, f"{name}={sizes!r} must be positive layer widths, e.g. (64, 64)")
    need(c.episode_length is None or c.episode_length >= 1, f"episode_length={c.episode_length} must be >= 1 or None")
    need(
        c.minibatch_size >= 2 or not c.normalize_advantages,
        f"minibatch_size={c.minibatch_size} is too small to normalise advantages; lower num_minibatches={c.num_minibatches}"
        " or set normalize_advantages=False",
    )


def _check_host(c: TrainConfig) -> None:
    """Resuming, evaluation and checkpoints."""
    need(
        not c.restart or c.resume is not None, "restart=True starts a resumed run again; pass it with --resume RUN_DIR"
    )
    for name in ("eval_every", "checkpoint_every"):
        value = getattr(c, name)
        need(isinstance(value, int) and value >= 0, f"{name}={value!r} must be an integer >= 0")
    need(
        c.checkpoint_minutes >= 0 and math.isfinite(c.checkpoint_minutes),
        f"checkpoint_minutes={c.checkpoint_minutes!r} must be >= 0 (0: no time-based checkpoints), e.g. 10",
    )


def _check_task_name(c: TrainConfig) -> None:
    """The task's name and the physics backend, from the registry alone (nothing is imported)."""
    import envs

    try:
        envs.canonical(c.env)
    except ValueError as err:
        raise ValueError(f"env={c.env!r}: {err}") from None
    envs.check_backend(c.backend)
    need(
        c.backend != "mjx" or c.env_kwargs.get("threads") is None,
        "env_kwargs threads is an option of the native backend; use --backend native (or auto on a CPU) or drop it",
    )
    need(
        c.num_devices in (None, devices_per_process(c)),
        f"num_devices={c.num_devices} with backend='native': the native backend steps every env from one "
        "device with a threaded mujoco.batch (which uses every core); drop --num-devices or use 1",
    )


def check_task(c: TrainConfig) -> TrainConfig:
    """``c``, once its task's class is found (imported: a task's file or module, MuJoCo) and takes
    ``c.env_kwargs``; raises ``ValueError`` otherwise. The commands and ``ppo_jax.train`` call it
    before anything compiles; an untrusted task path is left to ``envs.make``, which refuses it."""
    import envs

    if not envs.is_trusted(c.env):
        return c
    try:
        envs.get_class(c.env)
    except ValueError as err:
        raise ValueError(f"env={c.env!r}: {err}") from None
    try:
        envs.check_options(c.env, c.env_kwargs)
    except ValueError as err:
        raise ValueError(f"env_kwargs {c.env_kwargs}: {err}") from None
    return c


def _check_launch(c: TrainConfig) -> None:
    """The multi-process settings (:mod:`ppo_jax.host.distributed`)."""
    if c.num_processes is not None and (not isinstance(c.num_processes, int) or c.num_processes < 1):
        raise ValueError(f"num_processes={c.num_processes!r} must be a positive integer, e.g. 2")
    n, i = c.num_processes, c.process_id
    if i is not None and (not isinstance(i, int) or i < 0 or (n and i >= n)):
        top = f"0 to {n - 1}" if n else "0 to num_processes-1"
        raise ValueError(
            f"process_id={i!r} is out of range"
            + (f" for num_processes={n}" if n else "")
            + f"; give each process its own id from {top}"
        )
    if c.coordinator_address is not None:
        host, _, port = c.coordinator_address.rpartition(":")
        if not host or not port.isdigit() or not 0 < int(port) < 65536:
            raise ValueError(
                f"coordinator_address={c.coordinator_address!r} must be HOST:PORT, process 0's address and a "
                "free port, e.g. 10.0.0.1:12345 (127.0.0.1:12345 on one machine)"
            )
    if not (c.distributed_timeout > 0 and math.isfinite(c.distributed_timeout)):
        raise ValueError(f"distributed_timeout={c.distributed_timeout!r} must be > 0 seconds, e.g. 300")
    if c.num_processes and c.num_processes > 1 and devices_per_process(c) is not None:
        check_device_split(c, c.num_processes, devices_per_process(c))


def devices_per_process(c: TrainConfig) -> int | None:
    """The devices each process splits its envs over where the settings fix it: one on the native
    backend (its threaded mujoco.batch uses the cores), else ``num_devices`` (``None``: any)."""
    return 1 if c.backend == "native" else c.num_devices


def check_device_split(c: TrainConfig, processes: int, per_process: int) -> None:
    """Refuses ``processes x per_process`` devices that do not divide the env batch and each
    minibatch (here for given settings; again by the trainer for detected ones)."""
    n = processes * per_process
    if c.num_envs % n or c.minibatch_size % n:
        raise ValueError(
            f"{processes} processes x {per_process} device(s) = {n} devices must divide num_envs={c.num_envs} "
            f"and the minibatch size {c.minibatch_size}; change num_envs, num_devices or num_processes"
        )
