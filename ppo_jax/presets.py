"""Every preset in one place: the settings :func:`preset` gives per algorithm, task and
layout (``python -m ppo_jax.train --env E --algo A --preset L``), the comparison's
Stable-Baselines3 settings (:data:`SB3_SETTINGS`) and the published scores they are
measured against (:data:`PUBLISHED`).

A preset comes in two layouts (:data:`LAYOUTS`): ``cpu`` (:data:`PRESETS`), the one that
reaches the published score soonest in wall time on a CPU's native backend (4-256 envs,
many small updates per sample), and ``parallel`` (:data:`PARALLEL_PRESETS`, PPO), thousands
of environments per update, the layout of an accelerator. :func:`choose_layout` is how
``--preset auto`` picks between them."""

from __future__ import annotations

from typing import Any

from ppo_jax.config import TrainConfig, canonical_task

_SMALL_BATCH: dict[str, Any] = dict(
    num_envs=16,
    unroll_length=128,
    num_minibatches=32,
    update_epochs=10,
    learning_rate=3e-4,
    anneal_lr=True,
    normalize_rewards=True,
    iterations_per_chunk=10,
    num_eval_envs=16,
)

#: 64 envs x 64 steps per update, 10 epochs of 4 minibatches (1024 samples): 40 Adam steps per
#: 4,096 env steps, the cheap update of HalfCheetah's preset, with SB3's other defaults.
_WIDE_CHEAP: dict[str, Any] = dict(
    num_envs=64,
    unroll_length=64,
    num_minibatches=4,
    update_epochs=10,
    learning_rate=3e-4,
    normalize_rewards=True,
    iterations_per_chunk=10,
    eval_every=5,
    num_eval_envs=16,
)

#: PPO's per-task settings: the published score within minutes on a 2-core CPU's native
#: backend (see docs/RESULTS.md, "Presets against the published scores").
_PPO_PRESETS: dict[str, dict[str, Any]] = {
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
    # RL Zoo's HalfCheetah settings (rewards normalised, gamma 0.98, lambda 0.92, clip 0.1, a
    # narrow initial policy, 256x256 ReLU) on a wider layout: 64 envs x 64 steps per update and
    # 10 epochs of 1024-sample minibatches at lr 3e-4, 40 Adam steps per 4096 env steps where
    # RL Zoo's 8 x 64 makes 1280 of 64 samples: fewer, cheaper updates per env step
    # (docs/RESULTS.md, "Layouts with fewer updates per sample").
    "halfcheetah": dict(
        total_timesteps=2_000_000,
        num_envs=64,
        unroll_length=64,
        num_minibatches=4,
        update_epochs=10,
        learning_rate=3e-4,
        ent_coef=0.000401762,
        clip_eps=0.1,
        gae_lambda=0.92,
        gamma=0.98,
        max_grad_norm=0.8,
        vf_coef=0.58096,
        policy_hidden=(256, 256),
        value_hidden=(256, 256),
        activation="relu",
        init_log_std=-2.0,
        normalize_rewards=True,
        iterations_per_chunk=10,
        eval_every=5,
        num_eval_envs=16,
    ),
    # SB3's PPO defaults (2048-step rollouts as 8 envs x 256, 10 epochs of 64-sample
    # minibatches), trained 3M steps with the learning rate annealed (without, the final
    # policy swings; docs/RESULTS.md).
    "hopper": dict(
        total_timesteps=3_000_000,
        num_envs=8,
        unroll_length=256,
        num_minibatches=32,
        update_epochs=10,
        learning_rate=3e-4,
        anneal_lr=True,
        iterations_per_chunk=10,
        num_eval_envs=16,
    ),
    # 2048-step rollouts as 16 envs x 128, 10 epochs of 64-sample minibatches, the learning
    # rate annealed, rewards normalised by the discounted return's scale.
    "humanoid": dict(_SMALL_BATCH, total_timesteps=2_000_000),
    "humanoidstandup": dict(_SMALL_BATCH, total_timesteps=1_000_000),
    # Hopper's preset (SB3's PPO defaults on 8 envs x 256 steps, the learning rate annealed)
    # on Hopper's sibling.
    "walker2d": dict(
        total_timesteps=3_000_000,
        num_envs=8,
        unroll_length=256,
        num_minibatches=32,
        update_epochs=10,
        learning_rate=3e-4,
        anneal_lr=True,
        iterations_per_chunk=10,
        num_eval_envs=16,
    ),
    # HalfCheetah's wide layout (64 envs x 64 steps, 10 epochs of 1024-sample minibatches),
    # rewards normalised, the learning rate annealed, and a narrow initial policy: with
    # log-std 0 the control cost of the noise (~2 per step) outweighs the healthy reward (1)
    # and the policy learns to end its episodes.
    "ant": dict(_WIDE_CHEAP, total_timesteps=2_000_000, anneal_lr=True, init_log_std=-1.0),
    # RL Zoo's Swimmer settings (gamma 0.9999: the reward is a slow drift forward; lambda 0.98,
    # lr 6e-4, 10 epochs of 256-sample minibatches of a 4096-step rollout as 4 envs x 1024
    # steps, rewards normalised). As 16 x 256, one seed in three stayed at ~119.
    "swimmer": dict(
        _WIDE_CHEAP,
        total_timesteps=1_000_000,
        num_envs=4,
        unroll_length=1024,
        num_minibatches=16,
        learning_rate=6e-4,
        gamma=0.9999,
        gae_lambda=0.98,
    ),
    "pusher": dict(_WIDE_CHEAP, total_timesteps=1_000_000),
    "inverted_pendulum": dict(_WIDE_CHEAP, total_timesteps=300_000),
    "inverted_double_pendulum": dict(_WIDE_CHEAP, total_timesteps=1_000_000),
}


