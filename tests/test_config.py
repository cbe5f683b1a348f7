"""Config validation: bad values are refused before anything compiles, with what would work."""

import dataclasses
import math

import pytest

from ppo_jax import PRESETS, TrainConfig, preset
from ppo_jax.presets import PARALLEL_PRESETS, choose_layout


def test_indivisible_batch_names_fields_and_a_fix():
    with pytest.raises(
        ValueError,
        match=r"num_envs\*unroll_length=100\*3=300 is not divisible by num_minibatches=7; try num_minibatches=6",
    ):
        TrainConfig(env="pointmass", num_envs=100, unroll_length=3, num_minibatches=7)


@pytest.mark.parametrize(
    "field,value,pattern",
    [
        ("num_envs", 0, "num_envs=0 must be a positive integer"),
        ("gamma", 1.5, r"gamma=1.5 must be in \[0, 1\]"),
        ("learning_rate", -1.0, "learning_rate=-1.0 must be > 0"),
        ("target_kl", 0.0, "target_kl=0.0 must be > 0"),
        ("policy_hidden", (64, 0), "policy_hidden=.* must be positive layer widths"),
        (
            "env",
            "walker",
            "env='walker': unknown task 'walker'; did you mean 'walker2d'.*The tasks are ant, halfcheetah",
        ),
        ("env_kwargs", {"bogus": 1}, "env_kwargs {'bogus': 1}: task 'pointmass' has no option bogus"),
        ("env_kwargs", {"dt": "abc"}, "env_kwargs .*: task 'pointmass' takes a number for option dt .*not 'abc'"),
        ("env_kwargs", {"dt": True}, "takes a number for option dt"),
        ("learning_rate", math.inf, "learning_rate=inf must be a finite number"),
        ("init_log_std", math.nan, "init_log_std=nan must be a finite number"),
        ("gamma", math.nan, "gamma=nan must be a finite number"),
        ("reward_clip", -math.inf, "reward_clip=-inf must be a finite number"),
        ("distributed_timeout", math.inf, "distributed_timeout=inf must be a finite number"),
    ],
)
def test_bad_values(field, value, pattern):
    with pytest.raises(ValueError, match=pattern):
        TrainConfig(**{"env": "pointmass", field: value})


def test_every_float_setting_refuses_nan_and_inf_but_reward_clip_takes_inf():
    """nan passes no comparison and inf passes ``> 0``: each float field is checked for itself."""
    cfg = TrainConfig(env="pointmass")
    floats = [f.name for f in dataclasses.fields(cfg) if isinstance(getattr(cfg, f.name), float)]
    assert {"learning_rate", "gamma", "init_log_std", "reward_scale", "checkpoint_minutes"} <= set(floats)
    for name in floats:
        for bad in (math.nan, -math.inf) + (() if name == "reward_clip" else (math.inf,)):
            with pytest.raises(ValueError, match=f"{name}={bad!r} must be a finite number"):
                TrainConfig(**{"env": "pointmass", name: bad})
    assert TrainConfig(env="pointmass", reward_clip=math.inf).reward_clip == math.inf  # no clipping


@pytest.mark.parametrize("text", ["[]", "3", "null"])
def test_a_config_file_that_is_not_an_object_is_named(tmp_path, text):
    (tmp_path / "config.json").write_text(text)
    with pytest.raises(ValueError, match=f"{tmp_path / 'config.json'}: a config is a JSON object of settings"):
        TrainConfig.load(tmp_path / "config.json")


def test_json_round_trip_and_derived_sizes():
    cfg = TrainConfig(
        env="pointmass",
        num_envs=32,
        unroll_length=10,
        iterations_per_chunk=4,
        total_timesteps=1000,
        policy_hidden=(8, 4),
        env_kwargs={"dt": 0.05},
    )
    assert TrainConfig.from_json(cfg.to_json()) == cfg
    assert cfg.batch_size == 320 and cfg.steps_per_chunk == 1280
    assert cfg.num_chunks == 1 and cfg.num_iterations == 4  # rounded up to a whole chunk
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.seed = 3  # type: ignore[misc]


def test_every_preset_is_valid():
    for algo, tasks in PRESETS.items():
        for name in tasks:
            cfg = preset(name, algo=algo)
            assert cfg.env == name and cfg.algo == algo and cfg.batch_size % (cfg.num_minibatches or 1) == 0
    for algo, tasks in PARALLEL_PRESETS.items():
        for name in tasks:
            cfg = preset(name, algo=algo, layout="parallel")
            assert cfg.env == name and cfg.num_envs >= 2048, "the parallel layout is thousands of envs"
            assert cfg.num_envs > preset(name, algo=algo).num_envs


