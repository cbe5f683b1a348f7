"""The numbers a refactor must keep, bit for bit: every preset's config as JSON, and the
``metrics.csv`` of short PPO, A2C and TRPO runs on pointmass, a pointmass sweep (2 seeds x 2
learning rates) and two HalfCheetah iterations on the native backend.

    python scripts/fingerprint.py --out /tmp/before          # before the change
    python scripts/fingerprint.py --out /tmp/after --compare /tmp/before

``--compare`` exits 1 naming the first differing file and cell (wall-time columns excepted).
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

import ppo_jax
from ppo_jax import presets

WALL_COLUMNS = {"wall_s", "sps", "env_steps_per_s"}


def write_configs(out: Path) -> None:
    import envs

    for algo in ppo_jax.algos.names():
        for env in envs.names():
            (out / f"config_cpu_{algo}_{env}.json").write_text(presets.preset(env, algo).to_json())
    for algo, tasks in presets.PARALLEL_PRESETS.items():
        for env in tasks:
            (out / f"config_parallel_{algo}_{env}.json").write_text(presets.preset(env, algo, "parallel").to_json())


def write_runs(out: Path) -> None:
    quiet = dict(progress=False, output_dir=str(out / "runs"))
    for algo in ("ppo", "a2c", "trpo"):
        cfg = presets.preset(
            "pointmass", algo, total_timesteps=60_000, eval_every=1, run_name=f"pointmass_{algo}", **quiet
        )
        ppo_jax.train(cfg)
    cfg = presets.preset(
        "halfcheetah",
        backend="native",
        iterations_per_chunk=1,
        eval_every=1,
        num_eval_envs=4,
        run_name="cheetah",
        **quiet,
    )
    ppo_jax.train(cfg.replace(total_timesteps=2 * cfg.batch_size))
    base = presets.preset(
        "pointmass", total_timesteps=40_000, eval_every=1, progress=False, output_dir=str(out / "sweeps")
    )
    ppo_jax.sweep(base, seeds=2, values={"learning_rate": [1e-3, 3e-3]}, name="sweep", log=lambda _: None)


def metrics_files(root: Path) -> dict[str, Path]:
    return {str(p.relative_to(root)).split("_2026")[0]: p for p in sorted(root.rglob("metrics.csv"))}


def compare(after: Path, before: Path) -> int:
    bad = 0
    for p in sorted(before.glob("config_*.json")):
        if (after / p.name).read_text() != p.read_text():
            print(f"differs: {p.name}")
            bad += 1
    old, new = metrics_files(before), metrics_files(after)
    if set(old) != set(new):
        print(f"runs differ: {sorted(set(old) ^ set(new))}")
        return 1
    for name, path in old.items():
        a = list(csv.DictReader(path.open()))
        b = list(csv.DictReader(new[name].open()))
        if len(a) != len(b):
            print(f"{name}: {len(a)} rows before, {len(b)} after")
            bad += 1
            continue
        for i, (ra, rb) in enumerate(zip(a, b, strict=True)):
            diff = [k for k in ra if k not in WALL_COLUMNS and not k.endswith("_s") and ra[k] != rb.get(k)]
            if diff:
                print(f"{name} row {i}: {diff[0]} {ra[diff[0]]} -> {rb.get(diff[0])}")
                bad += 1
                break
    n_configs = len(list(before.glob("config_*.json")))
    print(f"{n_configs} configs, {len(old)} metrics files compared: {'identical' if not bad else f'{bad} differ'}")
    return 1 if bad else 0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--compare", type=Path, default=None, help="an earlier --out to compare with")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    write_configs(args.out)
    write_runs(args.out)
    return compare(args.out, args.compare) if args.compare else 0


if __name__ == "__main__":
    sys.exit(main())
