"""Config validation: bad values are refused before anything compiles, with what would work."""

import dataclasses

import pytest

from ppo_jax import PRESETS, TrainConfig, preset


def test_indivisible_batch_names_fields_and_a_fix():
    with pytest.raises(
        ValueError,
        match=r"num_envs\*unroll_length=100\*3=300 is not divisible by num_minibatches=7; try num_minibatches=6",
    ):
        TrainConfig(env="pointmass", num_envs=100, unroll_length=3, num_minibatches=7)


@pytest.mark.parametrize(
    "field,value,pattern",
    [
        ("num_envs", 0, "num_envs=0 must be a positive integer"),
        ("gamma", 1.5, r"gamma=1.5 must be in \[0, 1\]"),
        ("learning_rate", -1.0, "learning_rate=-1.0 must be > 0"),
        ("target_kl", 0.0, "target_kl=0.0 must be > 0"),
        ("policy_hidden", (64, 0), "policy_hidden=.* must be positive layer widths"),
        ("env", "walker", "env='walker' is not a task; available: .*halfcheetah"),
        ("env_kwargs", {"bogus": 1}, "task 'pointmass' has no option bogus"),
    ],
)
def test_bad_values(field, value, pattern):
    with pytest.raises(ValueError, match=pattern):
        TrainConfig(**{"env": "pointmass", field: value})


def test_json_round_trip_and_derived_sizes():
    cfg = TrainConfig(
        env="pointmass",
        num_envs=32,
        unroll_length=10,
        iterations_per_chunk=4,
        total_timesteps=1000,
        policy_hidden=(8, 4),
        env_kwargs={"dt": 0.05},
    )
    assert TrainConfig.from_json(cfg.to_json()) == cfg
    assert cfg.batch_size == 320 and cfg.steps_per_chunk == 1280
    assert cfg.num_chunks == 1 and cfg.num_iterations == 4  # rounded up to a whole chunk
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.seed = 3  # type: ignore[misc]


def test_every_preset_is_valid():
    for name in PRESETS:
        cfg = preset(name)
        assert cfg.env == name and cfg.batch_size % cfg.num_minibatches == 0
