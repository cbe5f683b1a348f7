"""What one small-minibatch Adam step of PPO costs in ppo_jax, against what this CPU allows.

    python scripts/learner_cost.py [--rounds 7] [--profile] [--flags "XLA FLAGS" ...] [--json PATH]

The layout is pinned (not read from a preset, so the figures keep their meaning when
presets change): RL Zoo's HalfCheetah PPO, 512 samples per update (8 envs x 64 steps)
in 8 minibatches of 64, 20 epochs, policy and value MLPs 256x256 ReLU, obs 17, act 6,
global-norm clipping and Adam. Measured in one process, the candidates timed in turns
(``--rounds`` rounds, the best of each), so that a noisy machine moves all of them alike:

- ``ours``: ppo_jax's PPO update (``ppo_jax.algos.ppo``, the one the compiled chunk runs)
  on fixed samples, per Adam step: minibatches shuffled each epoch, advantages
  normalised per minibatch, every metric of the chunk.
- ``ours+kl_stop``: the same with a KL bound set that never binds (``target_kl=1e9``):
  the per-step ``lax.cond`` that early stopping needs.
- ``bare``: the same loss and optimiser (optax) written plainly over pre-shuffled
  minibatches in one ``lax.scan``: the naive ceiling.
- ``dots``: only the 16 matrix products of a step (forward, and the backward's input and
  weight gradients) at the step's shapes, chained through a ``lax.scan``: the floor that
  the matmul speed of this machine sets at 64 rows.
- ``bare@N``: ``bare`` at minibatches of N samples (per sample), for the FLOP rate at
  larger shapes.
- ``chunk``: the whole compiled chunk of that layout on the native backend (rollout,
  GAE, update), per env step, and the update's share of it.

``--profile`` adds JAX's profiler over ``ours`` and ``ours+kl_stop`` with XLA:CPU's per-op trace events: the
step's time per kind of op (matrix products, Adam's elementwise passes, copies, ...).
``--flags`` reruns ``ours``, ``bare`` and ``dots`` in a child process per set of XLA flags.
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import os
import platform
import subprocess
import sys
import tempfile
import time

import ppo_jax  # noqa: F401  (the package's CPU settings, as every entry point has them)

# isort: split

import jax
import jax.numpy as jnp
import numpy as np
import optax

from ppo_jax.algos import base, ppo

OBS, ACT, HIDDEN = 17, 6, 256
LAYOUT = dict(
    env="halfcheetah",
    backend="native",
    num_envs=8,
    unroll_length=64,
    num_minibatches=8,
    update_epochs=20,
    policy_hidden=(HIDDEN, HIDDEN),
    value_hidden=(HIDDEN, HIDDEN),
    activation="relu",
    max_grad_norm=0.8,
    clip_eps=0.1,
    normalize_rewards=True,
    iterations_per_chunk=5,
    output_dir=None,
    progress=False,
)
#: Adam steps and env steps per update of the layout.
STEPS = LAYOUT["update_epochs"] * LAYOUT["num_minibatches"]
BATCH = LAYOUT["num_envs"] * LAYOUT["unroll_length"]


def flops_per_sample() -> float:
    """Multiply-adds of the two MLPs' forward pass, x2 for FLOPs, x3 for forward + backward."""
    macs = (OBS * HIDDEN + HIDDEN * HIDDEN + HIDDEN * ACT) + (OBS * HIDDEN + HIDDEN * HIDDEN + HIDDEN)
    return 2.0 * 3.0 * macs


def samples(n: int, key: int = 1) -> base.Samples:
    k = jax.random.split(jax.random.PRNGKey(key), 6)
    normal = jax.random.normal
    return base.Samples(
        normal(k[0], (n, OBS)), normal(k[1], (n, ACT)), normal(k[2], (n,)) - 5.0,
        normal(k[3], (n,)), normal(k[4], (n,)), normal(k[5], (n,)),
    )  # fmt: skip