def test_the_layout_follows_the_device_and_the_backend():
    """``--preset auto``: the parallel preset only on an accelerator with MJX; a CPU, the
    native backend, or a task without a parallel preset get the CPU preset, each with why."""
    assert choose_layout("hopper", "ppo", "gpu")[0] == "parallel"
    assert choose_layout("hopper", "ppo", "tpu", "mjx")[0] == "parallel"
    layout, why = choose_layout("hopper", "ppo", "cpu")
    assert layout == "cpu" and "CPU" in why
    layout, why = choose_layout("hopper", "ppo", "gpu", "native")
    assert layout == "cpu" and "--backend native" in why
    layout, why = choose_layout("pointmass", "ppo", "gpu")
    assert layout == "cpu" and "no parallel preset" in why
    assert choose_layout("hopper", "trpo", "gpu")[0] == "cpu"
    with pytest.raises(ValueError, match="no parallel preset for trpo on hopper.*--preset cpu"):
        preset("hopper", algo="trpo", layout="parallel")
    with pytest.raises(ValueError, match="unknown preset layout 'wide'; use one of auto, cpu, parallel"):
        preset("hopper", layout="wide")
    assert preset("hopper", layout="parallel", learning_rate=1e-3).learning_rate == 1e-3  # overrides on top


def test_preset_flag_picks_the_layout_and_logs_the_automatic_choice(monkeypatch):
    """``--preset`` on the command line: ``auto`` (the default) asks JAX for its platform and
    logs the pick; an explicit layout is taken as given, flags override it, and ``--preset``
    with ``--resume`` or an unknown layout is refused."""
    import jax

    from ppo_jax.train import parse

    logs: list[str] = []
    cfg = parse(["--env", "hopper"], logs.append)
    assert cfg.num_envs == preset("hopper").num_envs and len(logs) == 1 and logs[0].startswith("preset: cpu (")
    cfg = parse(["--env", "hopper", "--preset", "parallel", "--num-envs", "4096"], logs.append)
    assert cfg.num_envs == 4096 and cfg.unroll_length == PARALLEL_PRESETS["ppo"]["hopper"]["unroll_length"]
    assert parse(["--env", "hopper", "--preset=cpu"], logs.append) == parse(["--env", "hopper"], lambda _: None)
    assert len(logs) == 1, "an explicit layout is not logged as a choice"
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    cfg = parse(["--env", "hopper", "--backend", "mjx"], logs.append)
    assert cfg.num_envs == PARALLEL_PRESETS["ppo"]["hopper"]["num_envs"] and logs[-1].startswith("preset: parallel (")
    assert parse(["--env", "hopper", "--backend", "native"], logs.append).num_envs == preset("hopper").num_envs
    with pytest.raises(ValueError, match="--preset wide: unknown; use one of auto, cpu, parallel"):
        parse(["--env", "hopper", "--preset", "wide"])
    with pytest.raises(ValueError, match="--preset cpu with --resume"):
        parse(["--resume", "/some/run", "--preset", "cpu"])


@pytest.mark.parametrize(
    "kwargs,pattern",
    [
        ({"algo": "sarsa"}, "algo='sarsa' is not an algorithm; available: ppo, a2c, trpo"),
        (
            {"algo": "a2c", "clip_eps": 0.1},
            r"clip_eps=0.1 is a setting of ppo, not of algo='a2c'; drop it, or use --algo ppo",
        ),
        ({"algo": "a2c", "num_minibatches": 4}, "num_minibatches=4 is a setting of ppo and trpo, not of algo='a2c'"),
        ({"algo": "ppo", "cg_max_steps": 10}, "cg_max_steps=10 is a setting of trpo"),
        ({"algo": "trpo", "rmsprop_alpha": 0.9}, "rmsprop_alpha=0.9 is a setting of a2c"),
        ({"algo": "trpo", "target_kl": 0.0}, "target_kl=0.0 is TRPO's KL bound and must be > 0, e.g. 0.01"),
        ({"algo": "trpo", "target_kl": -1.0}, "target_kl=-1.0 is TRPO's KL bound and must be > 0"),
        ({"algo": "trpo", "cg_max_steps": 0}, "cg_max_steps=0 must be a positive integer"),
        ({"algo": "trpo", "line_search_shrink": 1.0}, r"line_search_shrink=1.0 must be in \(0, 1\)"),
        ({"algo": "trpo", "cg_damping": -0.1}, "cg_damping=-0.1 must be >= 0"),
        ({"algo": "a2c", "rmsprop_alpha": 1.5}, r"rmsprop_alpha=1.5 must be in \(0, 1\)"),
    ],
)
def test_algorithm_settings_are_checked_before_compiling(kwargs, pattern):
    with pytest.raises(ValueError, match=pattern):
        TrainConfig(env="pointmass", **kwargs)


