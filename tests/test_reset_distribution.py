"""Reset distributions: every task's reset observation against Gymnasium ``v5``'s, as samples.

Our tasks draw their reset noise with ``jax.random`` (the Reacher's goal in closed form, not by
Gymnasium's rejection sampling), so no reset matches Gymnasium's seed by seed; what must match is
the distribution. ``SAMPLES`` reset observations of each task, on each backend (MJX through the
session's compiled batched reset, ``compiled_task`` in conftest, so nothing compiles again for
MJX; native through ``jax.jit(jax.vmap(env.reset))``), are
compared with as many of ``gymnasium.make("<Task>-v5").reset(seed=i)``, dimension by dimension,
with a two-sample Kolmogorov-Smirnov test (``scipy.stats.ks_2samp``).

What is compared. Each observation dimension is a marginal of the reset distribution: the noisy
positions and velocities themselves, and, on the humanoids, ``cinert`` and ``cvel``, which are
functions of them. A dimension constant in both samples (the humanoids' body masses in ``cinert``,
``qfrc_actuator`` at zero controls, ``cfrc_ext``, which Gymnasium does not compute at reset: 108 of
their 348) is not tested; its two constants must be equal instead. The Reacher gets one more
statistic, the goal's distance from the origin, whose law (``P(r < x) = (x / 0.2)**2`` on the
disk) a goal drawn from another shape or radial law would break even where the coordinates'
marginals came close. Tested: HalfCheetah 17, Hopper 11, Reacher 11, Humanoid and HumanoidStandup
240 each, per backend.

Significance. The family is every comparison of every task on both backends, counting each
observation dimension whether or not it turns out constant (Bonferroni over more tests than are
made stays valid, only more conservative): ``ALPHA = FAMILY_ALPHA / COMPARISONS``, about 7e-7 for
a family-wise 1e-3. All seeds are fixed, so a pass is reproducible; with ``SAMPLES`` per side a
wrong reset noise scale is still caught by a wide margin: the negative control compares the same
samples with Gymnasium made with 1.5x its ``reset_noise_scale`` and must be rejected.
"""

from __future__ import annotations

import functools

import jax
import numpy as np
import pytest
from conftest import DEFAULT_TASK, tiered
from scipy import stats

import envs
from envs.reference import make_native

TASKS = list(envs.GYMNASIUM_IDS)

#: Reset observations per side (ours, Gymnasium's), a multiple of every MJX batch size and of
#: ``NATIVE_CHUNK``. Measured on a 2-core CPU (shared): 4096 Gymnasium resets take 0.2-0.8 s
#: per task, the native ones 0.05-0.2 s (after 2-3 s of compiling), the MJX ones under 0.1 s but
#: 2 s on Humanoid and 5 s on HumanoidStandup (128 batches of 32, each a forward pass with its
#: constraint solve); the KS tests 1.5 s per humanoid.
SAMPLES = 4096
#: Fewer of our resets where a reset costs seconds (MJX's Pusher: its forward pass, see
#: tests/test_fidelity.py; 1024 of them took 250 s), against Gymnasium's SAMPLES: the KS test
#: takes unequal samples. With 256 against 4096 the KS statistic's critical value at ``ALPHA`` is
#: 0.176, above the 0.167 of a uniform noise 1.5x too wide (``CONTROL_NOISE_FACTOR``), so one
#: velocity alone could not catch it; its seven arm velocities, independent draws of one law,
#: are also compared pooled (``POOLED``): 1792 against 28672 values, critical value 0.066.
OUR_SAMPLES = {("pusher", "mjx"): 256}
#: Observation dimensions drawn independently from one law in each reset, compared pooled too.
POOLED = {"pusher": ("arm velocities, pooled", slice(7, 14))}
#: Environments per native reset call: the humanoids' native batch keeps one ``MjData`` (with a
#: 512 KiB arena) per simulation, so a modest batch keeps the memory small.
NATIVE_CHUNK = 256
#: Seeds, distinct per task so that the tasks' samples are independent: Gymnasium's resets of the
#: ``k``-th task use ``GYM_SEED + k * SAMPLES + i``, ours the keys split from ``OUR_SEED[backend]``
#: folded with ``k``.
GYM_SEED = 0
OUR_SEED = {"mjx": 1, "native": 2}
#: Observation sizes (Gymnasium v5 defaults), and the extra statistics of each task.
OBS_SIZE = {
    "halfcheetah": 17,
    "hopper": 11,
    "walker2d": 17,
    "ant": 105,
    "swimmer": 8,
    "reacher": 10,
    "pusher": 23,
    "inverted_pendulum": 4,
    "inverted_double_pendulum": 9,
    "humanoid": 348,
    "humanoidstandup": 348,
}
EXTRA = {"reacher": ("goal radius",), "pusher": ("object's distance from the goal",)}
#: The parts of the humanoids' observation, in order, to name a dimension.
HUMANOID_OBS_PARTS = {"qpos": 22, "qvel": 23, "cinert": 130, "cvel": 78, "qfrc_actuator": 17, "cfrc_ext": 78}

