"""Checkpoints on their own, with nothing trained: leaves saved under their tree paths (a field
added to the train state later is filled in), the older positional format read by position,
a damaged newest step skipped for an older one (and no asyncio tracebacks on stderr), damage
told apart from a mismatch, and reading a directory that creates nothing in it."""

from __future__ import annotations

import json
import subprocess
import sys
import warnings
from pathlib import Path

import flax.struct
import jax
import numpy as np
import orbax.checkpoint as ocp
import pytest

from ppo_jax.host.checkpoint import (
    FORMAT,
    Checkpointer,
    CheckpointError,
    CheckpointMismatch,
    CheckpointUnreadable,
    CheckpointWarning,
)


@flax.struct.dataclass
class Old:
    params: dict
    count: jax.Array


@flax.struct.dataclass
class New:  # Old with a field added before `count`: by position every leaf after it moves
    params: dict
    extra: jax.Array
    count: jax.Array


def old_state(seed: int = 0) -> Old:
    rng = np.random.default_rng(seed)
    return Old(
        params={
            "policy": {
                "Dense_0": {"kernel": rng.normal(size=(3, 4)).astype(np.float32), "bias": np.zeros((4,), np.float32)}
            },
            "value": [rng.normal(size=(5,)).astype(np.float32), rng.integers(0, 9, (2, 2)).astype(np.int32)],
            "empty": np.zeros((2, 0, 3), np.float32),  # zero-size: not saved, rebuilt from the template
        },
        count=np.int32(seed + 7),
    )


def spec(state):
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(np.shape(x), np.asarray(x).dtype), state)


def assert_bits_equal(got, want) -> None:
    got, want = jax.tree.leaves(jax.device_get(got)), jax.tree.leaves(want)
    assert len(got) == len(want)
    for a, b in zip(got, want, strict=True):
        a, b = np.asarray(a), np.asarray(b)
        assert a.dtype == b.dtype and a.shape == b.shape
        assert a.tobytes() == b.tobytes()


def saved_names(step_dir: Path) -> set[str]:
    """The array names in a step's tree metadata, read from its JSON by hand."""
    meta = json.loads((step_dir / "default" / "_METADATA").read_text())
    return {".".join(str(k["key"]) for k in v["key_metadata"]) for v in meta["tree_metadata"].values()}


def test_leaves_are_saved_under_their_tree_paths_with_the_format_recorded(tmp_path):
    ck = Checkpointer(tmp_path / "c")
    try:
        ck.save(1, old_state(), {"num_devices": 1})
        assert ck.metadata() == {"num_devices": 1}  # the caller's record, without the format
    finally:
        ck.close()
    assert saved_names(tmp_path / "c" / "1") == {
        "params.policy.Dense_0.kernel",
        "params.policy.Dense_0.bias",
        "params.value.0",
        "params.value.1",
        "count",
    }
    record = json.loads((tmp_path / "c" / "1" / "_CHECKPOINT_METADATA").read_text())
    assert record["custom_metadata"] == {"num_devices": 1, "checkpoint_format": FORMAT} and FORMAT == 2


def test_a_field_added_after_the_checkpoint_is_taken_from_fill(tmp_path):
    saved = old_state(3)
    ck = Checkpointer(tmp_path / "c")
    ck.save(5, saved)
    ck.close()
    ck = Checkpointer(tmp_path / "c", read_only=True)
    try:
        template = spec(New(params=saved.params, extra=np.zeros((6,), np.float32), count=saved.count))
        with pytest.raises(CheckpointMismatch, match=r"lacks the leaves extra .*pass fill="):
            ck.restore(template)
        fresh = New(
            params=jax.tree.map(np.ones_like, saved.params), extra=np.arange(6, dtype=np.float32), count=np.int32(0)
        )
        calls = []
        with pytest.warns(CheckpointWarning, match=r"checkpoint .*/5 lacks extra; took them from fill"):
            step, got = ck.restore_latest(template, fill=lambda: calls.append(1) or fresh)
        assert step == 5 and calls == [1]
        assert isinstance(got, New)
        assert_bits_equal(got.params, saved.params)
        assert_bits_equal(got.count, saved.count)
        assert_bits_equal(got.extra, fresh.extra)
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # nothing missing: no warning, and fill is not called
            assert_bits_equal(ck.restore(spec(saved), fill=lambda: calls.append(2)), saved)
        assert calls == [1]
    finally:
        ck.close()


