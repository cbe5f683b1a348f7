"""The compiled core: everything inside one training iteration's XLA program.

:mod:`~ppo_jax.core.trainer` builds the chunk (``iterations_per_chunk`` iterations of
rollout, GAE and the algorithm's update under one ``lax.scan``) from
:mod:`~ppo_jax.core.rollout`, :mod:`~ppo_jax.core.gae`, :mod:`~ppo_jax.core.losses`,
:mod:`~ppo_jax.core.networks` and :mod:`~ppo_jax.core.normalize`;
:mod:`~ppo_jax.core.evaluator` is the compiled evaluation of the deterministic policy.
Nothing here touches files, clocks or signals: that is :mod:`ppo_jax.host`.
"""
