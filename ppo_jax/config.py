"""Training configuration: one frozen dataclass, validated on construction.

Fields fall in two groups:

- **static** fields fix the shapes of the compiled program (number of envs,
  unroll length, minibatches, epochs, network sizes, chunk length). Changing
  one compiles a new program.
- **traced** fields (:data:`TRACED_FIELDS`) are numbers that enter the
  compiled program as arrays in the train state (learning rate, clip range,
  coefficients, gamma, lambda, ...). One compiled program serves every value,
  so sweeps ``jax.vmap`` over them without recompiling.

A third group, :data:`HOST_FIELDS`, never enters the compiled program
(the budget, evaluation, logging, checkpoints, the run directory).

``algo`` picks the update rule (:mod:`ppo_jax.algos`). Settings whose default
depends on the algorithm are ``None`` in the class and take the algorithm's
default when the config is built (each algorithm's ``DEFAULTS``); a setting
that only another algorithm reads must stay unset.

Building a config imports no task: :func:`check_task` finds the task's class and checks
``env_kwargs`` against it, as the commands and ``ppo_jax.train`` do before anything compiles.

Per-(algorithm, task) presets live in :mod:`ppo_jax.presets`.
"""

from __future__ import annotations

import contextlib
import contextvars
import dataclasses
import json
import math
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

Activation = Literal["tanh", "relu", "silu", "elu"]
Backend = Literal["auto", "mjx", "native"]
Algo = Literal["ppo", "a2c", "trpo"]

#: Fields that become arrays in the train state (each algorithm's ``TracedParams``
#: holds those it reads); a resumed run takes their new values. (``anneal_lr`` enters
#: as the traced ``anneal_iterations``.)
TRACED_FIELDS = (
    "learning_rate",
    "anneal_lr",
    "gamma",
    "gae_lambda",
    "reward_scale",
    "reward_clip",
    "clip_eps",
    "vf_coef",
    "ent_coef",
    "max_grad_norm",
    "target_kl",
    "rmsprop_alpha",
    "cg_damping",
    "line_search_shrink",
)


