"""The MJX backend of the MuJoCo tasks (:class:`envs.mujoco.MujocoEnv`, ``backend="mjx"``):
MuJoCo's JAX port, float32, traced into the program like any JAX code, under
``jax.vmap`` one environment at a time; runs wherever JAX does, GPUs included.
Its counterpart on MuJoCo's C engine is :mod:`envs.native`."""

from __future__ import annotations

import contextlib
import io
from typing import Any

import jax
import jax.numpy as jnp

# MJX prints "Failed to import warp" to stdout when its optional GPU backend is
# absent; the JAX implementation is what runs here, so keep the message out of logs.
with contextlib.redirect_stdout(io.StringIO()):
    from mujoco import mjx

from envs.base import MAXVAL, State


class MjxPhysics:
    """The MJX backend of a :class:`~envs.mujoco.MujocoEnv`: ``State.physics`` is an ``mjx.Data``."""

    def __init__(self, task: Any):
        self.task = task
        # mjx's default device is jax.devices()[0], which is process 0's in a multi-process run.
        self.device = jax.local_devices()[0]
        self.model: mjx.Model = mjx.put_model(task.mj_model, device=self.device)
        self._rne = "cfrc_ext" in task.fields

    def reset(self, qpos: jax.Array, qvel: jax.Array, key: jax.Array, qacc_warmstart: jax.Array | None = None) -> State:
        task = self.task
        data = self._init_data(qpos, qvel)
        if qacc_warmstart is not None:
            data = data.replace(qacc_warmstart=jnp.asarray(qacc_warmstart, jnp.float32))
        zero, no = jnp.zeros((), jnp.float32), jnp.zeros((), bool)
        metrics = {**_float32(task.reset_metrics(data, jnp)), "physics_resets": zero}
        return State(data, task.observe(data, jnp).astype(jnp.float32), zero, no, metrics, key, truncated=no)

    def step(self, state: State, action: jax.Array) -> State:
        task = self.task
        data0 = state.physics
        data = data0.replace(ctrl=jnp.asarray(action, jnp.float32))
        data = jax.lax.fori_loop(0, task.frame_skip, lambda _, d: mjx.step(self.model, d), data)
        if self._rne:  # Gymnasium calls mj_rnePostConstraint after every step
            data = mjx.rne_postconstraint(self.model, data)
        reward, terminated, metrics = task.transition(data0, data, action, jnp)
        obs = task.observe(data, jnp).astype(jnp.float32)
        reward = jnp.asarray(reward, jnp.float32)
        # A step that leaves the physics non-finite or beyond mjMAXVAL is undone and truncated,
        # as on native (docs/ARCHITECTURE.md#when-a-physics-step-fails).
        failed = ~(
            jnp.all(jnp.abs(data.qpos) <= MAXVAL)
            & jnp.all(jnp.abs(data.qvel) <= MAXVAL)
            & jnp.all(jnp.isfinite(obs))
            & jnp.isfinite(reward)
        )
        keep = lambda ok, bad: jnp.where(failed, bad, ok)  # noqa: E731
        metrics = {k: keep(v, 0.0) for k, v in _float32(metrics).items()}
        return state.replace(
            physics=jax.tree.map(keep, data, data0),
            obs=keep(obs, state.obs),
            reward=keep(reward, 0.0),
            terminated=jnp.asarray(terminated, bool) & ~failed,
            truncated=failed,
            metrics={**metrics, "physics_resets": failed.astype(jnp.float32)},
        )

    def _init_data(self, qpos: jax.Array, qvel: jax.Array) -> mjx.Data:
        """Fresh data at ``(qpos, qvel)``, with derived quantities (``mj_forward``) where
        :attr:`~envs.mujoco.MujocoEnv.reset_forward` asks for them.

        MJX's kinematics writes normalized quaternions back into ``qpos``;
        ``mj_forward`` does not, so the given ``qpos`` is put back afterwards
        (Gymnasium's reset observation shows the noisy, unnormalized one).
        """
        qpos = jnp.asarray(qpos, jnp.float32)
        data = mjx.make_data(self.model, device=self.device)
        data = data.replace(qpos=qpos, qvel=jnp.asarray(qvel, jnp.float32))
        if not self.task.reset_forward:
            return data
        data = mjx.forward(self.model, data)
        return data.replace(qpos=qpos)


def _float32(metrics: dict[str, Any]) -> dict[str, jax.Array]:
    return {k: jnp.asarray(v, jnp.float32) for k, v in metrics.items()}