def test_algorithm_defaults_follow_the_algorithm():
    ppo, a2c, trpo = (TrainConfig(env="pointmass", algo=a) for a in ("ppo", "a2c", "trpo"))
    assert (ppo.learning_rate, ppo.unroll_length, ppo.clip_eps, ppo.cg_max_steps) == (3e-4, 32, 0.2, None)
    assert (a2c.learning_rate, a2c.unroll_length, a2c.gae_lambda, a2c.normalize_advantages) == (7e-4, 5, 1.0, False)
    assert a2c.num_minibatches is None and a2c.minibatch_size == a2c.batch_size
    assert (trpo.target_kl, trpo.cg_max_steps, trpo.cg_damping, trpo.learning_rate) == (0.01, 15, 0.1, 1e-3)
    # Switching algorithm moves the defaults along and keeps a value of the user's own.
    assert ppo.replace(algo="trpo") == trpo
    assert ppo.replace(gamma=0.9).replace(algo="a2c").gamma == 0.9
    custom = TrainConfig(env="pointmass", learning_rate=1e-2).replace(algo="a2c")
    assert custom.learning_rate == 1e-2 and custom.unroll_length == 5
    assert TrainConfig.from_json(trpo.to_json()) == trpo


def test_every_field_is_traced_static_or_host_side():
    from ppo_jax import algos
    from ppo_jax.config import HOST_FIELDS, STATIC_FIELDS, TRACED_FIELDS

    names = [f.name for f in dataclasses.fields(TrainConfig)]
    groups = [set(TRACED_FIELDS), set(STATIC_FIELDS), set(HOST_FIELDS)]
    assert sorted(names) == sorted(n for g in groups for n in g)  # each exactly once
    fields_of = lambda cls: {"anneal_lr" if f.name == "anneal_iterations" else f.name for f in dataclasses.fields(cls)}
    traced = set().union(*(fields_of(algos.get(a).Hyperparams) for a in algos.names()))
    assert traced == set(TRACED_FIELDS)  # what the algorithms trace, and nothing else
    for a in algos.names():
        assert set(algos.get(a).SETTINGS) <= set(names)


def test_backend_auto_follows_the_machine(monkeypatch):
    """``--backend auto`` (the default): native where JAX sees only a CPU, MJX on an accelerator;
    a run logs the choice and keeps the resolved backend in its config."""
    import jax

    import envs
    from ppo_jax.core.trainer import resolve_backend

    assert TrainConfig().backend == "auto"
    assert jax.default_backend() == "cpu"  # this machine
    assert envs.resolve_backend("auto")[0] == "native"
    assert envs.resolve_backend("mjx")[0] == "mjx" and envs.resolve_backend("native")[0] == "native"
    logs: list[str] = []
    cfg = resolve_backend(preset("hopper"), logs.append)
    assert cfg.backend == "native" and TrainConfig.from_json(cfg.to_json()).backend == "native"
    assert len(logs) == 1 and "native" in logs[0] and "auto" in logs[0] and "no accelerator" in logs[0]
    assert resolve_backend(preset("hopper", backend="mjx"), logs.append).backend == "mjx" and len(logs) == 1
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    backend, why = envs.resolve_backend("auto")
    assert backend == "mjx" and "gpu" in why
    with pytest.raises(ValueError, match="threads is an option of the native backend"):
        TrainConfig(env="hopper", backend="mjx", env_kwargs={"threads": 2})


def test_backend_auto_on_a_cpu_refuses_several_devices_and_leaves_pure_jax_tasks_alone():
    from ppo_jax.core.trainer import resolve_backend

    with pytest.raises(ValueError, match="--backend auto chose native.*--backend mjx"):
        resolve_backend(preset("hopper", num_devices=2))
    assert resolve_backend(preset("pointmass", num_devices=2)).backend == "auto"