def write_positional(directory: Path, state) -> None:
    """A checkpoint as ppo_jax wrote them before path names: leaves by position, zero-size
    ones left out (their numbers skipped), no format in the metadata."""
    leaves = jax.tree.leaves(state)
    payload = {f"leaf_{i:05d}": leaf for i, leaf in enumerate(leaves) if np.size(leaf) > 0}
    options = ocp.CheckpointManagerOptions(max_to_keep=3, create=True, enable_async_checkpointing=False)
    manager = ocp.CheckpointManager(directory, options=options)
    manager.save(4, args=ocp.args.StandardSave(payload), force=True, custom_metadata={"num_devices": 1})
    manager.wait_until_finished()
    manager.close()


def test_an_old_positional_checkpoint_is_read_by_position(tmp_path):
    saved = old_state(1)
    write_positional(tmp_path / "old", saved)
    # params.empty (zero-size) is leaf 0: not written, its number skipped
    assert saved_names(tmp_path / "old" / "4") == {f"leaf_{i:05d}" for i in range(1, 6)}
    ck = Checkpointer(tmp_path / "old", read_only=True)
    try:
        assert ck.metadata() == {"num_devices": 1}
        assert_bits_equal(ck.restore(spec(saved)), saved)
        grown = spec(New(params=saved.params, extra=np.zeros((6,), np.float32), count=saved.count))
        with pytest.raises(CheckpointMismatch, match=r"old positional format .* 5 leaves do not fit .* 6"):
            ck.restore(grown, fill=New(params=saved.params, extra=np.zeros((6,), np.float32), count=saved.count))
    finally:
        ck.close()


#: Saves three steps of a 40-leaf state (values differing by step), damages the newest one as
#: argv[2] says and restores: prints the step and whether the values are that step's.
#: Many leaves: the reads still in flight when one fails are what used to print asyncio's
#: "Event loop is closed" tracebacks.
DAMAGE = """
import glob, json, os, shutil, sys
import numpy as np
from ppo_jax.host.checkpoint import Checkpointer, CheckpointUnreadable

directory, how = sys.argv[1], sys.argv[2]
state = lambda step: {f"w{i}": np.full((32, 16 + i), step * 100.0 + i, np.float32) for i in range(40)}
ck = Checkpointer(directory)
for step in (1, 2, 3):
    ck.save(step, state(step))
ck.close()

def damage(step):
    item = os.path.join(directory, str(step), "default")
    data = sorted(glob.glob(os.path.join(item, "d", "*")))
    assert data, os.listdir(item)
    if how == "truncate":
        for f in data:
            os.truncate(f, os.path.getsize(f) // 2)
    elif how == "delete":
        os.remove(data[0])
    elif how == "json":
        with open(os.path.join(item, "_METADATA"), "w") as f:
            f.write('{"tree_metadata": {')
    elif how == "item":
        shutil.rmtree(item)
    elif how == "empty":  # every file of the step cut to nothing, its checkpoint record included
        for f in glob.glob(os.path.join(directory, str(step), "**"), recursive=True):
            if os.path.isfile(f):
                os.truncate(f, 0)

damage(3)
ck = Checkpointer(directory, read_only=True)
template = {k: np.zeros_like(v) for k, v in state(0).items()}
step, got = ck.restore_latest(template)
same = all(np.array_equal(np.asarray(got[k]), v) for k, v in state(step).items())
damage(2)
damage(1)
try:
    ck.restore(template)
    everything = "restored"
except CheckpointUnreadable as err:
    everything = str(err)
ck.close()
print(json.dumps({"step": step, "same": same, "all_damaged": everything}))
"""


