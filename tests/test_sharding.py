"""The env batch split over host devices: placement, cross-device statistics, learning.

ppo_jax exposes one XLA:CPU host device per core (two on the CI machine), and the
trainer splits the env batch over them with ``shard_map``. The statistics that
span devices (observation moments, advantage normalisation) are checked against
numpy on the whole batch.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import SMALL as CFG  # test_trainer's small PointMass config
from jax.sharding import Mesh, PartitionSpec

import envs
import ppo_jax
from ppo_jax import TrainConfig, losses
from ppo_jax.core.normalize import RunningStats
from ppo_jax.core.normalize import update as update_stats
from ppo_jax.core.trainer import AXIS, make_train

pytestmark = pytest.mark.skipif(jax.local_device_count() < 2, reason="needs two host devices")


def sharded(fn, in_specs, out_specs):
    mesh = Mesh(np.array(jax.local_devices()[:2]), (AXIS,))
    return jax.jit(jax.shard_map(fn, mesh=mesh, in_specs=in_specs, out_specs=out_specs, check_vma=False))


def test_observation_statistics_merge_across_devices():
    rng = np.random.default_rng(0)
    prior = rng.normal(2.0, 3.0, (40, 5)).astype(np.float32)
    batch = rng.normal(-1.0, 0.5, (2, 30, 5)).astype(np.float32)  # two devices' halves
    stats = update_stats(RunningStats.create(5), jnp.asarray(prior))
    merged = sharded(
        lambda s, x: update_stats(s, x[0], AXIS),
        in_specs=(PartitionSpec(), PartitionSpec(AXIS)),
        out_specs=PartitionSpec(),
    )(stats, batch)
    everything = np.concatenate([prior, batch.reshape(-1, 5)]).astype(np.float64)
    np.testing.assert_allclose(merged.count, len(everything))
    np.testing.assert_allclose(merged.mean, everything.mean(0), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(merged.var, everything.var(0), rtol=1e-4)


def test_advantages_are_normalised_over_every_device():
    adv = np.random.default_rng(1).normal(3.0, 2.0, (2, 50)).astype(np.float32)
    adv[1] += 5.0  # the halves differ, so per-device statistics would be wrong
    out = sharded(
        lambda a: losses.normalize_advantages(a, axis_name=AXIS),
        in_specs=PartitionSpec(AXIS),
        out_specs=PartitionSpec(AXIS),
    )(adv)
    flat = adv.astype(np.float64).ravel()
    np.testing.assert_allclose(np.asarray(out).ravel(), (flat - flat.mean()) / flat.std(), rtol=1e-5, atol=1e-5)


def test_chunk_splits_the_env_batch_and_keeps_parameters_identical():
    trainer = make_train(TrainConfig(**CFG, num_devices=2))
    assert len(trainer.devices) == 2
    state = trainer.place(jax.jit(trainer.init)(jax.random.PRNGKey(0)))
    state, metrics = jax.jit(trainer.chunk, donate_argnums=0)(state)
    jax.block_until_ready(metrics)
    devices = set(trainer.devices)
    for leaf in jax.tree.leaves(state.env_state):
        assert leaf.sharding.device_set == devices
        assert {s.data.shape[0] for s in leaf.addressable_shards} == {CFG["num_envs"] // 2}, "half the envs each"
    for leaf in jax.tree.leaves(state.params):
        shards = [np.asarray(s.data) for s in leaf.addressable_shards]
        assert len(shards) == 2 and np.array_equal(shards[0], shards[1]), "parameters replicated and identical"
    assert metrics["episode/count"].shape == (CFG["iterations_per_chunk"],)


def test_device_count_must_divide_the_sizes():
    with pytest.raises(ValueError, match="num_devices=3 must divide num_envs=16"):
        TrainConfig(**CFG, num_devices=3)
    with pytest.raises(ValueError, match="num_devices=4 but only"):
        make_train(TrainConfig(**{**CFG, "num_envs": 64}, num_devices=4))


@pytest.mark.slow
def test_learns_pointmass_on_two_devices():
    """The preset, split over two devices, learns as on one (``test_trainer`` runs it on one)."""
    result = ppo_jax.train(ppo_jax.preset("pointmass", output_dir=None, progress=False, num_devices=2))
    first, last = result.evals["return"][0], result.evals["return"][-1]
    assert first < 40 and last >= 75, (first, last)


def test_the_sharded_chunk_is_traced_once():
    """``make_train`` traces no env step (``load`` and ``evaluate`` build one without
    tracing the chunk); compiling the sharded chunk traces the task's step once."""
    task = envs.make("pointmass")
    traces = []
    step = task.step
    task.step = lambda state, action: (traces.append(1), step(state, action))[1]
    trainer = make_train(TrainConfig(**CFG, num_devices=2), task)
    state = trainer.place(jax.jit(trainer.init)(jax.random.PRNGKey(0)))
    assert traces == []
    compiled = trainer.compile_chunk(state)
    assert len(traces) == 1
    assert tuple(sorted(compiled.out_info[1])) == trainer.metric_names