@dataclass(frozen=True)
class TrainConfig:
    """One run's settings (its algorithm, task, sizes, numbers and host side); every field
    is a command-line flag of ``ppo_jax.train``."""

    # ---- algorithm
    algo: Algo = "ppo"
    """Update rule: ``ppo`` (clipped surrogate, minibatch Adam epochs), ``a2c`` (one
    RMSprop step per rollout) or ``trpo`` (natural-gradient step in a KL trust region)."""

    # ---- task
    env: str = "halfcheetah"
    """Task name (see ``envs.names()``) or its Gymnasium id (``Walker2d-v5``), kept as the name."""
    backend: Backend = "auto"
    """Physics of the MuJoCo tasks: ``mjx`` (MuJoCo's JAX port; runs on any device, GPUs
    included), ``native`` (MuJoCo's C engine through ``mujoco.batch``, stepped from inside
    the compiled program: several times faster on a CPU, and Gymnasium's physics exactly) or
    ``auto``: native where JAX sees only a CPU, mjx on an accelerator (a run resolves it when
    it starts, says which and why, and saves the resolved one in its ``config.json``)."""
    env_kwargs: dict[str, bool | int | float | str] = field(default_factory=dict)
    """Overrides of the task's constructor options: ``--env-kwargs iterations 2 terminate_when_unhealthy False``
    on the command line, ``{"iterations": 2}`` in Python."""
    episode_length: int | None = None
    """Time limit in steps; ``None`` uses the task's Gymnasium limit."""
    seed: int = 0
    """PRNG seed: the same seed gives the same numbers on the same machine."""

    # ---- sizes (static: they shape the compiled program)
    total_timesteps: int = 2_000_000
    """Env steps to train for; rounded up to whole compiled chunks."""
    num_envs: int = 256
    """Parallel environments stepped in one batch."""
    unroll_length: int | None = None
    """Steps per environment in each rollout; batch = num_envs * unroll_length (default:
    ppo 32, a2c 5, trpo 32)."""
    num_minibatches: int | None = None
    """Minibatches per epoch; must divide the batch (ppo 8; trpo: of the value function's
    epochs, 64; a2c takes one step on the whole batch and has none)."""
    update_epochs: int | None = None
    """Passes over each rollout batch (ppo 4; trpo: the value function's epochs, 10)."""
    iterations_per_chunk: int = 10
    """Training iterations run by one call of the compiled chunk (host syncs in between)."""
    num_devices: int | None = None
    """Devices of each process to split the env batch over (each of the run's devices steps
    num_envs/(its device count) envs; gradients are averaged); ``None``: as many local devices
    as divide the sizes. On a CPU, ppo_jax exposes one host device per core (see
    ``ppo_jax/__init__.py``)."""

    # ---- several processes (hosts), on jax.distributed (docs/DISTRIBUTED.md)
    coordinator_address: str | None = None
    """``HOST:PORT`` of process 0, where the processes of a multi-process run meet (the same on
    every process); ``None``: one process, or what a cluster launcher (SLURM's ``srun``) sets."""
    num_processes: int | None = None
    """Processes of a multi-process run (the same on every process); the env batch is split
    over all their devices. ``None``: one, or the cluster launcher's count."""
    process_id: int | None = None
    """This process's id, 0 to num_processes-1 (process 0 writes the logs and prints);
    ``None``: one process, or the cluster launcher's id."""
    distributed_timeout: float = 300.0
    """Seconds a process waits for every process to join before it gives up with a message;
    also, up to 100, how long a silent process may go before the others count it as lost."""

    # ---- optimisation (traced: one compiled program serves every value)
    learning_rate: float | None = None
    """Step size of the optimiser: ppo Adam 3e-4, a2c RMSprop 7e-4, trpo the value
    function's Adam 1e-3 (the policy's step is set by ``target_kl``)."""
    anneal_lr: bool = False
    """Decay the learning rate linearly to zero over ``total_timesteps``."""
    gamma: float = 0.99
    """Discount factor."""
    gae_lambda: float | None = None
    """GAE lambda (ppo 0.95, a2c 1.0, trpo 0.95)."""
    normalize_advantages: bool | None = None
    """Normalise advantages (ppo: within each minibatch; a2c, trpo: over the batch);
    default on, off for a2c."""
    reward_scale: float = 1.0
    """Rewards are multiplied by this before GAE (after ``normalize_rewards``)."""
    normalize_rewards: bool = False
    """Divide rewards by the running standard deviation of the discounted return (Gymnasium's
    ``NormalizeReward``, SB3's ``VecNormalize``), so value targets are of order one."""
    reward_clip: float = 10.0
    """With ``normalize_rewards``: clip each normalised reward to ``[-reward_clip, reward_clip]``
    (SB3's ``VecNormalize(clip_reward=10.0)``; ``inf``: no clipping, as Gymnasium's
    ``NormalizeReward``)."""
    vf_coef: float | None = None
    """ppo, a2c: weight c1 of the value loss (0.5)."""
    ent_coef: float | None = None
    """ppo, a2c: weight c2 of the entropy bonus (0.0)."""
    max_grad_norm: float | None = None
    """ppo, a2c: global-norm gradient clipping threshold (0.5)."""
    target_kl: float | None = None
    """ppo: stop the iteration's remaining epochs once an epoch's mean approx. KL exceeds
    this (default: never); trpo: the KL bound of the policy step (0.01)."""
    clip_eps: float | None = None
    """ppo: ratio clip range (and value clip range when ``clip_value``), 0.2."""
    clip_value: bool | None = None
    """ppo: clip the value update around the rollout's value predictions (off)."""
    adam_eps: float | None = None
    """ppo, trpo: Adam epsilon (1e-5)."""
    rmsprop_alpha: float | None = None
    """a2c: RMSprop's smoothing constant (0.99)."""
    rmsprop_eps: float | None = None
    """a2c: RMSprop epsilon, added to the root of the mean square (1e-5)."""
    cg_max_steps: int | None = None
    """trpo: conjugate-gradient steps toward the natural gradient (15)."""
    cg_damping: float | None = None
    """trpo: damping added to the Fisher matrix (0.1)."""
    line_search_shrink: float | None = None
    """trpo: factor the step shrinks by at each line-search try (0.8)."""
    line_search_steps: int | None = None
    """trpo: line-search tries before the step is rejected (10)."""
    kl_reduction: Literal["mean", "sum"] | None = None
    """trpo: how the trust region's KL (a mean over the samples) treats the action dimensions:
    ``mean`` averages over them too (sb3-contrib's: the Gaussian's KL divided by the action
    size), ``sum`` sums them (the TRPO paper's: the whole Gaussian's KL); default ``mean``."""

    # ---- networks
    normalize_observations: bool = True
    """Keep running observation statistics and feed normalised observations."""
    policy_hidden: tuple[int, ...] = (64, 64)
    """Hidden layer widths of the policy network."""
    value_hidden: tuple[int, ...] = (64, 64)
    """Hidden layer widths of the value network."""
    activation: Activation = "tanh"
    """Hidden activation of both networks."""
    init_log_std: float = 0.0
    """Initial log standard deviation of the Gaussian policy."""
    state_dependent_std: bool = False
    """Let the policy network output the log-std (default: one learned vector)."""
    squash: bool = False
    """Squash actions with tanh into the action box (default: clip Gaussian samples)."""

    # ---- evaluation, logging, checkpoints (host side; never recompile the chunk)
    eval_every: int = 10
    """Evaluate the deterministic policy every this many chunks (0: only at start and end)."""
    num_eval_envs: int = 64
    """Episodes per evaluation (one per env)."""
    checkpoint_every: int = 0
    """Save a checkpoint every this many iterations (rounded up to a chunk; 0: by time only)."""
    checkpoint_minutes: float = 10.0
    """Also save when this many minutes of training passed since the last save (0: never by time).
    A run always saves at its end and when interrupted (Ctrl-C, SIGTERM)."""
    output_dir: str | None = "runs"
    """Parent of the run directory; ``None`` writes nothing (notebooks)."""
    run_name: str | None = None
    """Run directory name; default ``{env}_s{seed}_{time}``."""
    resume: str | None = None
    """Run directory to continue from its latest checkpoint."""
    restart: bool = False
    """With ``resume``: start that run again from iteration 0 when it has no checkpoint to
    continue from (without it such a resume is refused); its old files are kept in
    ``RUN/previous-<time>/``."""
    progress: bool = True
    """Show a progress bar."""
    wandb: bool = False
    """Also log to Weights & Biases (``pip install 'ppo-jax[wandb]'``; with ``WANDB_MODE=offline``
    it logs into the run directory without a network, for ``wandb sync`` later)."""
    wandb_project: str = "ppo_jax"
    """The Weights & Biases project of ``--wandb``."""

    def __post_init__(self) -> None:
        _canonical_task(self)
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
        """A copy with ``changes`` applied (and validated).

        A change of ``algo`` also moves every setting still at the old algorithm's
        default to the new algorithm's default (a setting given a value of its own keeps it).
        """
        settings = _algorithm_settings()
        if changes.get("algo", self.algo) != self.algo and self.algo in settings:
            for name, default in settings[self.algo].items():
                if name not in changes and getattr(self, name) == default:
                    changes[name] = None
        return dataclasses.replace(self, **changes)

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), indent=2, sort_keys=True)

    @classmethod
    def from_json(cls, text: str, *, trust_task: bool = False) -> TrainConfig:
        """The config saved as ``text`` (a run's config.json, a sweep's base). A task named by its
        path (``dir/file.py:Class``) is not imported: a saved config does not trust its task
        (``envs.distrust``) unless ``trust_task``, or unless this process trusted that path
        already (``envs.trust``, ``--env PATH``); nothing imports it (:func:`check_task`,
        ``envs.make``) until then."""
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


