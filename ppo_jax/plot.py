"""Learning curves: ``python -m ppo_jax.plot RUN_DIR [RUN_DIR ...] [--output FILE.png] [--metric eval/return] [--title T]``.

Draws one metric of one or more run directories (made by ``ppo_jax.train``) in
two panels side by side: against env steps, and against wall time. Runs that
are seeds of one setting are drawn as one curve, their mean over seeds with a
+-1 standard deviation band; the legend names what differs between settings.

The drawing itself is :mod:`ppo_jax.tools.plot`; this module is its command line,
and the API function ``ppo_jax.plot(run_dirs, output=None, metric=..., title=None) -> Path``,
with the parts other tools reuse:

>>> curves = load_curves(["runs/a_s0", "runs/a_s1", "runs/b_s0"], metric="eval/return")
>>> groups = group_seeds(curves)  # [Group(label="learning_rate=0.003", ...), ...]
>>> groups[0].steps.mean, groups[0].steps.std  # on the common grid groups[0].steps.x
>>> plot_groups(groups, "curves.png", title="pointmass")
"""

from __future__ import annotations

import dataclasses
import sys
import warnings
from collections.abc import Sequence
from typing import Annotated

import tyro

import ppo_jax  # noqa: F401  (sets the XLA:CPU thread default before jax starts)
from ppo_jax.cli import make_callable, parse_command
from ppo_jax.tools.plot import (
    AXIS_COLUMNS,
    DEFAULT_METRIC,
    DPI,
    FIGSIZE,
    IGNORED_FIELDS,
    Band,
    Curve,
    Group,
    available_metrics,
    common_band,
    default_title,
    experiment_settings,
    group_seeds,
    load_curve,
    load_curves,
    plot,
    plot_groups,
)

__all__ = [
    "AXIS_COLUMNS",
    "DEFAULT_METRIC",
    "DPI",
    "FIGSIZE",
    "IGNORED_FIELDS",
    "Band",
    "Curve",
    "Group",
    "PlotArgs",
    "available_metrics",
    "common_band",
    "default_title",
    "experiment_settings",
    "group_seeds",
    "load_curve",
    "load_curves",
    "main",
    "plot",
    "plot_groups",
]


# --------------------------------------------------------------------------- command line


@dataclasses.dataclass(frozen=True)
class PlotArgs:
    """Draw learning curves of runs; seeds of one setting become a mean +- std band."""

    run_dirs: Annotated[
        tuple[str, ...], tyro.conf.arg(metavar="RUN_DIR [RUN_DIR ...]", help_behavior_hint="(required)")
    ]
    """Run directories made by ppo_jax.train."""
    output: str | None = None
    """Image to write (.png, .pdf, .svg); default RUN_DIR/curves.png, required for several runs."""
    metric: str = DEFAULT_METRIC
    """metrics.csv column: eval/return (the deterministic policy's evaluations), episode/return
    (training episodes), train/... ."""
    title: str | None = None
    """Figure title; default: the metric and the tasks."""


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_command(PlotArgs, argv)
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            path = plot(args.run_dirs, args.output, args.metric, args.title)
    except (ValueError, FileNotFoundError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    for w in caught:
        print(f"warning: {w.message}", file=sys.stderr)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
else:
    make_callable(__name__, plot)