@pytest.mark.parametrize("how", ["truncate", "delete", "json", "item", "empty"])
def test_a_damaged_newest_step_falls_back_to_the_previous_one_quietly(how, tmp_path, subprocess_env):
    directory = tmp_path / "c"
    out = subprocess.run(
        [sys.executable, "-c", DAMAGE, str(directory), how],
        capture_output=True,
        text=True,
        env=subprocess_env,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got["step"] == 2 and got["same"]
    skipped = [ln for ln in out.stderr.splitlines() if "CheckpointWarning" in ln]
    assert len(skipped) == 1 and f"skipped checkpoint {directory}/3 cannot be read" in skipped[0], out.stderr
    assert "restored the older checkpoint 2" in skipped[0]
    assert "Event loop is closed" not in out.stderr and "Traceback" not in out.stderr, out.stderr
    assert "absl" not in out.stderr, out.stderr  # orbax's notes on a read-only manager are not the user's
    assert got["all_damaged"].startswith(f"no checkpoint in {directory} can be read (steps [1, 2, 3])")
    for step in (1, 2, 3):
        assert f"checkpoint {directory}/{step} cannot be read" in got["all_damaged"]


def test_damage_and_mismatch_are_told_apart_and_a_mismatch_is_not_skipped(tmp_path):
    state = old_state()
    ck = Checkpointer(tmp_path / "c", log=(lines := []).append)
    try:
        for step in (1, 2, 3):
            ck.save(step, state)
        wider = spec(old_state()).replace(count=jax.ShapeDtypeStruct((2,), np.int32))
        with pytest.raises(
            CheckpointMismatch,
            match=r"/3 does not match this configuration: count is int32\[\] there and int32\[2\] here",
        ):
            ck.restore(wider)
        fewer = spec(Old(params={k: v for k, v in state.params.items() if k != "value"}, count=state.count))
        with pytest.raises(CheckpointMismatch, match=r"leaves this train state lacks: params.value.0, params.value.1"):
            ck.restore(fewer)
        (tmp_path / "c" / "3" / "default" / "_METADATA").write_text("not json")
        with pytest.raises(CheckpointUnreadable, match=r"/3 cannot be read \(its files are damaged or missing"):
            ck.restore(spec(state), step=3)  # a step asked for is not replaced by another
        assert not lines
        with pytest.raises(CheckpointMismatch, match=r"/2 does not match"):  # 3 skipped, 2 readable: raised
            ck.restore(wider)
        assert len(lines) == 1 and lines[0].startswith(f"warning: skipped checkpoint {tmp_path / 'c'}/3 cannot be read")
        with pytest.raises(CheckpointError, match=r"no checkpoint 7 in .*it keeps steps \[1, 2, 3\]"):
            ck.restore(spec(state), step=7)
    finally:
        ck.close()


def listing(root: Path) -> dict[str, tuple[int, int]]:
    return {str(p.relative_to(root)): (p.stat().st_size, p.stat().st_mtime_ns) for p in sorted(root.rglob("*"))}


def test_reading_creates_nothing(tmp_path):
    with pytest.raises(CheckpointError, match=r"no checkpoint in .*was the run saved"):
        Checkpointer(tmp_path / "run" / "checkpoints", read_only=True)
    assert not (tmp_path / "run").exists()
    ck = Checkpointer(tmp_path / "c")
    ck.save(1, old_state())
    ck.close()
    before = listing(tmp_path)
    ck = Checkpointer(tmp_path / "c", read_only=True)
    try:
        assert_bits_equal(ck.restore(spec(old_state())), old_state())
        assert ck.metadata() == {}
        with pytest.raises(CheckpointError, match="read-only"):
            ck.save(2, old_state())
    finally:
        ck.close()
    assert listing(tmp_path) == before
    empty = tmp_path / "empty"
    empty.mkdir()
    ck = Checkpointer(empty, read_only=True)
    try:
        with pytest.raises(CheckpointError, match="no checkpoint in .*was the run saved"):
            ck.restore(spec(old_state()))
    finally:
        ck.close()
    assert list(empty.iterdir()) == []
