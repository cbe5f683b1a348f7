"""Saving and restoring the whole train state with orbax.

The state is flattened to its leaves; zero-size leaves (an MJX ``Data`` has
several, e.g. ``mocap_pos`` of shape ``[B, 0, 3]``) carry no data and are
rebuilt from the template on restore, since orbax refuses to write them.
Each save is atomic: orbax writes into a temporary directory and renames it
when it is complete, so a process killed during a write (``kill -9``
included; ``tests/test_crash.py`` does it) leaves the previous checkpoint the
latest loadable one. With several processes (:mod:`ppo_jax.host.distributed`)
every process saves and restores its share of the state into the same
directory, which all of them must see. Each checkpoint carries a small JSON record
(:meth:`Checkpointer.metadata`), e.g. the device count it was saved from.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp


class CheckpointError(RuntimeError):
    """A checkpoint is missing or does not fit the run's configuration."""


def _payload(state: Any) -> dict[str, Any]:
    leaves = jax.tree.leaves(state)
    return {f"leaf_{i:05d}": leaf for i, leaf in enumerate(leaves) if np.size(leaf) > 0}


def _target(leaf: Any) -> Any:
    """Where ``leaf`` is restored: its own sharding if it has one (with several processes each
    restores its share), else the default device. Never the saved layout, which names the
    devices of the run that saved it (another process count, another machine)."""
    sharding = getattr(leaf, "sharding", None)
    return sharding if sharding is not None else jax.sharding.SingleDeviceSharding(jax.local_devices()[0])


class Checkpointer:
    """Keeps the ``max_to_keep`` newest train states under ``directory``, keyed by iteration."""

    def __init__(self, directory: str | Path, max_to_keep: int = 3):
        self.directory = Path(directory).absolute()
        options = ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True, enable_async_checkpointing=False)
        self._manager = ocp.CheckpointManager(self.directory, options=options)

    def latest_step(self) -> int | None:
        return self._manager.latest_step()

    def committed_latest(self) -> int | None:
        """The newest checkpoint whose write was committed, read from the directory (orbax gives
        a step's directory its bare number only on commit), not from this manager's record:
        when a collective fails in the middle of a multi-process save, the two can differ."""
        steps = [int(p.name) for p in self.directory.iterdir() if p.name.isdigit()] if self.directory.is_dir() else []
        return max(steps, default=None)

    def save(self, step: int, state: Any, metadata: dict[str, Any] | None = None) -> None:
        """Writes ``state`` (and the JSON-able ``metadata``) as checkpoint ``step``."""
        self._manager.save(step, args=ocp.args.StandardSave(_payload(state)), force=True, custom_metadata=metadata)
        self._manager.wait_until_finished()

    def metadata(self, step: int | None = None) -> dict[str, Any]:
        """The record saved with checkpoint ``step`` (default: the latest); ``{}`` if none."""
        step = self.latest_step() if step is None else step
        if step is None:
            return {}
        return dict(self._manager.metadata(step).custom_metadata or {})

    def restore(self, template: Any, step: int | None = None) -> Any:
        """Restores into the structure of ``template`` (arrays or ``ShapeDtypeStruct``s)."""
        step = self.latest_step() if step is None else step
        if step is None:
            raise CheckpointError(f"no checkpoint in {self.directory}; was the run saved (it saves at the end)?")
        leaves, treedef = jax.tree.flatten(template)
        abstract = {
            k: jax.ShapeDtypeStruct(np.shape(v), v.dtype, sharding=_target(v)) for k, v in _payload(template).items()
        }
        try:
            restored = self._manager.restore(step, args=ocp.args.StandardRestore(abstract))
        except (ValueError, KeyError, FileNotFoundError) as err:
            raise CheckpointError(
                f"checkpoint {self.directory / str(step)} does not match this configuration: it was made "
                "with other sizes, another task or algorithm, or by a ppo_jax version whose train state "
                "differs (0.3.0 added the reward_clip hyperparameter); continue it with the settings and "
                f"the version that wrote it, or start a new run. ({str(err).splitlines()[0]})"
            ) from err
        out = [
            restored[f"leaf_{i:05d}"] if np.size(leaf) > 0 else jnp.zeros(np.shape(leaf), leaf.dtype)
            for i, leaf in enumerate(leaves)
        ]
        return jax.tree.unflatten(treedef, out)

    def close(self) -> None:
        self._manager.close()
