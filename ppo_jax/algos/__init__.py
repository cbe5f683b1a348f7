"""Update rules of the algorithms ppo_jax trains with."""
