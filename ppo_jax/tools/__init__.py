"""What one does with a trained run: score its policy (:mod:`~ppo_jax.tools.scoring`), render it
to a video (:mod:`~ppo_jax.tools.video`, on the OpenGL backend :mod:`~ppo_jax.tools.gl` picks),
export it as a jax.export artefact (:mod:`~ppo_jax.tools.export`) and plot its learning curves
(:mod:`~ppo_jax.tools.plot`); ``ppo_jax.evaluate``, ``ppo_jax.video``, ``ppo_jax.export`` and
``ppo_jax.plot`` are their command lines and API."""