#: Host-side fields: they never enter the compiled program's numbers (budget, seed of a
#: fresh run, chunk length, device count, evaluation, logging, checkpoints).
HOST_FIELDS = (
    "total_timesteps",
    "seed",
    "iterations_per_chunk",
    "num_devices",
    "coordinator_address",
    "num_processes",
    "process_id",
    "distributed_timeout",
    "eval_every",
    "num_eval_envs",
    "checkpoint_every",
    "checkpoint_minutes",
    "output_dir",
    "run_name",
    "resume",
    "restart",
    "progress",
    "wandb",
    "wandb_project",
)

#: The fields compiled into the program (every field neither traced nor host-side):
#: a resumed run may not change them.
STATIC_FIELDS = tuple(
    f.name for f in dataclasses.fields(TrainConfig) if f.name not in TRACED_FIELDS and f.name not in HOST_FIELDS
)


def _algorithm_settings() -> dict[str, dict[str, Any]]:
    """``{algo: {field: default}}``: the settings each algorithm reads whose default is its own."""
    from ppo_jax import algos

    return {name: algos.get(name).DEFAULTS for name in algos.names()}


def _resolve_algorithm_defaults(c: TrainConfig) -> None:
    """Fills the unset (``None``) settings of ``c.algo`` with that algorithm's defaults."""
    settings = _algorithm_settings().get(c.algo)
    if settings is None:
        return  # an unknown algorithm; validation names the known ones
    for name, default in settings.items():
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