def ours(target_kl: float | None) -> tuple[callable, tuple, int]:
    """ppo_jax's update of the pinned layout, jitted; (fn, args, Adam steps per call)."""
    cfg = ppo_jax.TrainConfig(**{**LAYOUT, "target_kl": target_kl})
    trainer = ppo_jax.make_train(cfg)
    state = jax.jit(trainer.init)(jax.random.PRNGKey(0))
    ctx = base.Context(cfg, trainer.networks, None, 1)
    learner = ppo.make_learner(ctx)
    fn = jax.jit(
        lambda p, o, s, key: learner.update(p, o, s, state.obs_stats, state.hparams, jnp.float32(3e-4), key)[:2]
    )
    args = (state.params, state.opt_state, samples(cfg.batch_size), jax.random.PRNGKey(2))
    return fn, args, cfg.update_epochs * cfg.num_minibatches


def _mlp(layers, x):
    for i, (w, b) in enumerate(layers):
        x = x @ w + b
        x = jax.nn.relu(x) if i < len(layers) - 1 else x
    return x


def _init(key, sizes):
    keys = jax.random.split(key, len(sizes) - 1)
    return [
        (jax.random.normal(k, (a, b)) / np.sqrt(a), jnp.zeros(b))
        for k, a, b in zip(keys, sizes[:-1], sizes[1:], strict=True)
    ]


def bare(minibatch: int, steps: int = STEPS) -> tuple[callable, tuple, int]:
    """The same loss and optax optimiser, written plainly, over pre-laid minibatches."""
    params = {
        "pi": _init(jax.random.PRNGKey(0), [OBS, HIDDEN, HIDDEN, ACT]),
        "v": _init(jax.random.PRNGKey(1), [OBS, HIDDEN, HIDDEN, 1]),
        "log_std": jnp.zeros(ACT),
    }
    opt = optax.chain(optax.clip_by_global_norm(0.8), optax.scale_by_adam(eps=1e-5))

    def loss(p, mb: base.Samples):
        value = _mlp(p["v"], mb.obs)[:, 0]
        mean, log_std = _mlp(p["pi"], mb.obs), p["log_std"]
        log_prob = jnp.sum(-0.5 * jnp.square((mb.raw_action - mean) * jnp.exp(-log_std)) - log_std, -1)
        ratio = jnp.exp(log_prob - mb.log_prob)
        adv = (mb.advantage - mb.advantage.mean()) / (mb.advantage.std() + 1e-8)
        pg = -jnp.mean(jnp.minimum(ratio * adv, jnp.clip(ratio, 0.9, 1.1) * adv))
        return pg + 0.5 * 0.5 * jnp.mean(jnp.square(value - mb.ret)) - 4e-4 * jnp.sum(log_std)

    def step(carry, mb):
        p, s = carry
        updates, s = opt.update(jax.grad(loss)(p, mb), s, p)
        return (jax.tree.map(lambda a, u: a - 3e-4 * u, p, updates), s), None

    mbs = jax.tree.map(lambda x: x.reshape((steps, minibatch) + x.shape[1:]), samples(steps * minibatch))
    fn = jax.jit(lambda p, s, mbs: jax.lax.scan(step, (p, s), mbs)[0])
    return fn, (params, opt.init(params), mbs), steps


def dots(minibatch: int = 64, steps: int = STEPS) -> tuple[callable, tuple, int]:
    """The 16 matrix products of one step at its shapes, nothing else (see the docstring)."""
    shapes = [(OBS, HIDDEN), (HIDDEN, HIDDEN), (HIDDEN, ACT), (OBS, HIDDEN), (HIDDEN, HIDDEN), (HIDDEN, 1)]
    weights = [jax.random.normal(jax.random.PRNGKey(i), s) / np.sqrt(s[0]) for i, s in enumerate(shapes)]
    xs = jax.random.normal(jax.random.PRNGKey(9), (steps, minibatch, OBS))

    def step(ws, x):
        grads = []
        for net in (ws[:3], ws[3:]):
            acts = [x]
            for w in net:
                acts.append(acts[-1] @ w)  # forward: 3 products
            g = jnp.ones_like(acts[-1])
            for i in (2, 1, 0):
                grads.append(acts[i].T @ g)  # weight gradient: 3 products
                if i:
                    g = g @ net[i].T  # input gradient of the upper two layers: 2 products
        grads = grads[:3][::-1] + grads[3:][::-1]
        return [w - 1e-9 * g for w, g in zip(ws, grads, strict=True)], None

    fn = jax.jit(lambda ws, xs: jax.lax.scan(step, ws, xs)[0])
    return fn, (weights, xs), steps


