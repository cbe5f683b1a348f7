"""The learning curve of a wide layout carries across backends: the Reacher's parallel preset
(2048 envs), same seed, trained 8 iterations on MJX and on native MuJoCo, learns alike.

Same seed and one device each means the same initial parameters and the same random draws
(on two devices each device draws its own actions and minibatches, so a 2-device MJX run
and a 1-device native run would be two random streams: what this test once compared), so the
two runs part only where MJX's float32 physics differs from the C engine's float64. Measured
on this 2-core CPU (mean reward per env step of each iteration's 20,480 transitions): the
backends agree exactly for the first 3 iterations, then differ by 1.8e-7, 3.6e-7, 1.5e-5,
2.4e-4 and 1.5e-4 as the updates amplify the physics' last bits; native seeds 0 and 1 differ
by 0.0013 to 0.011 (0.0036 at iteration 1), while training moves the reward by 0.64. The test
allows 1e-5 at iteration 1 (the seed control exceeds it 360-fold) and 1e-3 over the curve
(the control's largest gap exceeds it 11-fold); the final deterministic policies, each scored
on its own backend over 256 episodes, scored -9.197 +- 2.81 (native) and -9.178 +- 2.78
(MJX): 0.08 standard errors of the difference apart; the test allows 1.
"""

from __future__ import annotations

import numpy as np
import pytest

import ppo_jax

ITERATIONS = 8
EVAL_EPISODES = 256
FIRST_TOL = 1e-5  # iteration 1's mean reward per step (and its two terms), absolute; measured 0
REWARD_TOL = 1e-3  # every iteration's mean reward per step, absolute; measured 2.4e-4
EVAL_SE = 1.0  # final evaluation returns, in standard errors of their difference; measured 0.08
FIRST = ("rollout/reward", "env/reward_ctrl", "env/reward_dist")


def train(backend: str, seed: int = 0) -> ppo_jax.TrainResult:
    base = ppo_jax.preset("reacher", layout="parallel")
    cfg = base.replace(
        backend=backend,
        seed=seed,
        num_devices=1,  # one random stream: native steps its batch on one device, MJX here too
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
    native, mjx, other_seed = train("native"), train("mjx"), train("native", seed=1)
    assert native.config.num_envs >= 2048 and mjx.config == native.config.replace(backend="mjx")
    runs = {"native": native, "mjx": mjx, "native seed 1": other_seed}
    reward = {name: r.metrics["rollout/reward"][1:] for name, r in runs.items()}
    print({k: np.round(v, 6).tolist() for k, v in reward.items()})
    assert len(reward["native"]) == ITERATIONS and np.isfinite(reward["mjx"]).all()
    assert reward["native"][-1] - reward["native"][0] > 100 * REWARD_TOL, "training moves the reward"

    # Iteration 1: the same parameters, resets and action draws; only the physics' rounding differs.
    for k in FIRST:
        first = {name: r.metrics[k][1] for name, r in runs.items()}
        assert abs(first["mjx"] - first["native"]) <= FIRST_TOL, (k, first)
        assert abs(first["native seed 1"] - first["native"]) > 100 * FIRST_TOL, ("the control", k, first)

    # The curve: closer than two seeds of one backend ever come.
    gap = np.abs(reward["mjx"] - reward["native"])
    assert gap.max() <= REWARD_TOL, f"mean reward per step differs by {gap.max():.2e} at iteration {gap.argmax() + 1}"
    seeds = np.abs(reward["native seed 1"] - reward["native"])
    assert seeds.max() > 5 * REWARD_TOL, f"the control: seeds 0 and 1 differ by at most {seeds.max():.2e}"

    (ret_n, std_n), (ret_m, std_m) = ((r.evals["return"][-1], r.evals["return_std"][-1]) for r in (native, mjx))
    se = np.sqrt((std_n**2 + std_m**2) / EVAL_EPISODES)
    print(
        f"final evaluation: native {ret_n:.3f} +- {std_n:.2f}, mjx {ret_m:.3f} +- {std_m:.2f}, {abs(ret_n - ret_m) / se:.2f} SE apart"
    )
    assert native.evals["return"][-1] > native.evals["return"][0] and mjx.evals["return"][-1] > mjx.evals["return"][0]
    assert abs(ret_n - ret_m) <= EVAL_SE * se
