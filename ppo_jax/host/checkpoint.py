"""Saving and restoring the whole train state with orbax.

Each non-empty leaf is saved under the name of its path in the state's tree
(``params.policy.Dense_0.kernel``, ``obs_stats.mean``, ...; :func:`leaf_names`),
and restored by that name, so a field added to the train state later leaves
older checkpoints readable: the leaves a checkpoint lacks are taken from
``fill`` (a fresh state) with a warning. Zero-size leaves (an MJX ``Data`` has
several, e.g. ``mocap_pos`` of shape ``[B, 0, 3]``) carry no data and are
rebuilt from the template on restore, since orbax refuses to write them.
Checkpoints of format 1 (before names: ``leaf_00000``, ``leaf_00001``, ... by
position) are read positionally when their leaves fit the template.

Each save is atomic: orbax writes into a temporary directory and renames it
when it is complete, so a process killed during a write (``kill -9``
included; ``tests/test_crash.py`` does it) leaves the previous checkpoint the
latest loadable one. A checkpoint damaged afterwards (a truncated or deleted
file, garbled JSON) is :class:`CheckpointUnreadable`; restoring the latest
step then falls back to the older ones kept (``max_to_keep``), saying which
steps it skipped and why. A readable checkpoint of another structure is
:class:`CheckpointMismatch` and is never skipped (every step of a run has the
same structure: an older one would not fit either).

With several processes (:mod:`ppo_jax.host.distributed`) every process saves
and restores its share of the state into the same directory, which all of
them must see. Each checkpoint carries a small JSON record
(:meth:`Checkpointer.metadata`), e.g. the device count it was saved from,
beside the checkpoint format (:data:`FORMAT`).

Warnings (a skipped step, leaves filled in) go to the ``log`` callable given
to :class:`Checkpointer`, or else to :func:`warnings.warn` as a
:class:`CheckpointWarning`.
"""

from __future__ import annotations

import contextlib
import json
import logging
import re
import sys
import threading
import traceback
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

#: The checkpoint format this module writes (recorded in each checkpoint's custom metadata
#: under :data:`FORMAT_KEY`): 2, leaves named by their tree path. Format 1 (no record) named
#: them by position.
FORMAT = 2
FORMAT_KEY = "checkpoint_format"
_POSITIONAL = re.compile(r"leaf_(\d{5})")


class CheckpointError(RuntimeError):
    """A checkpoint is missing, cannot be read, or does not fit the run's configuration."""


class CheckpointUnreadable(CheckpointError):
    """A checkpoint's files are damaged or missing."""


class CheckpointMismatch(CheckpointError):
    """A checkpoint is readable but holds another structure or other shapes than the template."""


class CheckpointWarning(UserWarning):
    """A step was skipped as unreadable, or leaves a checkpoint lacks were filled in."""


def _key_name(key: Any) -> str:
    for attr in ("name", "key", "idx"):
        if hasattr(key, attr):
            return str(getattr(key, attr))
    return str(key)


def leaf_names(state: Any) -> list[str]:
    """Every leaf's name in checkpoints: its tree path's keys joined by ``.``
    (``params.policy.Dense_0.kernel``), ``state`` for a bare array. Raises ``ValueError``
    when two leaves would get one name (a dict key containing ``.``)."""
    paths = [path for path, _ in jax.tree_util.tree_flatten_with_path(state)[0]]
    names = [".".join(_key_name(k) for k in path) or "state" for path in paths]
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        raise ValueError(f"leaves of the state share the checkpoint names {dup}; rename the keys containing '.'")
    return names


def _payload(state: Any) -> dict[str, Any]:
    return {n: leaf for n, leaf in zip(leaf_names(state), jax.tree.leaves(state), strict=True) if np.size(leaf) > 0}