def _canonical_task(c: TrainConfig) -> None:
    """``env`` as the registered task's name where it is a Gymnasium id of one (``Walker2d-v5``
    becomes ``walker2d``), so that the run's config.json, presets and logs name the task one way;
    an unknown name is left for the validation to refuse."""
    import envs

    try:
        object.__setattr__(c, "env", envs.canonical(c.env))
    except ValueError:
        pass


def _validate(c: TrainConfig) -> None:
    """Raises ``ValueError`` naming the field, the value and what would work."""

    def need(ok: bool, msg: str) -> None:
        if not ok:
            raise ValueError(msg)

    for f in dataclasses.fields(c):  # nan and inf pass every comparison below, or pass none
        value = getattr(c, f.name)
        if isinstance(value, float) and not math.isfinite(value) and not (f.name == "reward_clip" and value > 0):
            raise ValueError(f"{f.name}={value!r} must be a finite number (reward_clip alone takes inf)")

    settings = _algorithm_settings()
    need(c.algo in settings, f"algo={c.algo!r} is not an algorithm; available: {', '.join(settings)}")
    own = settings[c.algo]
    for name in sorted({k for s in settings.values() for k in s} - set(own)):
        if getattr(c, name) is not None:
            users = [a for a, s in settings.items() if name in s]
            raise ValueError(
                f"{name}={getattr(c, name)!r} is a setting of {' and '.join(users)}, not of algo={c.algo!r}; "
                f"drop it, or use --algo {users[0]}"
            )
    for name in ("num_envs", "unroll_length", "iterations_per_chunk", "num_eval_envs", "total_timesteps"):
        value = getattr(c, name)
        need(isinstance(value, int) and value >= 1, f"{name}={value!r} must be a positive integer")
    for name in ("num_minibatches", "update_epochs", "cg_max_steps", "line_search_steps"):
        value = getattr(c, name)
        if name in own:
            need(isinstance(value, int) and value >= 1, f"{name}={value!r} must be a positive integer")
    need(
        not c.restart or c.resume is not None, "restart=True starts a resumed run again; pass it with --resume RUN_DIR"
    )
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
    _validate_launch(c)
    for name in ("eval_every", "checkpoint_every"):
        value = getattr(c, name)
        need(isinstance(value, int) and value >= 0, f"{name}={value!r} must be an integer >= 0")
    need(
        c.checkpoint_minutes >= 0 and math.isfinite(c.checkpoint_minutes),
        f"checkpoint_minutes={c.checkpoint_minutes!r} must be >= 0 (0: no time-based checkpoints), e.g. 10",
    )
    need(c.learning_rate > 0, f"learning_rate={c.learning_rate} must be > 0, e.g. 3e-4")
    need(0.0 <= c.gamma <= 1.0, f"gamma={c.gamma} must be in [0, 1], e.g. 0.99")
    need(0.0 <= c.gae_lambda <= 1.0, f"gae_lambda={c.gae_lambda} must be in [0, 1], e.g. 0.95")
    for name, example in {"clip_eps": 0.2, "max_grad_norm": 0.5, "adam_eps": 1e-5, "rmsprop_eps": 1e-5}.items():
        if name in own:
            need(getattr(c, name) > 0, f"{name}={getattr(c, name)} must be > 0, e.g. {example}")
    for name in ("vf_coef", "ent_coef", "cg_damping"):
        if name in own:
            need(getattr(c, name) >= 0, f"{name}={getattr(c, name)} must be >= 0, e.g. {own[name]}")
    for name in ("rmsprop_alpha", "line_search_shrink"):
        if name in own:
            need(0 < getattr(c, name) < 1, f"{name}={getattr(c, name)} must be in (0, 1), e.g. {own[name]}")
    if c.algo == "trpo":
        need(
            c.target_kl is not None and c.target_kl > 0,
            f"target_kl={c.target_kl} is TRPO's KL bound and must be > 0, e.g. 0.01",
        )
        need(
            c.kl_reduction in ("mean", "sum"),
            f"kl_reduction={c.kl_reduction!r} must be 'mean' (sb3-contrib's: the KL averaged over the action "
            "dimensions too) or 'sum' (the TRPO paper's: summed over them)",
        )
    else:
        need(c.target_kl is None or c.target_kl > 0, f"target_kl={c.target_kl} must be > 0 (e.g. 0.02) or None")
    need(c.reward_scale > 0, f"reward_scale={c.reward_scale} must be > 0, e.g. 1.0")
    need(c.reward_clip > 0, f"reward_clip={c.reward_clip} must be > 0 (inf: no clipping), e.g. 10")
    for name in ("policy_hidden", "value_hidden"):
        sizes = getattr(c, name)
        need(
            all(isinstance(s, int) and s >= 1 for s in sizes),
            f"{name}={sizes!r} must be positive layer widths, e.g. (64, 64)",
        )
    need(c.episode_length is None or c.episode_length >= 1, f"episode_length={c.episode_length} must be >= 1 or None")
    need(
        c.minibatch_size >= 2 or not c.normalize_advantages,
        f"minibatch_size={c.minibatch_size} is too small to normalise advantages; lower num_minibatches={c.num_minibatches}"
        " or set normalize_advantages=False",
    )
    # The registry lists the tasks; import lazily so config stays cheap.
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
        c.backend != "native" or c.num_devices in (None, 1),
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