FAMILY_ALPHA = 1e-3
COMPARISONS = len(envs.BACKENDS) * sum(OBS_SIZE[n] + len(EXTRA.get(n, ())) + (n in POOLED) for n in TASKS)
ALPHA = FAMILY_ALPHA / COMPARISONS

#: Tasks of the negative control, and its factor on Gymnasium's reset noise scale. The Pusher
#: has no ``reset_noise_scale`` option: its control scales Gymnasium's arm velocities (uniform
#: on [-0.005, 0.005] about zero, its only noise besides the object's position) instead.
CONTROL_TASKS = ["hopper", "halfcheetah", "pusher"]
CONTROL_NOISE_FACTOR = 1.5


def columns(name: str, obs: np.ndarray) -> tuple[list[str], np.ndarray]:
    """The compared statistics of observations ``obs[N, obs_size]``: their names and ``[N, k]`` values."""
    obs = np.asarray(obs, np.float64)
    assert obs.shape[1:] == (OBS_SIZE[name],), (name, obs.shape)
    if name.startswith("humanoid"):
        labels = [f"{part}[{i}]" for part, size in HUMANOID_OBS_PARTS.items() for i in range(size)]
    else:
        labels = [f"obs[{j}]" for j in range(obs.shape[1])]
    extra = []
    if name == "reacher":  # obs[4:6] is the goal's (x, y)
        extra.append(np.hypot(obs[:, 4], obs[:, 5]))
    if name == "pusher":  # obs[17:20] is the object's position, obs[20:23] the goal's
        extra.append(np.hypot(obs[:, 17] - obs[:, 20], obs[:, 18] - obs[:, 21]))
    assert len(extra) == len(EXTRA.get(name, ()))
    return labels + list(EXTRA.get(name, ())), np.column_stack([obs, *extra])


def compare(name: str, ours: np.ndarray, ref: np.ndarray) -> dict:
    """KS tests of every non-constant statistic of ``ours`` against ``ref``, and the constants.

    Returns the number tested, the constant ones (asserted equal in both samples), and the
    smallest p-value with its statistic's name, and those rejected at ``ALPHA``.
    """
    labels, x = columns(name, ours)
    _, y = columns(name, ref)
    constant = (np.ptp(x, axis=0) == 0) & (np.ptp(y, axis=0) == 0)
    np.testing.assert_allclose(
        x[0, constant], y[0, constant], rtol=1e-6, atol=1e-6, err_msg=f"{name}: constants of the reset observation"
    )
    tested = np.flatnonzero(~constant)
    names = [labels[j] for j in tested]
    pvalues = [stats.ks_2samp(x[:, j], y[:, j]).pvalue for j in tested]
    if name in POOLED:
        label, dims = POOLED[name]
        names.append(label)
        pvalues.append(stats.ks_2samp(np.ravel(ours[:, dims]), np.ravel(ref[:, dims])).pvalue)
    worst = int(np.argmin(pvalues))
    return {
        "tested": len(names),
        "constant": int(constant.sum()),
        "pvalue": float(pvalues[worst]),
        "worst": names[worst],
        "rejected": [(k, float(p)) for k, p in zip(names, pvalues, strict=True) if p < ALPHA],
    }


@functools.cache
def gymnasium_resets(name: str, **options) -> np.ndarray:
    """``SAMPLES`` reset observations of ``gymnasium.make(<v5 id>, **options)``, each with its own seed."""
    env = make_native(name, **options)
    first = GYM_SEED + TASKS.index(name) * SAMPLES
    obs = np.stack([env.reset(seed=first + i)[0] for i in range(SAMPLES)])
    env.close()
    return obs