def _target(leaf: Any) -> Any:
    """Where ``leaf`` is restored: its own sharding if it has one (with several processes each
    restores its share), else the default device. Never the saved layout, which names the
    devices of the run that saved it (another process count, another machine)."""
    sharding = getattr(leaf, "sharding", None)
    return sharding if sharding is not None else jax.sharding.SingleDeviceSharding(jax.local_devices()[0])


def _spec(shape: Any, dtype: Any) -> str:
    return f"{np.dtype(dtype).name}[{','.join(str(int(d)) for d in shape)}]"


def _first_line(err: BaseException) -> str:
    if isinstance(err, json.JSONDecodeError):
        return f"a JSON file of it is garbled: {err}"
    text = str(err).strip().splitlines()
    line = text[0] if text else type(err).__name__
    return line if len(line) <= 300 else line[:300] + "..."


def _names(names: list[str], most: int = 8) -> str:
    shown = ", ".join(names[:most])
    return shown + (f" and {len(names) - most} more" if len(names) > most else "")


# orbax runs each restore in a fresh asyncio loop and closes it when the restore ends. When one
# read fails, the reads still in flight in tensorstore's threads complete after the close, and
# their completion callbacks (``loop.call_soon_threadsafe``) raise "Event loop is closed" into
# sys.unraisablehook: a dozen tracebacks on stderr after the error has been reported. Those reads
# belong to a restore that has already failed; the filter drops exactly these and passes every
# other unraisable exception to the hook that was there before.
_hook_lock = threading.Lock()


def _is_closed_loop_callback(unraisable: Any) -> bool:
    exc = unraisable.exc_value
    if not isinstance(exc, RuntimeError) or str(exc) != "Event loop is closed":
        return False
    frames = [f.name for f in traceback.extract_tb(unraisable.exc_traceback)]
    return "call_soon_threadsafe" in frames


def _install_loop_filter() -> None:
    with _hook_lock:
        current = sys.unraisablehook
        if getattr(current, "_ppo_jax_closed_loop_filter", False):
            return

        def hook(unraisable: Any) -> None:
            if not _is_closed_loop_callback(unraisable):
                current(unraisable)

        hook._ppo_jax_closed_loop_filter = True  # type: ignore[attr-defined]
        sys.unraisablehook = hook
        logging.getLogger("asyncio").addFilter(_UnretrievedRead())


class _UnretrievedRead(logging.Filter):
    """Drops asyncio's ``Task exception was never retrieved`` for a tensorstore read of a failed
    restore (the sibling reads of the one that failed, collected later): the restore has
    reported the damage already. Every other asyncio record passes."""

    def filter(self, record: logging.LogRecord) -> bool:
        exc = record.exc_info[1] if record.exc_info else None
        unretrieved = str(record.msg).startswith("Task exception was never retrieved")
        return not (unretrieved and exc is not None and "tensorstore_spec" in str(exc))


class _DropAll(logging.Filter):
    """Drops every record: orbax's own lines about a step it cannot read (``ERROR:absl:Failed to
    json parse ...``), which the restore reports itself, in one message that says what to do."""

    def filter(self, record: logging.LogRecord) -> bool:
        return False


@contextlib.contextmanager
def _quiet_orbax() -> Iterator[None]:
    quiet, logger = _DropAll(), logging.getLogger("absl")
    logger.addFilter(quiet)
    try:
        yield
    finally:
        logger.removeFilter(quiet)


def committed_steps(directory: str | Path) -> list[int]:
    """The checkpoints under ``directory`` whose write was committed (orbax names a step's
    directory by its bare number only once it is complete), oldest first; read from the
    directory alone, without opening a manager."""
    directory = Path(directory)
    if not directory.is_dir():
        return []
    return sorted(int(p.name) for p in directory.iterdir() if p.name.isdigit() and p.is_dir())


