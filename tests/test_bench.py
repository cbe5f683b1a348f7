"""scripts/bench.py measures a fixed, named layout, not whatever the task's preset is, and
``--memory`` reads a compiled program's buffers.

Imports the script as a module and builds configs; only the memory test compiles (tiny
pointmass programs), and nothing here runs a benchmark.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

import ppo_jax
from ppo_jax.presets import PRESETS

SCRIPT = Path(__file__).resolve().parent.parent / "scripts" / "bench.py"
PEERS = ("brax", "stable_baselines3", "envpool")  # the bench's optional peers


@pytest.fixture(scope="module")
def bench():
    """The script as a module, imported with its optional peers made unimportable."""
    saved = {name: sys.modules.get(name) for name in PEERS}
    sys.modules.update(dict.fromkeys(PEERS))  # None in sys.modules: ``import name`` raises ImportError
    try:
        spec = importlib.util.spec_from_file_location("bench_under_test", SCRIPT)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
    finally:
        for name, was in saved.items():
            if was is None:
                sys.modules.pop(name, None)
            else:
                sys.modules[name] = was
    return module


LAYOUT = dict(unroll_length=32, num_minibatches=8, update_epochs=4, policy_hidden=(64, 64), value_hidden=(64, 64))


def test_the_default_layout_is_the_throughput_layout_whatever_the_preset(bench):
    """halfcheetah's preset (64 envs x 64, 10 epochs of 4 minibatches, 256x256 ReLU) differs
    from the throughput layout in every one of these settings, and the default config has the
    layout's."""
    preset = PRESETS["ppo"]["halfcheetah"]
    for name, value in LAYOUT.items():
        assert preset[name] != value, name
    assert preset["activation"] != "tanh"
    cfg, note = bench.make_config("halfcheetah", 1024, brax=False)
    assert note is None
    for name, value in LAYOUT.items():
        assert getattr(cfg, name) == value, name
    assert cfg.activation == "tanh" and cfg.algo == "ppo" and cfg.iterations_per_chunk == 10
    assert cfg.num_envs == 1024 and not cfg.normalize_rewards and cfg.init_log_std == 0.0
    assert bench.THROUGHPUT["unroll_length"] == 32 and bench.LAYOUTS["throughput"] is bench.THROUGHPUT
    assert bench.layout_settings(cfg) == bench.THROUGHPUT  # what every row records
    assert bench.make_config("hopper", 256, brax=False)[0].update_epochs == 4  # every task, not just one


def test_layout_preset_gives_the_preset(bench):
    cfg, _ = bench.make_config("halfcheetah", 1024, brax=False, layout="preset")
    preset = PRESETS["ppo"]["halfcheetah"]
    for name in (*LAYOUT, "activation", "iterations_per_chunk", "learning_rate", "init_log_std"):
        assert getattr(cfg, name) == preset[name], name
    assert cfg.num_envs == 1024  # --num-envs still sets the batch
    assert bench.layout_settings(cfg)["update_epochs"] == preset["update_epochs"]
    with pytest.raises(ValueError, match="unknown layout"):
        bench.make_config("halfcheetah", 1024, brax=False, layout="fast")


def test_iterations_per_chunk_and_brax_minibatches_show_in_the_recorded_settings(bench):
    cfg, note = bench.make_config("halfcheetah", 12, brax=True, iterations_per_chunk=2, num_devices=1)
    settings = bench.layout_settings(cfg)
    assert settings["iterations_per_chunk"] == 2
    assert settings["num_minibatches"] == 6 and "num_minibatches 8 -> 6" in note  # a divisor of 12 for Brax


def test_the_native_raw_jit_keys_are_named_after_the_phase(bench):
    """The jitted raw step on the native backend records ``raw_jit_*`` and
    ``peak_rss_mb_after_raw_jit`` (once garbled into ``pea_jitk_rss_mb_after_raw``)."""
    row = {"raw_steps_per_s": 1.0, "raw_compile_s": 2.0, "peak_rss_mb_after_raw": 3.0}
    assert bench.as_raw_jit(row) == {
        "raw_jit_steps_per_s": 1.0,
        "raw_jit_compile_s": 2.0,
        "peak_rss_mb_after_raw_jit": 3.0,
    }


def test_layout_parallel_gives_the_parallel_preset(bench):
    cfg, _ = bench.make_config("hopper", 4096, brax=False, layout="parallel")
    want = ppo_jax.preset("hopper", layout="parallel", num_envs=4096, output_dir=None, progress=False, backend="mjx")
    assert cfg == want


def test_memory_holds_the_rollout_and_grows_linearly_with_the_envs(bench):
    """``--memory``: the temporaries hold at least the rollout's observations (unroll x envs x
    observation floats, counted here by hand), the total holds the state, and the per-env part
    of the total is the same from 64 to 128 to 256 envs: XLA's buffer assignment of one
    program per width, compiled and never run."""
    import envs
    from ppo_jax.core.trainer import make_train

    rows = {}
    for n in (64, 128, 256):
        cfg = ppo_jax.TrainConfig(env="pointmass", num_envs=n, unroll_length=8, num_minibatches=4, output_dir=None)
        trainer = make_train(cfg)
        rows[n] = row = bench.measure_memory(trainer, build_s=0.0)
        observations = cfg.unroll_length * n * envs.make("pointmass").observation_size * 4
        assert row["temp_mb"] * 2**20 >= observations and row["total_mb"] > row["state_mb"] + row["temp_mb"] * 0.99
        assert row["trainer_compile_s"] > 0 and row["kb_per_env"] == row["total_mb"] * 1024 / n
    per_env = [(rows[b]["total_mb"] - rows[a]["total_mb"]) / (b - a) for a, b in ((64, 128), (128, 256))]
    assert per_env[0] > 0 and abs(per_env[1] - per_env[0]) <= 0.05 * per_env[0], per_env