def _validate_launch(c: TrainConfig) -> None:
    """The multi-process settings (:mod:`ppo_jax.host.distributed`)."""
    if c.num_processes is not None and (not isinstance(c.num_processes, int) or c.num_processes < 1):
        raise ValueError(f"num_processes={c.num_processes!r} must be a positive integer, e.g. 2")
    if c.process_id is not None:
        top = f"0 to {c.num_processes - 1}" if c.num_processes else "0 to num_processes-1"
        if (
            not isinstance(c.process_id, int)
            or c.process_id < 0
            or (c.num_processes and c.process_id >= c.num_processes)
        ):
            raise ValueError(
                f"process_id={c.process_id!r} is out of range"
                + (f" for num_processes={c.num_processes}" if c.num_processes else "")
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
    per_process = 1 if c.backend == "native" else c.num_devices
    if c.num_processes and c.num_processes > 1 and per_process is not None:
        check_device_split(c, c.num_processes, per_process)


def check_device_split(c: TrainConfig, processes: int, per_process: int) -> None:
    """Refuses ``processes x per_process`` devices that do not divide the env batch and each
    minibatch (here for given settings; again by the trainer for detected ones)."""
    n = processes * per_process
    if c.num_envs % n or c.minibatch_size % n:
        raise ValueError(
            f"{processes} processes x {per_process} device(s) = {n} devices must divide num_envs={c.num_envs} "
            f"and the minibatch size {c.minibatch_size}; change num_envs, num_devices or num_processes"
        )