# A2C and TRPO: Stable-Baselines3's settings (the algorithms' defaults, 64x64 networks)
# on a vectorised batch: A2C's 5 steps per env on 8 envs (one update per 40 env steps,
# SB3 one per 5), TRPO's 2048-step rollout as 8 envs x 256 steps (shorter segments lean
# GAE on the value function's bootstrap and learn less; docs/RESULTS.md), its value function
# fitted in minibatches of 128; 1M env steps, the budget of the published tables.
_SB3_BUDGET = dict(total_timesteps=1_000_000, eval_every=10, num_eval_envs=16)
_A2C = dict(num_envs=8, unroll_length=5, iterations_per_chunk=250, **_SB3_BUDGET)
_TRPO = dict(
    num_envs=8, unroll_length=256, num_minibatches=16, update_epochs=10, iterations_per_chunk=10, **_SB3_BUDGET
)
_SMALL_TASK = dict(total_timesteps=200_000, num_eval_envs=32)
#: What a task needs whatever the algorithm (HumanoidStandup's returns are ~1e5 per episode).
TASK_EXTRAS: dict[str, dict[str, Any]] = {"humanoidstandup": dict(reward_scale=0.01)}

#: PPO on thousands of envs (``--preset parallel``), the width an accelerator wants: 2048 envs
#: x 4-10 steps per iteration. HalfCheetah and Hopper keep their CPU preset's update (minibatch
#: size, epochs, learning rate), so that the Adam steps per env step stay the CPU preset's:
#: fewer, larger minibatches learned far slower per env step (docs/RESULTS.md, "The parallel
#: presets", which has every run; the humanoids' are Hopper's shape, not yet measured).
#: Hopper's parallel shape, the humanoids' too: 2048 envs x 8 steps in 256 minibatches of 64
#: samples (with the CPU presets' 10 epochs).
_WIDE_SMALL_MINIBATCHES: dict[str, Any] = dict(num_envs=2048, unroll_length=8, num_minibatches=256)
_PPO_PARALLEL: dict[str, dict[str, Any]] = {
    "reacher": dict(
        _PPO_PRESETS["reacher"],
        total_timesteps=4_000_000,
        num_envs=2048,
        unroll_length=10,
        num_minibatches=8,
        update_epochs=10,
        iterations_per_chunk=5,
        eval_every=2,
        num_eval_envs=32,
    ),
    "halfcheetah": dict(
        _PPO_PRESETS["halfcheetah"],
        total_timesteps=3_000_000,
        num_envs=2048,
        unroll_length=4,
        num_minibatches=8,
        eval_every=3,
    ),
    "hopper": dict(_PPO_PRESETS["hopper"], total_timesteps=5_000_000, eval_every=2, **_WIDE_SMALL_MINIBATCHES),
    "humanoid": dict(_SMALL_BATCH, total_timesteps=10_000_000, **_WIDE_SMALL_MINIBATCHES),
    "humanoidstandup": dict(
        _SMALL_BATCH, total_timesteps=5_000_000, **_WIDE_SMALL_MINIBATCHES, **TASK_EXTRAS["humanoidstandup"]
    ),
}
#: The parallel layout's settings per algorithm and task: ``PARALLEL_PRESETS[algo][env]``.
PARALLEL_PRESETS: dict[str, dict[str, dict[str, Any]]] = {"ppo": _PPO_PARALLEL}

#: Settings per algorithm and task: ``PRESETS[algo][env]`` (see :func:`preset`).
PRESETS: dict[str, dict[str, dict[str, Any]]] = {
    "ppo": _PPO_PRESETS,
    "a2c": {
        "pointmass": dict(num_envs=16, unroll_length=5, iterations_per_chunk=250, learning_rate=3e-3, **_SMALL_TASK),
        **{env: {**_A2C, **TASK_EXTRAS.get(env, {})} for env in _PPO_PRESETS if env != "pointmass"},
    },
    "trpo": {
        "pointmass": dict(num_envs=64, unroll_length=32, num_minibatches=16, update_epochs=10, **_SMALL_TASK),
        **{env: {**_TRPO, **TASK_EXTRAS.get(env, {})} for env in _PPO_PRESETS if env != "pointmass"},
    },
}

