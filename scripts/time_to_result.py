"""Wall time to a Gymnasium-scored return on a MuJoCo task: ppo_jax (each backend), Brax's PPO,
Stable-Baselines3 PPO (PyTorch) and SBX PPO (Stable-Baselines in JAX).

    python scripts/time_to_result.py [--env halfcheetah] [--trainers ppo_jax ppo_jax_mjx brax sb3 sbx]
        [--target R] [--budget-min 20] [--episodes 5] [--seeds 0 1 2] [--json PATH] [--cache]
        [--ppo-jax KEY=VALUE ...]

``brax``, ``sb3`` and ``sbx`` need the ``bench`` extra (on a CPU-only machine
``pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu`` first,
then ``pip install -c constraints.txt -e '.[bench]'``); a trainer whose packages are
missing is skipped with a message saying what to install.

The trainers run one after another (for each seed of ``--seeds``), each in its own
child process, on the same machine. Each child's clock starts when the child starts (imports and compiling
included) and is stopped while it scores. Training stops at the first score
at or above ``--target``, or at the first score after ``--budget-min`` minutes
of training time (each trainer trains at least once).

``--target`` defaults to the task's best published 1M-step PPO return
(:data:`TARGETS`, the first figure of each task in ``ppo_jax.presets.PUBLISHED``:
HalfCheetah 5819, SB3 RL Zoo; Hopper 2609, Tianshou; Reacher -4.1, Tianshou;
Humanoid 787, Tianshou; HumanoidStandup 109,326, CleanRL at 8M steps). The goal:
ppo_jax in at most a fifth of SB3's time wherever SB3 reaches the target within
its budget.

Scoring is the same for all: the deterministic policy (the Gaussian's mean,
with the trainer's observation normaliser) plays ``--episodes`` episodes of
``gymnasium.make("<Task>-v5")``, native MuJoCo with the file's own solver, from
reset seeds ``10_000 + i``; the score is the mean undiscounted return.

Settings, each trainer's own recommended ones for the task:

- ``ppo_jax`` / ``ppo_jax_mjx``: the task's preset (``ppo_jax.preset(env)``,
  what ``python -m ppo_jax.train --env E`` runs) on the native backend / on
  MJX, compiled from scratch unless ``--cache`` (the CLI's persistent
  compilation cache, at ``$PPO_JAX_CACHE``), scored after every compiled chunk.
  The chunk is driven directly (``Trainer.chunk``), without the CLI's
  evaluations, logs and checkpoints.
- ``brax`` (HalfCheetah only): Brax's published HalfCheetah PPO settings (unroll
  20, batch 512 x 32 minibatches, 8 epochs, discount 0.95, learning rate 3e-4,
  entropy 1e-3, observation normalisation) on our MJX ``halfcheetah`` task,
  with one change: 1024 envs instead of 2048, because 1024 envs per device in
  one vmap stall XLA:CPU (see docs/BENCHMARKS.md); each update still sees the
  same 16,384 unrolls. ``num_evals`` only sets how often it is scored (every
  training step, 327,680 env steps); Brax's own evaluations are off.
- ``sb3``: the RL Baselines3 Zoo hyperparameters for PPO on the task
  (``SB3_ZOO`` in ``scripts/peer_settings.py``; one env, ``VecNormalize``; HumanoidStandup gets SB3's
  defaults with ``VecNormalize``, not the Zoo's 10M-step HumanoidStandup-v2
  entry) on the native Gymnasium env, scored every 20,480 env steps; torch on one
  thread (~490 env steps/s here on HalfCheetah against ~430 on two).
- ``sbx``: the same settings, environment and scoring on SBX's PPO (``sbx-rl``:
  flax networks and an optax Adam, one jitted minibatch update at a time).

The summary gives, per trainer, the seeds that reached the target, the mean +- std
of their time to it, and each trainer's time and training rate (env steps per
second of training time) over ppo_jax's.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import platform
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

START = time.perf_counter()  # the child's clock: before jax, torch or MuJoCo are imported

from peer_settings import BRAX_HALFCHEETAH, zoo_settings  # noqa: E402  (scripts/, beside this file)

from ppo_jax.presets import PUBLISHED  # noqa: E402  (imports jax: after START, on every child's clock)

TRAINERS = ("ppo_jax", "ppo_jax_mjx", "brax", "sb3", "sbx")
#: The modules each trainer needs beyond the project's own dependencies, and how to get them.
EXTRAS: dict[str, tuple[tuple[str, ...], str]] = {
    "brax": (("brax",), "pip install -c constraints.txt -e '.[bench]'"),
    "sb3": (("torch", "stable_baselines3"), "the bench extra (see this script's docstring)"),
    "sbx": (("sbx",), "the bench extra (see this script's docstring)"),
}
SCORE_SEED = 10_000

#: The target of each task: its best published 1M-step PPO return, the first entry of
#: ``ppo_jax.presets.PUBLISHED`` (see the module docstring).
TARGETS: dict[str, float] = {env: scores[0][0] for env, scores in PUBLISHED.items()}


def env_id(env: str) -> str:
    import envs

    return envs.gymnasium_id(env)


class Stop(Exception):
    """Raised from a trainer's callback to end its training."""


