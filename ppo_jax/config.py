"""Training configuration: one frozen dataclass, validated on construction.

Fields fall in two groups (see DESIGN.md, invariant 1):

- **static** fields fix the shapes of the compiled program (number of envs,
  unroll length, minibatches, epochs, network sizes, chunk length). Changing
  one compiles a new program.
- **traced** fields (:data:`TRACED_FIELDS`) are numbers that enter the
  compiled program as arrays in the train state (learning rate, clip range,
  coefficients, gamma, lambda, ...). One compiled program serves every value,
  so sweeps ``jax.vmap`` over them without recompiling.

Per-task presets live in :data:`PRESETS`; :func:`preset` builds a config
from one.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

Activation = Literal["tanh", "relu", "silu", "elu"]
Backend = Literal["mjx", "native"]

#: Fields that become arrays in the train state (see :class:`ppo_jax.algos.ppo.Hyperparams`).
TRACED_FIELDS = (
    "learning_rate",
    "gamma",
    "gae_lambda",
    "clip_eps",
    "vf_coef",
    "ent_coef",
    "max_grad_norm",
    "target_kl",
    "reward_scale",
)


@dataclass(frozen=True)
class TrainConfig:
    """PPO on a batched task; every field is a command-line flag of ``ppo_jax.train``."""

    # ---- task
    env: str = "halfcheetah"
    """Task name (see ``envs.names()``)."""
    backend: Backend = "mjx"
    """Physics of the MuJoCo tasks: ``mjx`` (MuJoCo's JAX port; runs on any device, GPUs
    included) or ``native`` (MuJoCo's C engine through ``mujoco.batch``, stepped from inside
    the compiled program: several times faster on a CPU, and Gymnasium's physics exactly)."""
    env_kwargs: dict[str, int | float | str] = field(default_factory=dict)
    """Overrides of the task's constructor options, e.g. ``{"iterations": 2}``."""
    episode_length: int | None = None
    """Time limit in steps; ``None`` uses the task's Gymnasium limit."""
    seed: int = 0
    """PRNG seed: the same seed gives the same numbers on the same machine."""

    # ---- sizes (static: they shape the compiled program)
    total_timesteps: int = 2_000_000
    """Env steps to train for; rounded up to whole compiled chunks."""
    num_envs: int = 256
    """Parallel environments stepped in one batch."""
    unroll_length: int = 32
    """Steps per environment in each rollout; batch = num_envs * unroll_length."""
    num_minibatches: int = 8
    """Minibatches per epoch; must divide the batch."""
    update_epochs: int = 4
    """Passes over each rollout batch."""
    iterations_per_chunk: int = 10
    """Training iterations run by one call of the compiled chunk (host syncs in between)."""
    num_devices: int | None = None
    """Devices to split the env batch over (each steps num_envs/num_devices envs; gradients
    are averaged); ``None``: as many local devices as divide the sizes. On a CPU, ppo_jax
    exposes one host device per core (see ``ppo_jax/__init__.py``)."""

    # ---- optimisation (traced: one compiled program serves every value)
    learning_rate: float = 3e-4
    """Adam step size."""
    anneal_lr: bool = False
    """Decay the learning rate linearly to zero over ``total_timesteps``."""
    gamma: float = 0.99
    """Discount factor."""
    gae_lambda: float = 0.95
    """GAE lambda."""
    clip_eps: float = 0.2
    """PPO ratio clip range (and value clip range when ``clip_value``)."""
    clip_value: bool = False
    """Clip the value update around the rollout's value predictions."""
    vf_coef: float = 0.5
    """Weight c1 of the value loss."""
    ent_coef: float = 0.0
    """Weight c2 of the entropy bonus."""
    max_grad_norm: float = 0.5
    """Global-norm gradient clipping threshold."""
    target_kl: float | None = None
    """Stop the iteration's remaining epochs once an epoch's mean approx. KL exceeds this."""
    normalize_advantages: bool = True
    """Normalise advantages within each minibatch."""
    reward_scale: float = 1.0
    """Rewards are multiplied by this before GAE."""
    adam_eps: float = 1e-5
    """Adam epsilon."""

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
    """Save a checkpoint every this many iterations (rounded up to a chunk; 0: only at the end)."""
    output_dir: str | None = "runs"
    """Parent of the run directory; ``None`` writes nothing (notebooks)."""
    run_name: str | None = None
    """Run directory name; default ``{env}_s{seed}_{time}``."""
    resume: str | None = None
    """Run directory to continue from its latest checkpoint."""
    progress: bool = True
    """Show a progress bar."""

    def __post_init__(self) -> None:
        if _VALIDATE[0]:
            _validate(self)

    # ---- derived sizes
    @property
    def batch_size(self) -> int:
        """Transitions per iteration (``num_envs * unroll_length``)."""
        return self.num_envs * self.unroll_length

    @property
    def minibatch_size(self) -> int:
        return self.batch_size // self.num_minibatches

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
        """A copy with ``changes`` applied (and validated)."""
        return dataclasses.replace(self, **changes)

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), indent=2, sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> TrainConfig:
        data = json.loads(text)
        known = {f.name: f for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - set(known))
        if unknown:
            raise ValueError(f"config has unknown fields {unknown}; known fields: {sorted(known)}")
        for name in ("policy_hidden", "value_hidden"):
            if name in data:
                data[name] = tuple(data[name])
        return cls(**data)

    @classmethod
    def load(cls, path: str | Path) -> TrainConfig:
        return cls.from_json(Path(path).read_text())