def chunk() -> tuple[callable, tuple, int]:
    """The pinned layout's compiled chunk; (fn, args, env steps per call)."""
    cfg = ppo_jax.TrainConfig(**LAYOUT)
    trainer = ppo_jax.make_train(cfg)
    state = trainer.place(jax.jit(trainer.init)(jax.random.PRNGKey(0)))
    compiled = trainer.compile_chunk(state)
    holder = [state]

    def run():
        holder[0], _ = compiled(holder[0])
        return holder[0].params

    return run, (), cfg.batch_size * cfg.iterations_per_chunk


def timed_rounds(candidates: dict[str, tuple[callable, tuple, int]], rounds: int) -> dict[str, float]:
    """Seconds per unit (Adam step, sample or env step) of each candidate: the best of
    ``rounds`` calls, the candidates called in turns."""
    for fn, args, _ in candidates.values():  # compile and warm
        jax.block_until_ready(fn(*args))
    best = {name: float("inf") for name in candidates}
    for _ in range(rounds):
        for name, (fn, args, units) in candidates.items():
            t0 = time.perf_counter()
            jax.block_until_ready(fn(*args))
            best[name] = min(best[name], (time.perf_counter() - t0) / units)
    return best


def profile(fn, args, steps: int) -> dict[str, float]:
    """Microseconds per Adam step by kind of XLA:CPU op (summed over threads)."""
    with tempfile.TemporaryDirectory() as d:
        with jax.profiler.trace(d, create_perfetto_trace=True):
            for _ in range(3):
                jax.block_until_ready(fn(*args))
        events = json.load(gzip.open(glob.glob(f"{d}/**/*.trace.json.gz", recursive=True)[0]))["traceEvents"]
    kinds: collections.Counter = collections.Counter()
    for e in events:
        name = e.get("name", "")
        if e.get("ph") != "X" or name.startswith(("ThunkExecutor", "$", "while", "cond", "Pjit", "end:")):
            continue
        if "dot" in name or name.startswith("ynn_fusion"):
            kind = "matrix products"
        elif name.startswith("copy"):
            kind = "copies"
        elif name.startswith(("multiply_add", "multiply_subtract", "broadcast_divide", "select_divide", "add_sqrt")):
            kind = "Adam and clipping (elementwise)"
        else:
            kind = "other"
        kinds[kind] += e["dur"]
    return {k: v / (3 * steps) for k, v in kinds.most_common()}


def child(flags: str, rounds: int) -> dict[str, float]:
    """``ours``, ``bare`` and ``dots`` under ``XLA_FLAGS=flags``, in a fresh process."""
    env = {**os.environ, "XLA_FLAGS": f"{os.environ.get('XLA_FLAGS', '')} {flags}".strip()}
    out = subprocess.run(
        [sys.executable, __file__, "--child", "--rounds", str(rounds)], env=env, capture_output=True, text=True
    )
    if out.returncode:
        return {"error": out.stderr.strip().splitlines()[-1] if out.stderr.strip() else f"exit {out.returncode}"}
    return json.loads(out.stdout.strip().splitlines()[-1])