class Run:
    """The clock, the scores so far and the stopping rule of one child."""

    def __init__(self, name: str, env: str, target: float, budget_s: float, episodes: int, overrides: list[str]):
        import gymnasium

        self.name, self.target, self.budget_s, self.episodes = name, target, budget_s, episodes
        self.overrides = overrides  # ppo_jax's --ppo-jax pairs, recorded with the result
        self.task = env
        self.env = gymnasium.make(env_id(env))
        self.scoring_s = 0.0
        self.scores: list[dict[str, float]] = []

    def train_s(self) -> float:
        """Seconds since the child started, less the time spent scoring."""
        return time.perf_counter() - START - self.scoring_s

    def score(self, env_steps: int, policy: Callable[[np.ndarray], np.ndarray]) -> bool:
        """Scores ``policy``; returns True when training should stop."""
        from ppo_jax.tools.scoring import play_gymnasium

        train_s = self.train_s()
        t0 = time.perf_counter()
        returns, _ = play_gymnasium(policy, self.env, self.episodes, SCORE_SEED)
        self.scoring_s += time.perf_counter() - t0
        self.scores.append({"train_s": train_s, "env_steps": int(env_steps), "score": float(np.mean(returns))})
        print(
            f"[{self.name}] {train_s / 60:6.2f} min  {env_steps:>11,} env steps  score {np.mean(returns):9.2f}",
            file=sys.stderr,
            flush=True,
        )
        return bool(np.mean(returns) >= self.target) or (env_steps > 0 and train_s >= self.budget_s)

    def result(self) -> dict[str, Any]:
        hit = next((s for s in self.scores if s["score"] >= self.target), None)
        best = max(self.scores, key=lambda s: s["score"])
        return {
            "trainer": self.name,
            "env": self.task,
            "overrides": self.overrides,
            "target": self.target,
            "reached": hit is not None,
            "train_s_to_target": hit["train_s"] if hit else None,
            "env_steps_to_target": hit["env_steps"] if hit else None,
            "best_score": best["score"],
            "best_at_env_steps": best["env_steps"],
            "train_s_total": self.scores[-1]["train_s"],
            "env_steps_total": self.scores[-1]["env_steps"],
            "scoring_s": self.scoring_s,
            "budget_s": self.budget_s,
            "scores": self.scores,
        }


# ---------------------------------------------------------------------------- the three trainers


def parse_overrides(pairs: list[str]) -> dict[str, Any]:
    """``["gamma=0.98", "policy_hidden=[256,256]"]`` -> TrainConfig overrides (JSON values, else strings)."""
    out: dict[str, Any] = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep:
            raise SystemExit(f"--ppo-jax takes KEY=VALUE pairs, got {pair!r}")
        try:
            parsed = json.loads(value)
        except json.JSONDecodeError:
            parsed = value
        out[key] = tuple(parsed) if isinstance(parsed, list) else parsed
    return out


def run_ppo_jax(run: Run, seed: int, overrides: dict[str, Any], cache: bool, backend: str) -> None:
    import ppo_jax  # sets up one XLA:CPU host device per core before jax starts

    # isort: split

    import jax

    from ppo_jax.cli import enable_compilation_cache
    from ppo_jax.host.result import deterministic_policy

    if cache:  # as `python -m ppo_jax.train` does
        enable_compilation_cache()

    cfg = ppo_jax.preset(run.task, output_dir=None, progress=False, seed=seed, **{"backend": backend, **overrides})
    trainer = ppo_jax.make_train(cfg)
    state = trainer.place(jax.jit(trainer.init)(ppo_jax.run_keys(cfg.seed)[0]))
    chunk = trainer.compile_chunk(state)
    if run.score(0, deterministic_policy(trainer, state)):
        return
    while True:
        state, metrics = chunk(state)
        jax.block_until_ready(state)
        if run.score(int(state.iteration) * cfg.batch_size, deterministic_policy(trainer, state)):
            return