#: The fields that shape the compiled program; a resumed run may not change them.
STATIC_FIELDS = (
    "env",
    "backend",
    "env_kwargs",
    "episode_length",
    "num_envs",
    "unroll_length",
    "num_minibatches",
    "update_epochs",
    "policy_hidden",
    "value_hidden",
    "activation",
    "state_dependent_std",
    "squash",
    "normalize_observations",
    "normalize_advantages",
    "clip_value",
)


_VALIDATE = [True]


@contextlib.contextmanager
def deferred_validation() -> Iterator[None]:
    """Builds configs without validating them (the CLI validates once parsing is done,
    so that its errors are ours, not the parser's)."""
    _VALIDATE[0] = False
    try:
        yield
    finally:
        _VALIDATE[0] = True


def _divisor_near(n: int, target: int) -> int:
    """The divisor of ``n`` closest to ``target`` (ties: the larger)."""
    divisors = [d for d in range(1, n + 1) if n % d == 0]
    return min(divisors, key=lambda d: (abs(d - target), -d))


def _validate(c: TrainConfig) -> None:
    """Raises ``ValueError`` naming the field, the value and what would work."""

    def need(ok: bool, msg: str) -> None:
        if not ok:
            raise ValueError(msg)

    for name in (
        "num_envs",
        "unroll_length",
        "num_minibatches",
        "update_epochs",
        "iterations_per_chunk",
        "num_eval_envs",
        "total_timesteps",
    ):
        value = getattr(c, name)
        need(isinstance(value, int) and value >= 1, f"{name}={value!r} must be a positive integer")
    need(
        c.num_devices is None or (isinstance(c.num_devices, int) and c.num_devices >= 1),
        f"num_devices={c.num_devices!r} must be a positive integer or None (every local device)",
    )
    if c.num_devices is not None and (c.num_envs % c.num_devices or c.minibatch_size % c.num_devices):
        raise ValueError(
            f"num_devices={c.num_devices} must divide num_envs={c.num_envs} and the minibatch size "
            f"{c.minibatch_size} (num_envs*unroll_length/num_minibatches); change num_envs or num_devices"
        )
    for name in ("eval_every", "checkpoint_every"):
        value = getattr(c, name)
        need(isinstance(value, int) and value >= 0, f"{name}={value!r} must be an integer >= 0")
    if c.batch_size % c.num_minibatches:
        good_envs = max(c.num_minibatches, round(c.num_envs / c.num_minibatches) * c.num_minibatches)
        raise ValueError(
            f"batch num_envs*unroll_length={c.num_envs}*{c.unroll_length}={c.batch_size} is not divisible by "
            f"num_minibatches={c.num_minibatches}; try num_minibatches={_divisor_near(c.batch_size, c.num_minibatches)} "
            f"or num_envs={good_envs}"
        )
    need(c.learning_rate > 0, f"learning_rate={c.learning_rate} must be > 0, e.g. 3e-4")
    need(0.0 <= c.gamma <= 1.0, f"gamma={c.gamma} must be in [0, 1], e.g. 0.99")
    need(0.0 <= c.gae_lambda <= 1.0, f"gae_lambda={c.gae_lambda} must be in [0, 1], e.g. 0.95")
    need(c.clip_eps > 0, f"clip_eps={c.clip_eps} must be > 0, e.g. 0.2")
    need(c.vf_coef >= 0, f"vf_coef={c.vf_coef} must be >= 0, e.g. 0.5")
    need(c.ent_coef >= 0, f"ent_coef={c.ent_coef} must be >= 0, e.g. 0.0")
    need(c.max_grad_norm > 0, f"max_grad_norm={c.max_grad_norm} must be > 0, e.g. 0.5")
    need(c.target_kl is None or c.target_kl > 0, f"target_kl={c.target_kl} must be > 0 (e.g. 0.02) or None")
    need(c.reward_scale > 0, f"reward_scale={c.reward_scale} must be > 0, e.g. 1.0")
    need(c.adam_eps > 0, f"adam_eps={c.adam_eps} must be > 0, e.g. 1e-5")
    for name in ("policy_hidden", "value_hidden"):
        sizes = getattr(c, name)
        need(
            all(isinstance(s, int) and s >= 1 for s in sizes),
            f"{name}={sizes!r} must be positive layer widths, e.g. (64, 64)",
        )
    need(c.episode_length is None or c.episode_length >= 1, f"episode_length={c.episode_length} must be >= 1 or None")
    need(
        c.minibatch_size >= 2 or not c.normalize_advantages,
        f"minibatch_size={c.minibatch_size} is too small to normalise advantages; lower num_minibatches={c.num_minibatches}",
    )
    # The registry lists the tasks; import lazily so config stays cheap.
    import envs

    need(c.env in envs.names(), f"env={c.env!r} is not a task; available: {', '.join(envs.names())}")
    envs.check_backend(c.backend)
    envs.check_options(c.env, c.env_kwargs)
    need(
        c.backend == "native" or c.env_kwargs.get("threads") is None,
        "env_kwargs threads is an option of the native backend; add --backend native or drop it",
    )
    need(
        c.backend != "native" or c.num_devices in (None, 1),
        f"num_devices={c.num_devices} with backend='native': the native backend steps every env from one "
        "device with a threaded mujoco.batch (which uses every core); drop --num-devices or use 1",
    )