def keys(name: str, backend: str) -> np.ndarray:
    """``SAMPLES`` raw PRNG keys for our resets of task ``name``, ``uint32[SAMPLES, 2]``."""
    key = jax.random.fold_in(jax.random.PRNGKey(OUR_SEED[backend]), TASKS.index(name))
    return np.asarray(jax.random.split(key, SAMPLES))


@pytest.fixture(scope="module")
def our_resets(compiled_task):
    """``our_resets(name, backend)``: ``SAMPLES`` reset observations of our task (cached)."""

    @functools.cache
    def get(name: str, backend: str) -> np.ndarray:
        k = keys(name, backend)
        if backend == "mjx":
            task = compiled_task(name)
            n = task.batch_size
            assert SAMPLES % n == 0, (SAMPLES, n)
            count = OUR_SAMPLES.get((name, backend), SAMPLES)
            obs = [np.asarray(task.reset(k[i : i + n]).obs) for i in range(0, count, n)]
            assert task.traces["start"] == 1, f"the shared compiled reset, not a new one: {task.traces}"
        else:
            assert SAMPLES % NATIVE_CHUNK == 0
            reset = jax.jit(jax.vmap(envs.make(name, backend="native").reset))
            obs = [np.asarray(reset(k[i : i + NATIVE_CHUNK]).obs) for i in range(0, SAMPLES, NATIVE_CHUNK)]
        return np.concatenate(obs)

    return get


@pytest.mark.parametrize(
    "name,backend",
    [(name, "native") for name in TASKS]  # native resets cost milliseconds: every task in both tiers
    + [(name, "mjx") if name == DEFAULT_TASK else pytest.param(name, "mjx", marks=pytest.mark.slow) for name in TASKS],
)
def test_reset_matches_gymnasium(name, backend, our_resets):
    """Per observation dimension (and the Reacher's goal radius), our reset observations and
    Gymnasium's are not told apart by a KS test at the Bonferroni-corrected level ``ALPHA``."""
    ours, ref = our_resets(name, backend), gymnasium_resets(name)
    assert ours.shape == (OUR_SAMPLES.get((name, backend), SAMPLES), OBS_SIZE[name])
    assert ref.shape == (SAMPLES, OBS_SIZE[name])
    assert np.isfinite(ours).all()
    result = compare(name, ours, ref)
    print(
        f"{name} ({backend}): {result['tested']} tested, {result['constant']} constant; "
        f"smallest p {result['pvalue']:.3g} at {result['worst']} (alpha {ALPHA:.2g})"
    )
    assert not result["rejected"], f"{name} ({backend}) reset differs from Gymnasium's: {result['rejected']}"


@pytest.mark.parametrize("name", tiered(CONTROL_TASKS))
def test_wrong_noise_scale_is_rejected(name, compiled_task, our_resets):
    """Negative control: against Gymnasium with ``CONTROL_NOISE_FACTOR`` times its
    ``reset_noise_scale``, the same comparison rejects, so a task whose reset noise scale
    were that far off would fail :func:`test_reset_matches_gymnasium`."""
    env = compiled_task(name).env
    if name == "pusher":
        np.testing.assert_array_equal(env.init_qvel, 0.0)  # so that scaling the velocities scales their noise
        ref = gymnasium_resets(name).copy()
        ref[:, POOLED[name][1]] *= CONTROL_NOISE_FACTOR
        wrong = f"arm velocities x{CONTROL_NOISE_FACTOR:g}"
    else:
        wrong = f"reset_noise_scale={CONTROL_NOISE_FACTOR * env._reset_noise_scale:g}"
        ref = gymnasium_resets(name, reset_noise_scale=CONTROL_NOISE_FACTOR * env._reset_noise_scale)
    result = compare(name, our_resets(name, "mjx"), ref)
    print(
        f"{name} against {wrong}: {len(result['rejected'])} of {result['tested']} rejected; "
        f"smallest p {result['pvalue']:.3g} at {result['worst']} (alpha {ALPHA:.2g})"
    )
    assert result["pvalue"] < ALPHA, result