def run_brax(run: Run, seed: int, num_envs: int = 1024) -> None:
    import ppo_jax  # noqa: F401  (one XLA:CPU host device per core, as for ours)

    # isort: split

    import jax
    import jax.numpy as jnp

    import envs

    sys.path.insert(0, str(Path(__file__).parent))
    from brax_adapter import brax_env, install_device_put_shims

    with contextlib.redirect_stdout(io.StringIO()):  # MJX's "Failed to import warp" notice
        from brax.training.agents.ppo import train as brax_ppo
    install_device_put_shims(getattr(brax_ppo, "_PMAP_AXIS_NAME", "i"))

    task = envs.make("halfcheetah")
    low, high = np.asarray(task.action_low), np.asarray(task.action_high)
    hp = dict(BRAX_HALFCHEETAH)
    per_step = hp["batch_size"] * hp["num_minibatches"] * hp["unroll_length"]
    num_evals = -(-hp["num_timesteps"] // per_step) + 1  # one training step per epoch, scored after each

    def params_fn(step: int, make_policy: Callable[..., Any], params: Any) -> None:
        act = jax.jit(make_policy(params, deterministic=True))
        key = jax.random.PRNGKey(0)

        def policy(obs: np.ndarray) -> np.ndarray:
            a = np.asarray(act(jnp.asarray(obs)[None], key)[0][0])
            return low + (a + 1.0) * 0.5 * (high - low)  # as brax_env maps Brax's [-1, 1] actions

        if run.score(step, policy):
            raise Stop

    with contextlib.suppress(Stop):
        brax_ppo.train(
            environment=brax_env(task),
            num_envs=num_envs,
            seed=seed,
            num_evals=num_evals,
            run_evals=False,
            num_eval_envs=1,
            policy_params_fn=params_fn,
            max_devices_per_host=len(jax.devices()),
            **hp,
        )


def run_stable_baselines(run: Run, seed: int, jax_version: bool, score_every: int = 20_480) -> None:
    """SB3's PPO (PyTorch on one thread) or, with ``jax_version``, SBX's, on RL Zoo's settings."""
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize

    if jax_version:
        import flax.linen as nn
        from sbx import PPO

        relu = nn.relu
    else:
        import torch
        from stable_baselines3 import PPO
        from torch import nn

        torch.set_num_threads(1)  # its fastest here: ~490 env steps/s against ~430 with two threads
        relu = nn.ReLU
    settings, policy_kwargs = zoo_settings(run.task, relu)
    env = VecNormalize(make_vec_env(env_id(run.task), n_envs=1, seed=seed))
    extra = {} if jax_version else {"device": "cpu"}
    model = PPO("MlpPolicy", env, seed=seed, policy_kwargs=policy_kwargs, **settings, **extra)

    def policy(obs: np.ndarray) -> np.ndarray:
        return np.asarray(model.predict(env.normalize_obs(obs), deterministic=True)[0])

    if run.score(0, policy):
        return
    while True:
        model.learn(score_every, reset_num_timesteps=False)
        if run.score(model.num_timesteps, policy):
            return


# ---------------------------------------------------------------------------- driver


def child(name: str, args: argparse.Namespace) -> None:
    overrides = args.ppo_jax if name.startswith("ppo_jax") else []
    run = Run(name, args.env, args.target, args.budget_min * 60, args.episodes, overrides)
    seed = args.seeds[0]
    if name in ("ppo_jax", "ppo_jax_mjx"):
        backend = "native" if name == "ppo_jax" else "mjx"
        run_ppo_jax(run, seed, parse_overrides(overrides), args.cache, backend)
    elif name == "brax":
        run_brax(run, seed)
    else:
        run_stable_baselines(run, seed, jax_version=name == "sbx")
    print("RESULT " + json.dumps({**run.result(), "seed": seed}), flush=True)


def missing(name: str) -> str | None:
    """What to install for trainer ``name``, when a module it needs is not there."""
    import importlib.util

    modules, how = EXTRAS.get(name, ((), ""))
    absent = [m for m in modules if importlib.util.find_spec(m) is None]
    return f"needs {', '.join(absent)}: {how}" if absent else None


def summary(rows: list[dict[str, Any]], budget_s: float) -> list[str]:
    """Per trainer: seeds reaching the target, time to it (mean +- std), and the ratios
    of its time and its training rate to ppo_jax's."""

    def stats(name: str) -> dict[str, Any] | None:
        runs = [r for r in rows if r["trainer"] == name and not r.get("error")]
        if not runs:
            return None
        hits = [r["train_s_to_target"] for r in runs if r["reached"]]
        rate = float(np.mean([r["env_steps_total"] / max(r["train_s_total"], 1e-9) for r in runs]))
        return {"runs": len(runs), "hits": hits, "rate": rate}

    ours = stats("ppo_jax")
    lines = []
    for name in dict.fromkeys(r["trainer"] for r in rows):
        st = stats(name)
        if st is None:
            lines.append(f"{name:>12}  {next(r['error'] for r in rows if r['trainer'] == name)}")
            continue
        hits = st["hits"]
        line = f"{name:>12}  {len(hits)}/{st['runs']} seeds reached the target"
        if hits:
            line += f" in {np.mean(hits) / 60:.2f} +- {np.std(hits) / 60:.2f} min"
        line += f"; {st['rate']:,.0f} env steps/s of training"
        if ours and name != "ppo_jax":
            line += f"; rate {ours['rate'] / st['rate']:.1f}x below ppo_jax's"
            if ours["hits"] and len(hits) == st["runs"]:
                line += f", time to target {np.mean(hits) / np.mean(ours['hits']):.1f}x ppo_jax's"
            elif ours["hits"] and not hits:
                line += f", time to target > {budget_s / np.mean(ours['hits']):.1f}x ppo_jax's (budget ran out)"
        lines.append(line)
    return lines


def fmt_row(r: dict[str, Any]) -> str:
    if r.get("error"):
        return f"{r['trainer']:>8}  failed: {r['error']}"
    to = (
        f"{r['train_s_to_target'] / 60:6.2f} min at {r['env_steps_to_target']:>10,} steps"
        if r["reached"]
        else f"not reached in {r['train_s_total'] / 60:.1f} min / {r['env_steps_total']:,} steps"
    )
    return f"{r['trainer']:>8}  {to}  (best {r['best_score']:.1f} at {r['best_at_env_steps']:,} steps)"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", choices=sorted(TARGETS), default="halfcheetah")
    parser.add_argument("--trainers", nargs="+", choices=TRAINERS, default=["ppo_jax", "sb3", "sbx"])
    parser.add_argument("--target", type=float, help="Gymnasium return to reach (default: the task's TARGETS)")
    parser.add_argument("--budget-min", type=float, default=20.0, help="training minutes per trainer at most")
    parser.add_argument("--episodes", type=int, default=5, help="Gymnasium episodes per score")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0], help="each trainer trains once per seed")
    parser.add_argument("--json", help="write the results (a list, one object per trainer) here")
    parser.add_argument(
        "--cache",
        action="store_true",
        help="ppo_jax uses the persistent compilation cache, as its CLI does (a second run skips compiling)",
    )
    parser.add_argument(
        "--ppo-jax",
        nargs="*",
        default=[],
        metavar="KEY=VALUE",
        help="overrides of ppo_jax's preset for --env, e.g. init_log_std=-1 gamma=0.98",
    )
    parser.add_argument("--child", choices=TRAINERS, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.target is None:
        args.target = TARGETS[args.env]
    if "brax" in args.trainers and args.env != "halfcheetah":
        parser.error("brax has published settings for halfcheetah only; drop brax from --trainers")
    if args.episodes < 1 or args.budget_min <= 0:
        parser.error("--episodes must be >= 1 and --budget-min > 0")
    if args.child:
        child(args.child, args)
        return

    print(f"{platform.node()} ({os.cpu_count()} CPUs); target {args.target} on {env_id(args.env)}", flush=True)
    passed = ["--env", args.env, "--target", str(args.target), "--budget-min", str(args.budget_min)]
    passed += ["--episodes", str(args.episodes), "--ppo-jax", *args.ppo_jax]
    passed += ["--cache"] if args.cache else []
    rows: list[dict[str, Any]] = []
    for name in args.trainers:
        if why := missing(name):
            print(f"{name:>8}  skipped: {why}", flush=True)
            rows.append({"trainer": name, "error": f"skipped: {why}"})
            continue
        for seed in args.seeds:
            proc = subprocess.run(
                [sys.executable, __file__, *passed, "--seeds", str(seed), "--child", name],
                stdout=subprocess.PIPE,
                text=True,
                check=False,
            )
            lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
            if proc.returncode or not lines:
                rows.append({"trainer": name, "seed": seed, "error": f"exit code {proc.returncode}"})
            else:
                rows.append(json.loads(lines[-1][len("RESULT ") :]))
            print(f"seed {seed}  " + fmt_row(rows[-1]), flush=True)
            if args.json:
                Path(args.json).write_text(json.dumps(rows, indent=2))
    print("\n" + "\n".join(summary(rows, args.budget_min * 60)))


if __name__ == "__main__":
    main()
