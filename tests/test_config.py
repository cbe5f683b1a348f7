"""Config validation: bad values are refused before anything compiles, with what would work."""

import dataclasses
import math
import subprocess
import sys
import typing

import jax
import pytest

from ppo_jax import PRESETS, TrainConfig, preset
from ppo_jax.config import check_task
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
        check_task(TrainConfig(**{"env": "pointmass", field: value}))  # env_kwargs: checked against the class


def test_building_a_config_imports_no_task(subprocess_env):
    """A config is data: building one imports neither Gymnasium nor MuJoCo (the task's class and
    its options are checked by ``check_task``, which imports them)."""
    code = (
        "import sys\n"
        "from ppo_jax.config import TrainConfig, check_task\n"
        "heavy = ('gymnasium', 'mujoco', 'mujoco.mjx')\n"
        "cfg = TrainConfig(env='hopper', backend='mjx', env_kwargs={'iterations': 2})\n"
        "print(sorted(m for m in heavy if m in sys.modules))\n"
        "check_task(cfg)\n"
        "print(sorted(m for m in heavy if m in sys.modules))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=subprocess_env, timeout=120)
    assert out.returncode == 0, out.stderr
    built, checked = out.stdout.splitlines()
    assert built == "[]", built
    assert "mujoco" in checked, checked  # the check did import the task (the test would pass for nothing otherwise)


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


#: The layouts the docs state for the presets, an independent statement of them: ``(algo,
#: task, layout) -> (num_envs, unroll_length, update_epochs, minibatch size)``. README.md's
#: parallel table ("2048 x 4, the CPU preset's update (10 epochs of 1024-sample minibatches)",
#: "2048 x 8, 10 epochs of 64-sample minibatches", "2048 x 10, 10 epochs of 8 minibatches",
#: the humanoids "as Hopper's"); its prose on the CPU presets ("Hopper's preset makes 320
#: Adam steps of 64 samples per 2048 env steps", HalfCheetah's "64 envs x 64 steps, 10 epochs
#: of 1024-sample minibatches"); docs/USAGE.md's SB3 settings ("TRPO: ... 2048 steps,
#: minibatch 128", "a rollout of n steps run as 8 envs x n/8 steps"; A2C "5 steps per rollout").
DOCUMENTED_LAYOUTS = {
    ("ppo", "halfcheetah", "parallel"): (2048, 4, 10, 1024),
    ("ppo", "hopper", "parallel"): (2048, 8, 10, 64),
    ("ppo", "reacher", "parallel"): (2048, 10, 10, 2048 * 10 // 8),
    ("ppo", "humanoid", "parallel"): (2048, 8, 10, 64),
    ("ppo", "humanoidstandup", "parallel"): (2048, 8, 10, 64),
    ("ppo", "hopper", "cpu"): (8, 256, 10, 64),
    ("ppo", "halfcheetah", "cpu"): (64, 64, 10, 1024),
    ("trpo", "hopper", "cpu"): (8, 256, 10, 128),
    ("trpo", "halfcheetah", "cpu"): (8, 256, 10, 128),
}


@pytest.mark.parametrize("algo,task,layout", sorted(DOCUMENTED_LAYOUTS))
def test_a_preset_has_the_layout_the_docs_state(algo, task, layout):
    num_envs, unroll, epochs, minibatch = DOCUMENTED_LAYOUTS[algo, task, layout]
    cfg = preset(task, algo=algo, layout=layout)
    assert (cfg.num_envs, cfg.unroll_length, cfg.update_epochs) == (num_envs, unroll, epochs)
    # the minibatch size from the batch the docs give, not from TrainConfig's own arithmetic
    assert num_envs * unroll // cfg.num_minibatches == minibatch


def test_the_a2c_presets_make_sb3s_five_step_rollouts():
    # docs/USAGE.md: SB3's A2C, "5 steps per rollout" (on 8 envs), one update per rollout
    for task in ("hopper", "halfcheetah", "walker2d"):
        cfg = preset(task, algo="a2c")
        assert (cfg.num_envs, cfg.unroll_length, cfg.num_minibatches) == (8, 5, None)


def test_the_parallel_presets_are_2048_envs_and_keep_the_cpu_presets_update():
    """README.md: "PPO on 2048 envs per update" for every parallel preset, and for HalfCheetah
    and Hopper "the CPU preset's update": the same minibatch size, epochs and learning rate
    (so the Adam steps per env step stay the CPU preset's), on a different number of envs.
    The constructor checks none of this."""
    assert set(PARALLEL_PRESETS) == {"ppo"}  # README: the parallel layout is PPO's
    for task in PARALLEL_PRESETS["ppo"]:
        wide, cpu = preset(task, layout="parallel"), preset(task)
        assert wide.num_envs == 2048, task
        assert wide.env == cpu.env == task and wide.algo == "ppo"
        why = choose_layout(task, "ppo", "gpu")[1]
        assert "2048 MJX envs per update" in why, why  # the log of --preset auto says the width
    for task in ("halfcheetah", "hopper"):
        wide, cpu = preset(task, layout="parallel"), preset(task)
        assert wide.num_envs != cpu.num_envs
        per_step = lambda c: c.num_envs * c.unroll_length // c.num_minibatches  # noqa: E731
        assert per_step(wide) == per_step(cpu), task
        assert (wide.update_epochs, wide.learning_rate, wide.anneal_lr) == (
            cpu.update_epochs,
            cpu.learning_rate,
            cpu.anneal_lr,
        ), task


def test_every_cpu_preset_is_the_few_env_layout():
    """ppo_jax/presets.py and docs/USAGE.md: the ``cpu`` layout is "few envs" (4-256; Swimmer's is
    RL Zoo's 4 x 1024), and every algorithm has a preset for the same tasks (a task trained by ppo
    can be by a2c and trpo)."""
    tasks = set(PRESETS["ppo"])
    for algo, presets in PRESETS.items():
        assert set(presets) == tasks, algo
        for task in presets:
            cfg = preset(task, algo=algo)
            assert 4 <= cfg.num_envs <= 256, (algo, task, cfg.num_envs)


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

    monkeypatch.setattr(jax, "default_backend", lambda: "cpu")  # what --preset auto asks, on any host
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


def test_every_field_declares_its_kind_and_the_lists_are_read_from_it():
    from ppo_jax.algos.fields import KINDS, kind_of
    from ppo_jax.config import HOST_FIELDS, STATIC_FIELDS, TRACED_FIELDS

    fields = dataclasses.fields(TrainConfig)
    by_kind = {kind: tuple(f.name for f in fields if kind_of(f) == kind) for kind in KINDS}
    assert (by_kind["traced"], by_kind["static"], by_kind["host"]) == (TRACED_FIELDS, STATIC_FIELDS, HOST_FIELDS)
    assert sorted(f.name for f in fields) == sorted(TRACED_FIELDS + STATIC_FIELDS + HOST_FIELDS)  # each once
    # a few of each, as docs/USAGE.md names them (traced: learning rate, coefficients, gamma, lambda, KL
    # bound; compiled: the algorithm, the task, --num-envs, network sizes; host: budget, evaluation, ...)
    assert {"learning_rate", "vf_coef", "gamma", "gae_lambda", "target_kl", "clip_eps"} <= set(TRACED_FIELDS)
    assert {"algo", "env", "num_envs", "policy_hidden", "cg_max_steps", "kl_reduction"} <= set(STATIC_FIELDS)
    assert {"total_timesteps", "eval_every", "checkpoint_every", "output_dir"} <= set(HOST_FIELDS)


def test_each_algorithm_traces_the_traced_fields_it_reads():
    from ppo_jax import algos
    from ppo_jax.config import TRACED_FIELDS

    traced = set().union(*(algos.get(a).TracedParams.setting_names() for a in algos.names()))
    assert traced == set(TRACED_FIELDS)  # what the algorithms trace, and nothing else
    names = {f.name for f in dataclasses.fields(TrainConfig)}
    for a in algos.names():
        module = algos.get(a)
        assert set(module.DEFAULTS) <= names
        own = {f.name for f in dataclasses.fields(module.ConfigFields)}
        assert own <= set(module.DEFAULTS) and own <= names  # an algorithm's fields are the config's flags
    assert typing.get_args(typing.get_type_hints(TrainConfig)["algo"]) == algos.names()  # --algo's choices


def test_an_algorithm_that_disagrees_with_the_config_is_refused(monkeypatch):
    """``algos.check_declarations`` (run when ppo_jax.config is imported) on algorithms changed
    one way each: a traced number missing or of a static field, and a field declared twice."""
    from flax import struct

    from ppo_jax import algos
    from ppo_jax.algos import a2c, trpo
    from ppo_jax.config import OptimisationFields, _RunFields

    own = {*_RunFields.__annotations__, *OptimisationFields.__annotations__, *TrainConfig.__annotations__}
    algos.check_declarations(TrainConfig, own)  # as they are

    @struct.dataclass
    class Fewer(a2c.base.TracedParams):  # A2C's traced numbers without rmsprop_alpha
        vf_coef: jax.Array
        ent_coef: jax.Array
        max_grad_norm: jax.Array

    @struct.dataclass
    class StaticToo(trpo.TracedParams):  # cg_max_steps is static
        cg_max_steps: jax.Array

    for module, params, pattern in (
        (a2c, Fewer, r"a2c.TracedParams holds .*, but the traced fields a2c reads are .*'rmsprop_alpha'"),
        (trpo, StaticToo, r"trpo.TracedParams holds .*'cg_max_steps'"),
    ):
        with monkeypatch.context() as m:
            m.setattr(module, "TracedParams", params)
            with pytest.raises(TypeError, match=pattern):
                algos.check_declarations(TrainConfig, own)
    with monkeypatch.context() as m:
        m.setattr(trpo, "ConfigFields", a2c.ConfigFields)
        with pytest.raises(TypeError, match="trpo.ConfigFields declares rmsprop_alpha, which a2c declares too"):
            algos.check_declarations(TrainConfig, own)
    with pytest.raises(TypeError, match="ppo.ConfigFields declares clip_eps, which the config declares too"):
        algos.check_declarations(TrainConfig, own | {"clip_eps"})


@pytest.mark.parametrize("platform", ["cpu", "gpu", "tpu"])
def test_backend_auto_follows_the_machine(monkeypatch, platform):
    """``--backend auto`` (the default): native where JAX sees only a CPU, MJX on an accelerator;
    a run logs the choice and keeps the resolved backend in its config. JAX's platform is
    set here, so each answer is tested on any host (a CPU-only one or a GPU one)."""
    import jax

    import envs
    from ppo_jax.core.trainer import resolve_backend

    monkeypatch.setattr(jax, "default_backend", lambda: platform)
    expected = "native" if platform == "cpu" else "mjx"
    assert TrainConfig().backend == "auto"
    backend, why = envs.resolve_backend("auto")
    assert backend == expected
    assert ("no accelerator" in why) if platform == "cpu" else (f"JAX runs on {platform}" in why), why
    # a backend given is kept whatever the platform
    assert envs.resolve_backend("mjx")[0] == "mjx" and envs.resolve_backend("native")[0] == "native"
    logs: list[str] = []
    cfg = resolve_backend(preset("hopper"), logs.append)
    assert cfg.backend == expected and TrainConfig.from_json(cfg.to_json()).backend == expected
    assert len(logs) == 1 and logs[0].startswith(f"physics: {expected} (") and why in logs[0]
    assert resolve_backend(preset("hopper", backend="mjx"), logs.append).backend == "mjx" and len(logs) == 1
    with pytest.raises(ValueError, match="threads is an option of the native backend"):
        TrainConfig(env="hopper", backend="mjx", env_kwargs={"threads": 2})


def test_backend_auto_on_a_cpu_refuses_several_devices_and_leaves_pure_jax_tasks_alone(monkeypatch):
    import jax

    from ppo_jax.core.trainer import resolve_backend

    monkeypatch.setattr(jax, "default_backend", lambda: "cpu")
    with pytest.raises(ValueError, match="--backend auto chose native.*--backend mjx"):
        resolve_backend(preset("hopper", num_devices=2))
    assert resolve_backend(preset("pointmass", num_devices=2)).backend == "auto"
    # on an accelerator auto is MJX, which splits the envs over the devices: nothing to refuse
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    assert resolve_backend(preset("hopper", num_devices=2)).backend == "mjx"
    assert resolve_backend(preset("pointmass", num_devices=2)).backend == "auto"