class Checkpointer:
    """Keeps the ``max_to_keep`` newest train states under ``directory``, keyed by iteration.

    ``read_only=True`` reads a run without creating or changing anything in it (a missing
    ``directory`` is a :class:`CheckpointError`); :meth:`save` then refuses. ``log`` receives
    the warnings (skipped steps, filled-in leaves); without it they are
    :class:`CheckpointWarning` s.
    """

    def __init__(
        self,
        directory: str | Path,
        max_to_keep: int = 3,
        *,
        read_only: bool = False,
        log: Callable[[str], Any] | None = None,
    ):
        self.directory = Path(directory).absolute()
        self.read_only = read_only
        self._log = log
        if read_only and not self.directory.is_dir():
            raise CheckpointError(
                f"no checkpoint in {self.directory.parent if self.directory.name == 'checkpoints' else self.directory} "
                f"({self.directory} does not exist); was the run saved (it saves at the end)?"
            )
        options = ocp.CheckpointManagerOptions(
            max_to_keep=None if read_only else max_to_keep,
            save_interval_steps=0 if read_only else 1,  # what orbax sets for read_only, saying so
            create=not read_only,
            read_only=read_only,
            enable_async_checkpointing=False,
        )
        # Quiet: orbax notes that a read-only manager is read-only, and logs the records of
        # damaged steps it reads here, which a restore reports itself.
        with _quiet_orbax():
            self._manager = ocp.CheckpointManager(
                self.directory, options=options, item_handlers=ocp.StandardCheckpointHandler()
            )

    def latest_step(self) -> int | None:
        return self._manager.latest_step()

    def all_steps(self) -> list[int]:
        """The steps kept, oldest first."""
        return sorted(self._manager.all_steps())

    def committed_latest(self) -> int | None:
        """The newest checkpoint whose write was committed, read from the directory
        (:func:`committed_steps`), not from this manager's record: when a collective fails in
        the middle of a multi-process save, the two can differ."""
        return max(committed_steps(self.directory), default=None)

    def save(self, step: int, state: Any, metadata: dict[str, Any] | None = None) -> None:
        """Writes ``state`` (and the JSON-able ``metadata``) as checkpoint ``step``."""
        if self.read_only:
            raise CheckpointError(f"{self.directory} was opened read-only; open it with read_only=False to save")
        record = {**(metadata or {}), FORMAT_KEY: FORMAT}
        if step in self._manager.all_steps():
            # A step saved again replaces the old one: a sweep's run that was ahead of the others
            # when the sweep resumed at their common step, or a damaged step a restore skipped.
            self._manager.delete(step)
        self._manager.save(step, args=ocp.args.StandardSave(_payload(state)), force=True, custom_metadata=record)
        self._manager.wait_until_finished()

    def _custom(self, step: int) -> dict[str, Any]:
        _install_loop_filter()
        try:
            return dict(self._manager.metadata(step).custom_metadata or {})
        except Exception:  # noqa: BLE001  (a damaged step's record: reported by restore, not here)
            return {}

    def metadata(self, step: int | None = None) -> dict[str, Any]:
        """The record saved with checkpoint ``step`` (default: the latest), without the format;
        ``{}`` if none or if it cannot be read."""
        step = self.latest_step() if step is None else step
        if step is None:
            return {}
        return {k: v for k, v in self._custom(step).items() if k != FORMAT_KEY}

    def _warn(self, message: str) -> None:
        if self._log is not None:
            self._log(f"warning: {message}")
        else:
            warnings.warn(message, CheckpointWarning, stacklevel=4)

    def restore(self, template: Any, step: int | None = None, *, fill: Any = None) -> Any:
        """Restores into the structure of ``template`` (arrays or ``ShapeDtypeStruct``s).

        ``step=None`` restores the newest step that can be read, skipping (with a warning that
        names each and why) the newer ones that cannot (:meth:`restore_latest` also gives the
        step). ``fill`` (a state with ``template``'s structure, or a callable returning one,
        called only when needed) supplies the leaves the checkpoint lacks (fields added to the
        train state after it was written), with a warning naming them.

        Raises :class:`CheckpointError` when there is no checkpoint (or no ``step``),
        :class:`CheckpointUnreadable` when the step (``step=None``: every step) cannot be read,
        and :class:`CheckpointMismatch` when a readable checkpoint has other shapes or leaves
        than ``template`` (or lacks leaves and there is no ``fill``).
        """
        if step is None:
            return self.restore_latest(template, fill=fill)[1]
        if step not in self._manager.all_steps():
            kept = self.all_steps()
            raise CheckpointError(
                f"no checkpoint {step} in {self.directory}"
                + (f"; it keeps steps {kept}: pass one of them" if kept else self._never_saved())
            )
        return self._restore_step(template, step, fill)

    def restore_latest(self, template: Any, *, fill: Any = None) -> tuple[int, Any]:
        """``(step, state)`` of the newest step that can be read; see :meth:`restore`."""
        with _quiet_orbax():
            return self._restore_latest(template, fill)

    def _restore_latest(self, template: Any, fill: Any) -> tuple[int, Any]:
        steps = sorted(self._manager.all_steps(), reverse=True)
        if not steps:
            raise CheckpointError(f"no checkpoint in {self.directory}{self._never_saved()}")
        problems: list[str] = []
        for step in steps:
            try:
                state = self._restore_step(template, step, fill)
            except CheckpointUnreadable as err:
                problems.append(str(err))
                continue
            except CheckpointError:
                for problem in problems:
                    self._warn(f"skipped {problem}; tried the older checkpoint {step}")
                raise
            for problem in problems:
                self._warn(f"skipped {problem}; restored the older checkpoint {step}")
            return step, state
        raise CheckpointUnreadable(
            f"no checkpoint in {self.directory} can be read (steps {sorted(steps)}): "
            + "; ".join(problems)
            + "; restore the directory from a copy, or start a new run"
        )

    def _never_saved(self) -> str:
        return "; was the run saved (it saves at the end)?"

    def _restore_step(self, template: Any, step: int, fill: Any) -> Any:
        with _quiet_orbax():
            return self._read_step(template, step, fill)

    def _read_step(self, template: Any, step: int, fill: Any) -> Any:
        where = self.directory / str(step)
        _install_loop_filter()
        try:
            saved_meta = self._manager.item_metadata(step)
            saved_tree = getattr(saved_meta, "tree", saved_meta)
            if not saved_tree:
                raise ValueError("it holds no arrays (its item directory is missing or empty)")
            saved = {k: (tuple(v.shape), np.dtype(v.dtype)) for k, v in dict(saved_tree).items()}
        except Exception as err:  # noqa: BLE001  (tensorstore, JSON and OS errors alike)
            raise CheckpointUnreadable(
                f"checkpoint {where} cannot be read (its files are damaged or missing: {_first_line(err)})"
            ) from err
        fmt = self._custom(step).get(FORMAT_KEY)
        if isinstance(fmt, int) and fmt > FORMAT:
            raise CheckpointMismatch(
                f"checkpoint {where} has format {fmt}, newer than this ppo_jax's {FORMAT}; "
                "read it with the ppo_jax version that wrote it (or a newer one)"
            )
        leaves, treedef = jax.tree.flatten(template)
        names = leaf_names(template)
        positional = fmt is None and all(_POSITIONAL.fullmatch(k) for k in saved)
        keys = self._positional_keys(where, leaves, saved) if positional else names
        wanted = {key: (name, leaf) for key, name, leaf in zip(keys, names, leaves, strict=True) if np.size(leaf) > 0}
        _check_fits(where, saved, wanted)
        missing = [k for k in wanted if k not in saved]
        filled = self._fill(where, template, fill, [wanted[k][0] for k in missing]) if missing else {}
        abstract = {
            k: jax.ShapeDtypeStruct(np.shape(leaf), leaf.dtype, sharding=_target(leaf))
            for k, (_, leaf) in wanted.items()
            if k in saved
        }
        try:
            restored = self._manager.restore(step, args=ocp.args.StandardRestore(abstract))
        except Exception as err:  # noqa: BLE001  (its structure was read above: the data is damaged)
            raise CheckpointUnreadable(
                f"checkpoint {where} cannot be read (its files are damaged or missing: {_first_line(err)})"
            ) from err
        out = []
        for key, name, leaf in zip(keys, names, leaves, strict=True):
            if np.size(leaf) == 0:
                out.append(jnp.zeros(np.shape(leaf), leaf.dtype))
            elif key in restored:
                out.append(restored[key])
            else:
                out.append(jax.device_put(filled[name], _target(leaf)))
        return jax.tree.unflatten(treedef, out)

    def _positional_keys(self, where: Path, leaves: list[Any], saved: dict[str, Any]) -> list[str]:
        """Format 1's names of the template's leaves, when its leaves fit them one for one."""
        keys = [f"leaf_{i:05d}" for i in range(len(leaves))]
        fits = {k for k, leaf in zip(keys, leaves, strict=True) if np.size(leaf) > 0} == set(saved) and all(
            saved[k] == (tuple(np.shape(leaf)), np.dtype(leaf.dtype))
            for k, leaf in zip(keys, leaves, strict=True)
            if np.size(leaf) > 0
        )
        if not fits:
            raise CheckpointMismatch(
                f"checkpoint {where} is of the old positional format (format 1: leaves named leaf_00000, "
                f"leaf_00001, ... by position; written by ppo_jax before path-named checkpoints) and its "
                f"{len(saved)} leaves do not fit this train state's {sum(np.size(x) > 0 for x in leaves)} "
                "one for one; continue it with the ppo_jax version that wrote it (a resume there saves it "
                "again in that format), or start a new run"
            )
        return keys

    def _fill(self, where: Path, template: Any, fill: Any, missing: list[str]) -> dict[str, Any]:
        if fill is None:
            raise CheckpointMismatch(
                f"checkpoint {where} lacks the leaves {_names(missing)} of this train state (fields added "
                "after it was written); pass fill= (a fresh state to take them from), or continue it with "
                "the ppo_jax version that wrote it"
            )
        source = fill() if callable(fill) else fill
        if jax.tree.structure(source) != jax.tree.structure(template):
            raise ValueError("fill must have the template's tree structure (a state of this configuration)")
        self._warn(f"checkpoint {where} lacks {_names(missing)}; took them from fill (a fresh state)")
        values = dict(zip(leaf_names(source), jax.tree.leaves(source), strict=True))
        return {name: values[name] for name in missing}

    def close(self) -> None:
        self._manager.close()


def _check_fits(where: Path, saved: dict[str, Any], wanted: dict[str, Any]) -> None:
    """Refuses a checkpoint whose leaves (``saved``: key -> (shape, dtype)) do not fit the train
    state's (``wanted``: key -> (name, leaf)), naming the first that differ."""
    extra = sorted(set(saved) - set(wanted))
    wrong = [
        f"{wanted[k][0]} is {_spec(*saved[k])} there and {_spec(np.shape(wanted[k][1]), wanted[k][1].dtype)} here"
        for k in wanted
        if k in saved and saved[k] != (tuple(np.shape(wanted[k][1])), np.dtype(wanted[k][1].dtype))
    ]
    if wrong or extra:
        detail = "; ".join(wrong[:4]) + (f" (and {len(wrong) - 4} more)" if len(wrong) > 4 else "")
        if extra:
            detail += ("; " if detail else "") + f"it has leaves this train state lacks: {_names(extra)}"
        raise CheckpointMismatch(
            f"checkpoint {where} does not match this configuration: {detail}. It was made with other "
            "sizes, another task or algorithm, or by a ppo_jax version whose train state differs; "
            "continue it with the settings and the version that wrote it, or start a new run"
        )
