"""The learning curve of a wide layout carries across backends: the Reacher's parallel preset
(2048 envs), same seed, trained 8 iterations on MJX and on native MuJoCo, learns alike.

Same seed means the same initial parameters and the same random draws, so the two runs part
only where MJX's float32 physics differs from the C engine's float64 (docs/RESULTS.md, "The
curve on both backends"). Tolerances, from a run on this 2-core CPU: the mean reward per env
step of each iteration's 20,480 transitions differed by at most 0.008 between the backends
(and by up to 0.011 between native seeds 0 and 1), while training moved it by 0.64 (from
-1.26 to -0.62); the test allows 0.03. The final deterministic policies, each scored on its own
backend over 256 episodes, scored -9.20 +- 2.81 (native) and -8.94 +- 2.73 (MJX): 1.0 standard
errors of the difference apart; the test allows 4.
"""

from __future__ import annotations

import numpy as np
import pytest

import ppo_jax

ITERATIONS = 8
EVAL_EPISODES = 256
REWARD_TOL = 0.03  # per-iteration mean reward per step, absolute
EVAL_SE = 4.0  # final evaluation returns, in standard errors of their difference


def train(backend: str) -> ppo_jax.TrainResult:
    base = ppo_jax.preset("reacher", layout="parallel")
    cfg = base.replace(
        backend=backend,
        seed=0,
        output_dir=None,
        progress=False,
        total_timesteps=ITERATIONS * base.batch_size,
        iterations_per_chunk=ITERATIONS,
        eval_every=ITERATIONS,
        num_eval_envs=EVAL_EPISODES,
    )
    return ppo_jax.train(cfg)


@pytest.mark.slow
def test_the_parallel_preset_learns_alike_on_mjx_and_native():
    native, mjx = train("native"), train("mjx")
    assert native.config.num_envs >= 2048 and mjx.config == native.config.replace(backend="mjx")
    reward = {name: r.metrics["rollout/reward"][1:] for name, r in (("native", native), ("mjx", mjx))}
    print({k: np.round(v, 4).tolist() for k, v in reward.items()})
    assert len(reward["native"]) == ITERATIONS and np.isfinite(reward["mjx"]).all()
    assert reward["native"][-1] - reward["native"][0] > 10 * REWARD_TOL, (
        "training moves the reward far more than the tolerance"
    )
    gap = np.abs(reward["mjx"] - reward["native"])
    assert gap.max() <= REWARD_TOL, f"mean reward per step differs by {gap.max():.4f} at iteration {gap.argmax() + 1}"

    (ret_n, std_n), (ret_m, std_m) = ((r.evals["return"][-1], r.evals["return_std"][-1]) for r in (native, mjx))
    se = np.sqrt((std_n**2 + std_m**2) / EVAL_EPISODES)
    print(
        f"final evaluation: native {ret_n:.2f} +- {std_n:.2f}, mjx {ret_m:.2f} +- {std_m:.2f}, {abs(ret_n - ret_m) / se:.1f} SE apart"
    )
    assert native.evals["return"][-1] > native.evals["return"][0] and mjx.evals["return"][-1] > mjx.evals["return"][0]
    assert abs(ret_n - ret_m) <= EVAL_SE * se
