"""scripts/bench.py's output: the header line (machine, versions, devices) and the table of its rows."""

from __future__ import annotations

import importlib.metadata
import math
import os
import platform
from collections.abc import Sequence
from typing import Any

import jax
from bench_phases import Row


def header() -> str:
    """Machine, library versions and devices."""
    try:
        brax_version = importlib.metadata.version("brax")
    except importlib.metadata.PackageNotFoundError:
        brax_version = "not installed"
    devices = jax.devices()
    return (
        f"{platform.node()} ({os.cpu_count()} CPUs), jax {jax.__version__}, brax {brax_version}, "
        f"{len(devices)} {devices[0].platform} devices {[str(d) for d in devices]}"
    )


COLUMNS: tuple[tuple[str, str, str], ...] = (
    # (key, title, format)
    ("backend", "backend", "s"),
    ("layout", "layout", "s"),
    ("num_envs", "envs", "d"),
    ("num_devices", "dev", "d"),
    ("solver", "solver", "s"),
    ("raw_steps_per_s", "raw/s", ",.0f"),
    ("raw_jit_steps_per_s", "raw jit/s", ",.0f"),
    ("rollout_steps_per_s", "rollout/s", ",.0f"),
    ("trainer_steps_per_s", "trainer/s", ",.0f"),
    ("brax_steps_per_s", "brax/s", ",.0f"),
    ("trainer_over_raw", "tr/raw", ".2f"),
    ("trainer_over_brax", "tr/brax", ".2f"),
    ("native_over_mjx_trainer", "nat/mjx", ".2f"),
    ("raw_compile_s", "raw c.s", ".1f"),
    ("trainer_compile_s", "tr c.s", ".1f"),
    ("brax_compile_s", "brax c.s", ".1f"),
    ("cpu_over_wall", "cpu/wall", ".2f"),
    ("state_mb", "state MB", ",.0f"),
    ("total_mb", "total MB", ",.0f"),
    ("kb_per_env", "kB/env", ",.1f"),
    ("peak_rss_mb", "peak MB", ",.0f"),
)


def cell(value: Any, fmt: str) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    return format(value, fmt)


def table(rows: Sequence[Row]) -> str:
    """One line per env count; missing values as ``-``."""
    cells = [[title for _, title, _ in COLUMNS]] + [[cell(r.get(k), f) for k, _, f in COLUMNS] for r in rows]
    widths = [max(len(line[i]) for line in cells) for i in range(len(COLUMNS))]
    lines = ["  ".join(c.rjust(w) for c, w in zip(line, widths, strict=True)) for line in cells]
    return "\n".join(lines)