#: Per-task hyperparameters that train well on a 2-core CPU (see README, Results).
PRESETS: dict[str, dict[str, Any]] = {
    "pointmass": dict(
        total_timesteps=200_000,
        num_envs=64,
        unroll_length=32,
        num_minibatches=4,
        update_epochs=4,
        learning_rate=3e-3,
        iterations_per_chunk=10,
        num_eval_envs=32,
    ),
    "reacher": dict(
        total_timesteps=2_000_000,
        num_envs=256,
        unroll_length=50,
        num_minibatches=8,
        update_epochs=4,
        learning_rate=1e-3,
        iterations_per_chunk=10,
        gamma=0.95,
    ),
    "halfcheetah": dict(
        total_timesteps=1_200_000,
        num_envs=256,
        unroll_length=32,
        num_minibatches=8,
        update_epochs=4,
        learning_rate=3e-4,
        iterations_per_chunk=10,
        eval_every=5,
        num_eval_envs=16,
    ),
    "hopper": dict(
        total_timesteps=3_000_000,
        num_envs=256,
        unroll_length=32,
        num_minibatches=8,
        update_epochs=4,
        learning_rate=3e-4,
        iterations_per_chunk=10,
    ),
    "humanoid": dict(
        total_timesteps=10_000_000,
        num_envs=512,
        unroll_length=32,
        num_minibatches=16,
        update_epochs=4,
        learning_rate=3e-4,
        iterations_per_chunk=10,
        policy_hidden=(256, 256),
        value_hidden=(256, 256),
    ),
    "humanoidstandup": dict(
        total_timesteps=10_000_000,
        num_envs=512,
        unroll_length=32,
        num_minibatches=16,
        update_epochs=4,
        learning_rate=3e-4,
        iterations_per_chunk=10,
        policy_hidden=(256, 256),
        value_hidden=(256, 256),
        reward_scale=0.01,
    ),
}


def preset(env: str, **overrides: Any) -> TrainConfig:
    """The preset config of task ``env`` with ``overrides`` applied."""
    return TrainConfig(env=env, **{**PRESETS.get(env, {}), **overrides})
