"""The peers' published settings that ``scripts/time_to_result.py`` trains with: Brax's
PPO settings for HalfCheetah and RL Baselines3 Zoo's PPO hyperparameters per task (for
SB3 and SBX)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

#: Brax's published PPO settings for HalfCheetah: ``train_fn`` for ``halfcheetah`` in
#: notebooks/training.ipynb of github.com/google/brax, less its ``num_envs`` (2048),
#: ``num_evals`` (20) and ``seed`` (3), which :func:`run_brax` sets.
BRAX_HALFCHEETAH = dict(
    num_timesteps=50_000_000,
    episode_length=1000,
    action_repeat=1,
    unroll_length=20,
    num_minibatches=32,
    num_updates_per_batch=8,
    discounting=0.95,
    learning_rate=3e-4,
    entropy_cost=1e-3,
    batch_size=512,
    normalize_observations=True,
    reward_scaling=1.0,
)


_ZOO_BIG = dict(log_std_init=-2, ortho_init=False, relu=True, net_arch=[256, 256])

#: RL Baselines3 Zoo's PPO hyperparameters per task (n_envs 1, ``VecNormalize``): the
#: HalfCheetah-v4, Hopper-v4, Reacher-v2 and Humanoid-v4 entries of hyperparams/ppo.yml in
#: github.com/DLR-RM/rl-baselines3-zoo. ``policy`` holds the policy keywords (``relu``: ReLU
#: activations).
SB3_ZOO: dict[str, dict[str, Any]] = {
    "halfcheetah": dict(
        n_steps=512,
        batch_size=64,
        gamma=0.98,
        learning_rate=2.0633e-05,
        ent_coef=0.000401762,
        clip_range=0.1,
        n_epochs=20,
        gae_lambda=0.92,
        max_grad_norm=0.8,
        vf_coef=0.58096,
        policy=_ZOO_BIG,
    ),
    "hopper": dict(
        n_steps=512,
        batch_size=32,
        gamma=0.999,
        learning_rate=9.80828e-05,
        ent_coef=0.00229519,
        clip_range=0.2,
        n_epochs=5,
        gae_lambda=0.99,
        max_grad_norm=0.7,
        vf_coef=0.835671,
        policy=_ZOO_BIG,
    ),
    "reacher": dict(
        n_steps=512,
        batch_size=32,
        gamma=0.9,
        learning_rate=0.000104019,
        ent_coef=7.52585e-08,
        clip_range=0.3,
        n_epochs=5,
        gae_lambda=1.0,
        max_grad_norm=0.9,
        vf_coef=0.950368,
        policy={},
    ),
    "humanoid": dict(
        n_steps=512,
        batch_size=256,
        gamma=0.95,
        learning_rate=3.56987e-05,
        ent_coef=0.00238306,
        clip_range=0.3,
        n_epochs=5,
        gae_lambda=0.9,
        max_grad_norm=2.0,
        vf_coef=0.431892,
        policy=_ZOO_BIG,
    ),
    "humanoidstandup": dict(policy={}),  # SB3's defaults (the Zoo's HumanoidStandup-v2 entry trains 10M steps)
}


def zoo_settings(task: str, relu: Callable[..., Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """:data:`SB3_ZOO`'s ``(PPO keywords, policy keywords)`` for ``task``, with ``relu`` as
    the activation where the Zoo asks for ReLU (torch's or flax's)."""
    settings = dict(SB3_ZOO[task])
    policy_kwargs = dict(settings.pop("policy"))
    if policy_kwargs.pop("relu", False):
        policy_kwargs["activation_fn"] = relu
    if "net_arch" in policy_kwargs:
        policy_kwargs["net_arch"] = dict(pi=policy_kwargs["net_arch"], vf=policy_kwargs["net_arch"])
    return settings, policy_kwargs