def parse_args() -> argparse.Namespace:
    """The command line."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--profile", action="store_true")
    ap.add_argument("--flags", nargs="*", default=[], help="XLA flag sets to rerun ours, bare and dots under")
    ap.add_argument("--json", default=None)
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    return ap.parse_args()


def measure_all(rounds: int) -> tuple[dict[str, tuple[callable, tuple, int]], dict[str, float], dict]:
    """``(steps, per_step, result)``: the Adam-step candidates, their seconds per step, and every figure."""
    steps = {"ours": ours(None), "ours+kl_stop": ours(1e9), "bare": bare(64), "dots": dots(64)}
    per_step = timed_rounds(steps, rounds)
    sizes = {f"bare@{n}": bare(n, steps=max(8, 10240 // n)) for n in (64, 256, 1024, 4096)}
    per_sample = {k: v / int(k.split("@")[1]) for k, v in timed_rounds(sizes, max(3, rounds // 2)).items()}
    per_env_step = timed_rounds({"chunk": chunk()}, max(3, rounds // 2))["chunk"]

    fps = flops_per_sample()
    result = {
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores",
        "us_per_adam_step_64": {k: v * 1e6 for k, v in per_step.items()},
        "us_per_sample": {k: v * 1e6 for k, v in per_sample.items()},
        "gflops": {k: fps / v / 1e9 for k, v in per_sample.items()},
        "chunk_env_steps_per_s": 1.0 / per_env_step,
        "update_share_of_chunk": per_step["ours"] * STEPS / (per_env_step * BATCH),
    }
    return steps, per_step, result


def print_result(result: dict, per_step: dict[str, float], rounds: int) -> None:
    """Prints the per-step, per-sample and chunk figures of :func:`measure_all`."""
    fps = flops_per_sample()
    print(f"one 64-sample Adam step, {rounds} rounds, best of each ({result['machine']}):")
    for k, v in result["us_per_adam_step_64"].items():
        print(f"  {k:14s} {v:7.0f} us   {fps * 64 / (v * 1e-6) / 1e9:6.1f} GFLOP/s")
    print("plain loss + Adam at larger minibatches:")
    for k, v in result["us_per_sample"].items():
        print(f"  {k:14s} {v:7.2f} us/sample  {result['gflops'][k]:6.1f} GFLOP/s")
    print(
        f"chunk (rollout + GAE + update, native): {result['chunk_env_steps_per_s']:.0f} env steps/s; "
        f"update share {result['update_share_of_chunk']:.2f}; "
        f"the update alone would allow {BATCH / (per_step['ours'] * STEPS):.0f}, the dots alone "
        f"{BATCH / (per_step['dots'] * STEPS):.0f}"
    )


def profile_steps(result: dict, steps: dict[str, tuple[callable, tuple, int]]) -> None:
    """Profiles ``ours`` and ``ours+kl_stop``, prints their time by kind of op and adds it to ``result``."""
    if "xla_cpu_enable_xprof_traceme" not in os.environ.get("XLA_FLAGS", ""):
        print("(--profile: per-op events need XLA_FLAGS=--xla_cpu_enable_xprof_traceme=true)")
    result["profile_us_per_step"] = {}
    for name in ("ours", "ours+kl_stop"):
        fn, fargs, n = steps[name]
        result["profile_us_per_step"][name] = kinds = profile(fn, fargs, n)
        print(f"{name}, per Adam step by kind of op (thread time, profiler on):")
        for k, v in kinds.items():
            print(f"  {k:34s} {v:7.1f} us")


def rerun_under_flags(result: dict, flag_sets: list[str], rounds: int) -> None:
    """Reruns ``ours``, ``bare`` and ``dots`` in a child per flag set (none first), prints and adds them to ``result``."""
    result["flags"] = {}
    print("under XLA flags (a child process each; us per 64-sample step):")
    for flags in ["", *flag_sets]:
        result["flags"][flags or "(none)"] = r = child(flags, rounds)
        print(f"  {flags or '(none)':55s} " + "  ".join(f"{k} {v:.0f}" if k != "error" else v for k, v in r.items()))


def main() -> None:
    """Times the candidates (in a ``--child``: only ours, bare and dots) and prints (and writes) the figures."""
    args = parse_args()

    if args.child:
        best = timed_rounds({"ours": ours(None), "bare": bare(64), "dots": dots(64)}, args.rounds)
        print(json.dumps({k: v * 1e6 for k, v in best.items()}))
        return

    steps, per_step, result = measure_all(args.rounds)
    print_result(result, per_step, args.rounds)
    if args.profile:
        profile_steps(result, steps)
    if args.flags:
        rerun_under_flags(result, args.flags, args.rounds)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=1)


if __name__ == "__main__":
    main()
