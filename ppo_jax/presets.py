"""Every preset in one place: the settings :func:`preset` gives per algorithm and
task (``python -m ppo_jax.train --env E --algo A``), the comparison's Stable-Baselines3
settings (:data:`SB3_SETTINGS`) and the published scores they are measured against
(:data:`PUBLISHED`)."""

from __future__ import annotations

from typing import Any

from ppo_jax.config import TrainConfig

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
    # RL Zoo's 8 x 64 makes 1280 of 64 samples. Twice the env steps to 5819, each 3-4x cheaper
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
    # policy swings: seeds scored 2806, 1415, 2091 against 2008, 2810, 3583 with it).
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
}


# A2C and TRPO: Stable-Baselines3's settings (the algorithms' defaults, 64x64 networks)
# on a vectorised batch: A2C's 5 steps per env on 8 envs (one update per 40 env steps,
# SB3 one per 5), TRPO's 2048-step rollout as 8 envs x 256 steps (64 x 32 runs twice as
# fast but scored 1848 against 2459 on Hopper and 4000 against 4300 on HalfCheetah, 3 seeds:
# GAE over short segments leans on the value function's bootstrap), its value function
# fitted in minibatches of 128; 1M env steps, the budget of the published tables.
_SB3_BUDGET = dict(total_timesteps=1_000_000, eval_every=10, num_eval_envs=16)
_A2C = dict(num_envs=8, unroll_length=5, iterations_per_chunk=250, **_SB3_BUDGET)
_TRPO = dict(
    num_envs=8, unroll_length=256, num_minibatches=16, update_epochs=10, iterations_per_chunk=10, **_SB3_BUDGET
)
_SMALL_TASK = dict(total_timesteps=200_000, num_eval_envs=32)
#: What a task needs whatever the algorithm (HumanoidStandup's returns are ~1e5 per episode).
TASK_EXTRAS: dict[str, dict[str, Any]] = {"humanoidstandup": dict(reward_scale=0.01)}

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
}


def preset(env: str, algo: str = "ppo", **overrides: Any) -> TrainConfig:
    """The preset config of ``algo`` on task ``env`` with ``overrides`` applied.

    A task without a preset gets the algorithm's defaults; an unknown algorithm is
    refused by the config's validation.
    """
    return TrainConfig(env=env, algo=algo, **{**PRESETS.get(algo, {}).get(env, {}), **overrides})
