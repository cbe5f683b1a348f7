"""scripts/bench.py measures a fixed, named layout, not whatever the task's preset is.

Imports the script as a module and builds configs only: nothing here runs a benchmark or
compiles a program.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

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
