"""How far native MuJoCo moves from itself: the spread that tests/test_fidelity.py's tolerances
are measured against.

On the fidelity test's own draws (its seeds, strides, sample counts and solver settings),
every native step is replayed twice from the recorded state: as recorded, and with ``qpos``
and ``qvel`` perturbed by uniform noise of ``--eps`` (1e-6 by default), or with ``--eps 0``
rounded to float32 (what MJX starts from). The one-step table gives each compared
quantity's worst ``|perturbed - replayed| / (1 + |replayed|)`` and the samples (over all
quantities at once) where it exceeds the test's tolerance; the open-loop table gives the
episodes whose termination step changes and the worst 10- and 50-step return errors. A
tolerance or outlier allowance below what native does against itself could not be met by
any simulator; one far above it lets real errors through.

    python scripts/fidelity_spread.py                   # every task
    python scripts/fidelity_spread.py ant halfcheetah --eps 1e-6 --draws 3
    python scripts/fidelity_spread.py --eps 0 --draws 1  # float32 rounding: one draw is all
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))

import conftest  # noqa: E402  (the MJX batch sizes and options the fidelity test uses)
import test_fidelity as fidelity  # noqa: E402

import envs  # noqa: E402
from envs.reference import collect_transitions, make_native, replay_step  # noqa: E402


def perturb(x: np.ndarray, eps: float, rng: np.random.Generator) -> np.ndarray:
    """``x`` plus uniform noise of half-width ``eps``; with ``eps`` 0, ``x`` rounded to float32
    (what MJX starts from)."""
    if eps == 0:
        return x.astype(np.float32).astype(np.float64)
    return x + rng.uniform(-eps, eps, x.shape)


def relative(a, b) -> np.ndarray:
    """``|a - b| / (1 + |b|)``, the fidelity test's error, per sample (the worst entry of each row)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    err = np.abs(a - b) / (1.0 + np.abs(b))
    return err.reshape(len(err), -1).max(1)


def one_step(name: str, eps: float, draws: int) -> None:
    task = envs.make(name, **conftest.MJX_OPTIONS.get(name, {}))
    env = make_native(name, like=task)
    samples = fidelity.ONE_STEP_SAMPLES_OF.get(name, fidelity.ONE_STEP_SAMPLES)
    native = collect_transitions(env, samples, fidelity.STRIDE[name], fidelity.SEED)
    tol = fidelity.ONE_STEP_TOL[name]
    rng = np.random.default_rng(0)
    worst: dict[str, float] = {}
    over_any, terminations = [], []
    for _ in range(draws):
        base, moved = [], []
        for i in range(samples):
            state = native.qpos[i], native.qvel[i], native.qacc_warmstart[i]
            base.append(replay_step(env, *state, native.action[i]))
            q, v = perturb(state[0], eps, rng), perturb(state[1], eps, rng)
            moved.append(replay_step(env, q, v, state[2], native.action[i]))
        ours, ref = (fidelity.obs_parts(name, np.stack([r[0] for r in rs])) for rs in (moved, base))
        quantities = {k: (ours[k], ref[k]) for k in ours}
        quantities["reward"] = (np.array([m[1] for m in moved]), np.array([b[1] for b in base]))
        for k in base[0][3]:
            key = k if k.startswith("reward_") else f"info {k}"
            quantities[key] = (np.array([m[3][k] for m in moved]), np.array([b[3][k] for b in base]))
        over = np.zeros(samples, bool)
        for k, (a, b) in quantities.items():
            err = relative(a, b)
            worst[k] = max(worst.get(k, 0.0), float(err.max()))
            over |= err > tol["info" if k.startswith("info ") else k]
        over_any.append(int(over.sum()))
        terminations.append(int(sum(m[2] != b[2] for m, b in zip(moved, base, strict=True))))
    env.close()
    print(f"{name}: one step, {samples} samples x {draws} draws, eps {eps:g}")
    for k, w in worst.items():
        print(f"  {k:28s} worst {w:9.3g}   test tol {tol['info' if k.startswith('info ') else k]:g}")
    print(f"  samples over the test's tolerances (any quantity): {over_any}; terminations changed: {terminations}")


def open_loop(name: str, eps: float, draws: int) -> None:
    if name not in [getattr(t, "values", (t,))[0] for t in fidelity.OPEN_LOOP_TASKS]:
        return
    task = envs.make(name, **conftest.MJX_OPTIONS.get(name, {}))
    env = make_native(name, like=task)
    n, steps = conftest.MJX_BATCH[name], fidelity.OPEN_LOOP_STEPS
    rng = np.random.default_rng(fidelity.OPEN_LOOP_SEED)  # the test's actions
    actions = rng.uniform(task.action_low, task.action_high, (steps, n, task.action_size)).astype(np.float32)
    noise = np.random.default_rng(1)

    def episode(i: int, moved: bool) -> np.ndarray:
        env.reset(seed=fidelity.OPEN_LOOP_SEED + i)
        raw = env.unwrapped
        q, v = raw.data.qpos.copy(), raw.data.qvel.copy()
        if moved:
            raw.set_state(perturb(q, eps, noise), perturb(v, eps, noise))
        rewards = np.zeros(steps)
        for t in range(steps):
            _, rewards[t], terminated, _, _ = raw.step(actions[t, i])
            if terminated:
                return rewards[: t + 1]
        return rewards

    tol = fidelity.OPEN_LOOP_TOL[name]
    print(f"{name}: open loop, {n} episodes of {steps} steps x {draws} draws, eps {eps:g}")
    base = [episode(i, False) for i in range(n)]
    for _ in range(draws):
        moved = [episode(i, True) for i in range(n)]
        lengths = sum(len(a) != len(b) for a, b in zip(moved, base, strict=True))
        r10 = relative([a[:10].sum() for a in moved], [b[:10].sum() for b in base])
        r50 = relative([a.sum() for a in moved], [b.sum() for b in base])
        mean = abs(np.mean([a.sum() for a in moved]) - np.mean([b.sum() for b in base]))
        print(
            f"  termination step changed in {lengths} of {n}; return_10 worst {r10.max():.3g} ({(r10 > tol['return_10']).sum()} over"
            f" tol {tol['return_10']:g}); return_50 worst {r50.max():.3g} ({(r50 > tol['return_50']).sum()} over tol"
            f" {tol['return_50']:g}); mean_return_50 {mean / (1 + abs(np.mean([b.sum() for b in base]))):.3g}"
        )
    env.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("tasks", nargs="*", default=list(envs.GYMNASIUM_IDS))
    parser.add_argument(
        "--eps",
        type=float,
        default=1e-6,
        help="half-width of the uniform perturbation of qpos, qvel; 0: float32 rounding",
    )
    parser.add_argument("--draws", type=int, default=3, help="perturbations of every state")
    args = parser.parse_args()
    for name in args.tasks:
        one_step(name, args.eps, args.draws)
        open_loop(name, args.eps, args.draws)


if __name__ == "__main__":
    main()