#: The settings of the published comparison (Stable-Baselines3's defaults) on a
#: vectorised batch of 8 envs (``python -m ppo_jax.compare --settings sb3``); A2C's
#: and TRPO's are their presets.
SB3_SETTINGS: dict[str, dict[str, Any]] = {
    "ppo": dict(
        num_envs=8,
        unroll_length=256,
        num_minibatches=32,
        update_epochs=10,
        learning_rate=3e-4,
        gamma=0.99,
        gae_lambda=0.95,
        clip_eps=0.2,
        ent_coef=0.0,
        vf_coef=0.5,
        max_grad_norm=0.5,
        iterations_per_chunk=10,
        total_timesteps=1_000_000,
        eval_every=10,
        num_eval_envs=16,
    ),
    "a2c": {},  # the preset is SB3's A2C
    "trpo": {},  # the preset is sb3-contrib's TRPO
}

#: Published 1M-step PPO returns (Gymnasium MuJoCo, final policy), ``(figure, source)``.
PUBLISHED: dict[str, list[tuple[float, str]]] = {
    "halfcheetah": [(5819.0, "SB3 RL Zoo"), (5784.0, "Tianshou"), (1442.0, "CleanRL")],
    "hopper": [(2609.0, "Tianshou"), (2410.0, "SB3 RL Zoo"), (2383.0, "CleanRL")],
    "reacher": [(-4.1, "Tianshou")],
    "humanoid": [(787.0, "Tianshou"), (716.0, "CleanRL")],
    "humanoidstandup": [(109_326.0, "CleanRL, 8M steps")],
    "walker2d": [(3588.5, "Tianshou"), (3478.8, "SB3 RL Zoo"), (2288.0, "CleanRL")],
    "ant": [(3258.4, "Tianshou"), (1327.2, "SB3 RL Zoo")],
    "swimmer": [(281.6, "SB3 RL Zoo"), (66.7, "Tianshou")],
    "pusher": [(-40.4, "CleanRL")],
    "inverted_pendulum": [(1000.0, "Tianshou"), (963.1, "CleanRL")],
    "inverted_double_pendulum": [(9231.3, "Tianshou")],
}


#: The layouts a preset comes in (``--preset``; ``auto`` is :func:`choose_layout`'s pick).
LAYOUTS = ("cpu", "parallel")
LAYOUT_CHOICES = ("auto", *LAYOUTS)


def choose_layout(env: str, algo: str, platform: str, backend: str = "auto") -> tuple[str, str]:
    """``(layout, why)`` of ``--preset auto`` for ``algo`` on ``env`` where JAX's default
    platform is ``platform`` (``jax.default_backend()``) and physics ``backend`` is asked
    for: ``parallel`` on an accelerator with MJX (thousands of envs per update is what it
    runs well), ``cpu`` otherwise (a CPU, the native backend, or no parallel preset)."""
    env = canonical_task(env)
    if env not in PARALLEL_PRESETS.get(algo, {}):
        return "cpu", f"{algo} has no parallel preset for {env}"
    if platform == "cpu":
        return "cpu", "JAX sees only a CPU, where the few-env native layout reaches the score soonest"
    if backend == "native":
        return "cpu", f"--backend native steps the envs on the CPU, not on {platform}"
    return "parallel", f"JAX runs on {platform}: {PARALLEL_PRESETS[algo][env]['num_envs']} MJX envs per update"


def preset(env: str, algo: str = "ppo", layout: str = "cpu", **overrides: Any) -> TrainConfig:
    """The preset config of ``algo`` on task ``env`` in ``layout`` (:data:`LAYOUTS`) with
    ``overrides`` applied.

    A task without a ``cpu`` preset gets the algorithm's defaults; ``parallel`` where
    there is none, an unknown layout and an unknown algorithm are refused (``ValueError``).
    """
    env = canonical_task(env)
    if layout == "parallel":
        if env not in PARALLEL_PRESETS.get(algo, {}):
            have = ", ".join(f"{a} on {e}" for a, t in PARALLEL_PRESETS.items() for e in t)
            raise ValueError(f"no parallel preset for {algo} on {env} (there are: {have}); use --preset cpu")
        settings = PARALLEL_PRESETS[algo][env]
    elif layout == "cpu":
        settings = PRESETS.get(algo, {}).get(env, {})
    else:
        raise ValueError(f"unknown preset layout {layout!r}; use one of {', '.join(LAYOUT_CHOICES)}")
    return TrainConfig(env=env, algo=algo, **{**settings, **overrides})
