"""How a :class:`~ppo_jax.config.TrainConfig` field is declared: with its kind, which says
where its value goes, and the checks of numbers that the config and the algorithms share.

The kinds:

- ``traced``: a number that enters the compiled program as an array in the train state
  (an algorithm's :class:`~ppo_jax.algos.base.TracedParams`); one compiled program
  serves every value, a resumed run takes a new one, and a sweep ``jax.vmap``s over it;
- ``static``: compiled into the program (a shape, a branch, a constant); a new value
  compiles a new program, and a resumed run may not change it;
- ``host``: never enters the compiled program (the budget, devices and processes,
  evaluation, logging, checkpoints, the run directory).

Each field is declared with :func:`setting`: the optimisation settings more than one
algorithm reads here (:class:`OptimisationFields`), those only one algorithm reads in its
module (its ``ConfigFields``), the others in :mod:`ppo_jax.config`; :class:`TrainConfig
<ppo_jax.config.TrainConfig>` has them all as its own (these classes are its bases).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Literal

Kind = Literal["traced", "static", "host"]
KINDS: tuple[Kind, ...] = ("traced", "static", "host")


def setting(default: Any = dataclasses.MISSING, *, kind: Kind, default_factory: Any = dataclasses.MISSING) -> Any:
    """A dataclass field of kind ``kind`` (kept in its metadata), with ``default`` or ``default_factory``."""
    if kind not in KINDS:
        raise ValueError(f"kind={kind!r} is not a kind of setting; use one of {', '.join(KINDS)}")
    return dataclasses.field(default=default, default_factory=default_factory, metadata={"kind": kind})


def kind_of(field: dataclasses.Field) -> Kind:
    """The kind ``field`` was declared with; refuses a field declared without :func:`setting`."""
    if field.metadata.get("kind") not in KINDS:
        raise TypeError(f"field {field.name} has no kind: declare it with setting(..., kind=...) of {__name__}")
    return field.metadata["kind"]


def names_of_kind(cls: type, kind: Kind) -> tuple[str, ...]:
    """The fields of dataclass ``cls`` declared with ``kind``, in their order (every field must have a kind)."""
    return tuple(f.name for f in dataclasses.fields(cls) if kind_of(f) == kind)


def need(ok: bool, msg: str) -> None:
    """Raises ``ValueError(msg)`` unless ``ok``."""
    if not ok:
        raise ValueError(msg)


def check_positive_int(cfg: Any, name: str) -> None:
    value = getattr(cfg, name)
    need(isinstance(value, int) and value >= 1, f"{name}={value!r} must be a positive integer")


def check_positive(cfg: Any, name: str, example: float) -> None:
    need(getattr(cfg, name) > 0, f"{name}={getattr(cfg, name)} must be > 0, e.g. {example}")


def check_non_negative(cfg: Any, name: str, example: float) -> None:
    need(getattr(cfg, name) >= 0, f"{name}={getattr(cfg, name)} must be >= 0, e.g. {example}")


def check_fraction(cfg: Any, name: str, example: float) -> None:
    """``name`` in the open interval (0, 1)."""
    need(0 < getattr(cfg, name) < 1, f"{name}={getattr(cfg, name)} must be in (0, 1), e.g. {example}")


@dataclasses.dataclass(frozen=True)
class OptimisationFields:
    """The optimisation settings of :class:`~ppo_jax.config.TrainConfig` that more than one
    algorithm reads, or the trainer for every algorithm (``--help`` lists them after the
    processes, before each algorithm's own fields)."""

    learning_rate: float | None = setting(None, kind="traced")
    """Step size of the optimiser: ppo Adam 3e-4, a2c RMSprop 7e-4, trpo the value
    function's Adam 1e-3 (the policy's step is set by ``target_kl``)."""
    anneal_lr: bool = setting(False, kind="traced")
    """Decay the learning rate linearly to zero over ``total_timesteps``."""
    gamma: float = setting(0.99, kind="traced")
    """Discount factor."""
    gae_lambda: float | None = setting(None, kind="traced")
    """GAE lambda (ppo 0.95, a2c 1.0, trpo 0.95)."""
    normalize_advantages: bool | None = setting(None, kind="static")
    """Normalise advantages (ppo: within each minibatch; a2c, trpo: over the batch);
    default on, off for a2c."""
    reward_scale: float = setting(1.0, kind="traced")
    """Rewards are multiplied by this before GAE (after ``normalize_rewards``)."""
    normalize_rewards: bool = setting(False, kind="static")
    """Divide rewards by the running standard deviation of the discounted return (Gymnasium's
    ``NormalizeReward``, SB3's ``VecNormalize``), so value targets are of order one."""
    reward_clip: float = setting(10.0, kind="traced")
    """With ``normalize_rewards``: clip each normalised reward to ``[-reward_clip, reward_clip]``
    (SB3's ``VecNormalize(clip_reward=10.0)``; ``inf``: no clipping, as Gymnasium's
    ``NormalizeReward``)."""
    vf_coef: float | None = setting(None, kind="traced")
    """ppo, a2c: weight c1 of the value loss (0.5)."""
    ent_coef: float | None = setting(None, kind="traced")
    """ppo, a2c: weight c2 of the entropy bonus (0.0)."""
    max_grad_norm: float | None = setting(None, kind="traced")
    """ppo, a2c: global-norm gradient clipping threshold (0.5)."""
    target_kl: float | None = setting(None, kind="traced")
    """ppo: stop the iteration's remaining epochs once an epoch's mean approx. KL exceeds
    this (default: never); trpo: the KL bound of the policy step (0.01)."""
    adam_eps: float | None = setting(None, kind="static")
    """ppo, trpo: Adam epsilon (1e-5)."""


def check_optimisation(cfg: Any) -> None:
    """The fields of :class:`OptimisationFields` (each is ``None`` where ``cfg.algo`` does not
    read it and its default is an algorithm's)."""
    need(cfg.learning_rate > 0, f"learning_rate={cfg.learning_rate} must be > 0, e.g. 3e-4")
    need(0.0 <= cfg.gamma <= 1.0, f"gamma={cfg.gamma} must be in [0, 1], e.g. 0.99")
    need(0.0 <= cfg.gae_lambda <= 1.0, f"gae_lambda={cfg.gae_lambda} must be in [0, 1], e.g. 0.95")
    for name, example in {"max_grad_norm": 0.5, "adam_eps": 1e-5}.items():
        if getattr(cfg, name) is not None:
            check_positive(cfg, name, example)
    for name, example in {"vf_coef": 0.5, "ent_coef": 0.0}.items():
        if getattr(cfg, name) is not None:
            check_non_negative(cfg, name, example)
    need(cfg.target_kl is None or cfg.target_kl > 0, f"target_kl={cfg.target_kl} must be > 0 (e.g. 0.02) or None")
    need(cfg.reward_scale > 0, f"reward_scale={cfg.reward_scale} must be > 0, e.g. 1.0")
    need(cfg.reward_clip > 0, f"reward_clip={cfg.reward_clip} must be > 0 (inf: no clipping), e.g. 10")
