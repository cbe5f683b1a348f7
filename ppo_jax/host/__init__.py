"""The host: the one loop around the compiled chunk, for one run or K stacked runs.

:mod:`~ppo_jax.host.loop` is the loop (resume, evaluation, logs, saves, signals,
divergence, progress, results); :mod:`~ppo_jax.host.run` and
:mod:`~ppo_jax.host.sweep` build the program it drives (one run; K runs under
``jax.vmap``); :mod:`~ppo_jax.host.rundir`, :mod:`~ppo_jax.host.signals`,
:mod:`~ppo_jax.host.logs`, :mod:`~ppo_jax.host.checkpoint` and
:mod:`~ppo_jax.host.distributed` are the pieces it is made of.
"""
