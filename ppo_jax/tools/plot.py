"""Learning curves of runs (``python -m ppo_jax.plot RUN_DIR [RUN_DIR ...]``): loading, grouping seeds, drawing.

Draws one metric of one or more run directories (made by ``ppo_jax.train``) in
two panels side by side: against env steps, and against wall time. Runs that
are seeds of one setting are drawn as one curve, their mean over seeds with a
+-1 standard deviation band; the legend names what differs between settings.

The API is split so that other tools can reuse its parts:

>>> curves = load_curves(["runs/a_s0", "runs/a_s1", "runs/b_s0"], metric="eval/return")
>>> groups = group_seeds(curves)  # [Group(label="learning_rate=0.003", ...), ...]
>>> groups[0].steps.mean, groups[0].steps.std  # on the common grid groups[0].steps.x
>>> plot_groups(groups, "curves.png", title="pointmass")

or :func:`plot` for all three at once.
"""

from __future__ import annotations

import dataclasses
import json
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ppo_jax.config import TrainConfig

DEFAULT_METRIC = "eval/return"

#: ``metrics.csv`` columns that are axes or counters, not metrics to plot.
AXIS_COLUMNS = ("iteration", "env_steps", "wall_s")

#: Config fields that do not change the experiment, so runs that differ only in them are
#: seeds of one setting: the seed itself; where and how the run is written and shown
#: (``run_name``, ``output_dir``, ``resume``, ``progress``, ``checkpoint_every``); how
#: often and on how many episodes it is measured (``eval_every``, ``num_eval_envs``); when
#: the host syncs (``iterations_per_chunk``); and how the batch is split over devices and
#: processes (``num_devices``, the launch settings: gradients, advantage and observation
#: statistics are averaged over all of them, so the update is the same). ``total_timesteps`` is ignored too unless
#: ``anneal_lr`` is on (then it sets the learning-rate schedule): a longer run of one
#: setting is the same experiment, and seeds are compared over the steps all of them cover.
IGNORED_FIELDS = (
    "seed",
    "run_name",
    "output_dir",
    "resume",
    "progress",
    "checkpoint_every",
    "checkpoint_minutes",
    "eval_every",
    "num_eval_envs",
    "iterations_per_chunk",
    "num_devices",
    "coordinator_address",
    "num_processes",
    "process_id",
    "distributed_timeout",
    "wandb",
    "wandb_project",
)

FIGSIZE = (12.0, 4.5)  # inches; at DPI, a 1200 x 450 pixel image
DPI = 100


# --------------------------------------------------------------------------- one run


@dataclasses.dataclass(frozen=True)
class Curve:
    """One metric of one run: the rows of ``metrics.csv`` where it is finite.

    ``wall_s`` is training time in seconds since the run's first chunk (compilation and
    the first evaluation excluded), summed over the processes of a resumed run.
    """

    run_dir: Path
    config: TrainConfig
    metric: str
    env_steps: np.ndarray
    wall_s: np.ndarray
    values: np.ndarray

    @property
    def name(self) -> str:
        return self.run_dir.resolve().name  # `plot .` names the run, not '.'


def _cumulative_wall(wall: np.ndarray) -> np.ndarray:
    """``wall_s`` restarts from zero in each resumed process; adds each segment to the end of the last."""
    out = np.asarray(wall, np.float64).copy()
    for i in np.flatnonzero(np.diff(out) < 0) + 1:
        out[i:] = wall[i:] + out[i - 1]
    return out


def _load_config(run_dir: Path) -> TrainConfig:
    path = run_dir / "config.json"
    if not path.is_file():
        raise FileNotFoundError(f"{run_dir} is not a run directory (config.json is missing)")
    return TrainConfig.load(path)  # errors name the file; a task named by its path is not imported


def available_metrics(columns: Sequence[str]) -> list[str]:
    """The plottable columns of a ``metrics.csv`` (everything but the axes)."""
    return [c for c in columns if c not in AXIS_COLUMNS]


def load_curve(run_dir: str | Path, metric: str = DEFAULT_METRIC) -> Curve:
    """Reads ``metric`` of one run directory.

    Raises ``FileNotFoundError`` without ``config.json`` or ``metrics.csv``, and
    ``ValueError`` for an empty log, a metric it lacks (naming those it has), or a
    metric that is never finite there.
    """
    from ppo_jax.host.logs import read_metrics

    run_dir = Path(run_dir)
    config = _load_config(run_dir)
    if not (run_dir / "metrics.csv").is_file():
        raise FileNotFoundError(f"{run_dir} has no metrics.csv (the run logged nothing yet)")
    columns = read_metrics(run_dir)
    if not columns:
        raise ValueError(f"{run_dir}/metrics.csv has no rows")
    if metric not in columns:
        raise ValueError(
            f"metric {metric!r} is not in {run_dir}/metrics.csv; available: {', '.join(available_metrics(list(columns)))}"
        )
    keep = np.isfinite(columns[metric])
    if not keep.any():
        raise ValueError(f"{run_dir}: {metric} has no finite value (no row logged it)")
    wall = _cumulative_wall(columns["wall_s"])
    return Curve(run_dir, config, metric, columns["env_steps"][keep], wall[keep], columns[metric][keep])


def load_curves(run_dirs: Sequence[str | Path], metric: str = DEFAULT_METRIC) -> list[Curve]:
    """:func:`load_curve` of each run directory, in order; refuses none or the same one twice."""
    if not run_dirs:
        raise ValueError("no run directories given")
    seen: dict[Path, str | Path] = {}
    for d in run_dirs:
        resolved = Path(d).resolve()
        if resolved in seen:
            raise ValueError(f"run directory {d} is given twice (also as {seen[resolved]})")
        seen[resolved] = d
    return [load_curve(d, metric) for d in run_dirs]


# --------------------------------------------------------------------------- seeds of one setting


def experiment_settings(config: TrainConfig) -> dict[str, Any]:
    """The fields of ``config`` that define the experiment (all but :data:`IGNORED_FIELDS`)."""
    settings = dataclasses.asdict(config)
    for name in IGNORED_FIELDS:
        settings.pop(name)
    if not config.anneal_lr:
        settings.pop("total_timesteps")
    return settings


def _settings_key(settings: dict[str, Any]) -> str:
    return json.dumps(settings, sort_keys=True)


@dataclasses.dataclass(frozen=True)
class Band:
    """Seeds' values on a common grid ``x``: ``per_seed[seed, point]``, their mean and std (ddof 0)."""

    x: np.ndarray
    per_seed: np.ndarray

    @property
    def mean(self) -> np.ndarray:
        return self.per_seed.mean(axis=0)

    @property
    def std(self) -> np.ndarray:
        return self.per_seed.std(axis=0)


def _merge_ties(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sorted unique ``x`` and the mean ``y`` at each (every row of a chunk has the chunk's wall time)."""
    ux, inverse = np.unique(x, return_inverse=True)
    return ux, np.bincount(inverse, weights=y) / np.bincount(inverse)


def common_band(xs: Sequence[np.ndarray], ys: Sequence[np.ndarray]) -> Band:
    """Interpolates each seed's ``y(x)`` onto one grid: every seed's ``x`` inside the range all cover.

    Where the ranges do not overlap, the band is empty (``x.size == 0``).
    """
    pairs = [_merge_ties(np.asarray(x, np.float64), np.asarray(y, np.float64)) for x, y in zip(xs, ys, strict=True)]
    lo, hi = max(x[0] for x, _ in pairs), min(x[-1] for x, _ in pairs)
    if lo > hi:
        return Band(np.zeros(0), np.zeros((len(pairs), 0)))
    grid = np.unique(np.concatenate([x[(x >= lo) & (x <= hi)] for x, _ in pairs]))
    return Band(grid, np.stack([np.interp(grid, x, y) for x, y in pairs]))


@dataclasses.dataclass(frozen=True)
class Group:
    """Runs that are seeds of one setting, and their bands against env steps and wall time."""

    label: str
    settings: dict[str, Any]
    curves: tuple[Curve, ...]
    steps: Band
    wall: Band

    @property
    def config(self) -> TrainConfig:
        """The first run's config (the others differ only in :data:`IGNORED_FIELDS`)."""
        return self.curves[0].config

    @property
    def metric(self) -> str:
        return self.curves[0].metric

    @property
    def seeds(self) -> tuple[int, ...]:
        return tuple(c.config.seed for c in self.curves)


def _format_value(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:g}"
    if isinstance(value, (tuple, list)):
        return "x".join(map(str, value)) if value else "()"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k}: {_format_value(v)}" for k, v in sorted(value.items())) + "}"
    return str(value)


def _compared(settings: dict[str, Any], config: TrainConfig) -> dict[str, str]:
    """``settings`` as labels compare them: a value equal to the preset of the group's
    algorithm and task (:func:`ppo_jax.presets.preset`) reads ``"preset"``, so that settings
    that change with ``algo`` or ``env`` (learning rate, batch sizes, ...) are not listed."""
    from ppo_jax.presets import preset

    base = experiment_settings(preset(config.env, config.algo))
    return {
        n: "preset" if n not in ("algo", "env") and n in base and v == base[n] else repr(v) for n, v in settings.items()
    }


def _layout(settings: dict[str, Any], config: TrainConfig) -> str | None:
    """The preset layout (:data:`ppo_jax.presets.LAYOUTS`) whose settings ``settings`` are,
    the physics backend aside, or ``None``."""
    from ppo_jax.presets import LAYOUTS, preset

    for layout in LAYOUTS:
        try:
            base = experiment_settings(preset(config.env, config.algo, layout))
        except ValueError:  # no preset in that layout
            continue
        if all(base.get(n) == v for n, v in settings.items() if n != "backend"):
            return layout
    return None


def _labels(settings: Sequence[dict[str, Any]], curves: Sequence[Sequence[Curve]]) -> list[str]:
    """Each group's settings that differ between groups (see :func:`_compared`), in the
    config's field order, or, where every group is a different layout of one task's preset,
    that layout and its env count (``"parallel preset, 2048 envs"``); with one group, its
    run's name (``"ppo on pointmass"`` for seeds)."""
    if len(settings) == 1:
        only = curves[0]
        return [only[0].name if len(only) == 1 else f"{only[0].config.algo} on {only[0].config.env}"]
    layouts = [_layout(s, g[0].config) for s, g in zip(settings, curves, strict=True)]
    if None not in layouts and len(set(layouts)) == len(layouts):
        return [f"{layout} preset, {s['num_envs']} envs" for layout, s in zip(layouts, settings, strict=True)]
    compared = [_compared(s, g[0].config) for s, g in zip(settings, curves, strict=True)]
    names = [f.name for f in dataclasses.fields(TrainConfig)]
    # a setting a group does not have (total_timesteps, where it sets no schedule) reads as its preset
    differing = [n for n in names if len({c.get(n, "preset") for c in compared}) > 1]
    return [", ".join(f"{n}={_format_value(s[n])}" for n in differing if n in s) for s in settings]


def _check_overlap(curves: Sequence[Curve], steps: Band, wall: Band) -> None:
    empty = [axis for axis, band in (("env steps", steps), ("wall time", wall)) if band.x.size == 0]
    if not empty:
        return
    what = f"the seeds {', '.join(c.name for c in curves)} cover no common range of {' or '.join(empty)}"
    if len(empty) == 2:
        raise ValueError(f"{what}; plot them separately")
    warnings.warn(f"{what}; that panel leaves them out", stacklevel=3)


def group_seeds(curves: Sequence[Curve]) -> list[Group]:
    """Groups the curves whose :func:`experiment_settings` are equal (in order of first
    appearance; within a group, by seed) and computes their bands.

    A group's label names the settings that differ between groups (``algo=trpo``,
    ``learning_rate=0.01``), not counting those at their preset for the group's algorithm
    and task; groups of different tasks are allowed, and their labels name the task (``env=...``).
    Seeds whose ranges on one axis do not overlap (e.g. a short run on a fast machine
    against the first episodes of a slow one) leave that axis's band empty, with a
    warning; on both axes, ``ValueError``.
    """
    by_key: dict[str, list[Curve]] = {}
    for curve in curves:
        by_key.setdefault(_settings_key(experiment_settings(curve.config)), []).append(curve)
    members = [sorted(g, key=lambda c: c.config.seed) for g in by_key.values()]
    settings = [experiment_settings(g[0].config) for g in members]
    groups = []
    for label, s, g in zip(_labels(settings, members), settings, members, strict=True):
        steps = common_band([c.env_steps for c in g], [c.values for c in g])
        wall = common_band([c.wall_s for c in g], [c.values for c in g])
        _check_overlap(g, steps, wall)
        groups.append(Group(label, s, tuple(g), steps, wall))
    return groups


# --------------------------------------------------------------------------- the figure


def default_title(groups: Sequence[Group]) -> str:
    """``"eval/return on pointmass"`` (every task named, in order)."""
    tasks = list(dict.fromkeys(g.config.env for g in groups))
    return f"{groups[0].metric} on {', '.join(tasks)}"


def _legend_label(group: Group) -> str:
    n = len(group.curves)
    return group.label if n == 1 else f"{group.label} ({n} seeds)"


def _draw(ax: Any, band: Band, color: str, label: str) -> None:
    if band.x.size == 0:
        return
    ax.plot(band.x, band.mean, color=color, label=label, linewidth=1.5)
    if band.per_seed.shape[0] > 1:
        ax.fill_between(band.x, band.mean - band.std, band.mean + band.std, color=color, alpha=0.25, linewidth=0)


def plot_groups(groups: Sequence[Group], output: str | Path, *, title: str | None = None) -> Path:
    """Draws the groups (mean line, +-1 std band) against env steps and wall time into
    ``output`` (its suffix picks the format: png, pdf, svg, ...); returns the path."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    if not groups:
        raise ValueError("no curves to draw")
    output = Path(output)
    fig = Figure(figsize=FIGSIZE, dpi=DPI, layout="constrained")
    canvas = FigureCanvasAgg(fig)
    formats = canvas.get_supported_filetypes()
    if output.suffix.lstrip(".").lower() not in formats:
        raise ValueError(f"--output {output}: unknown image format; end the name with one of .{', .'.join(formats)}")
    by_steps, by_wall = fig.subplots(1, 2, sharey=True)
    colors = [f"C{i % 10}" for i in range(len(groups))]
    for group, color in zip(groups, colors, strict=True):
        _draw(by_steps, group.steps, color, _legend_label(group))
        _draw(by_wall, group.wall, color, _legend_label(group))
    by_steps.set_xlabel("env steps")
    by_wall.set_xlabel("wall time (s)")
    by_steps.set_ylabel(groups[0].metric)
    for ax in (by_steps, by_wall):
        ax.grid(alpha=0.3)
    by_steps.legend(fontsize="small")
    fig.suptitle(title if title is not None else default_title(groups))
    output.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(output)
    return output


def plot(
    run_dirs: Sequence[str | Path] | str | Path,
    output: str | Path | None = None,
    metric: str = DEFAULT_METRIC,
    title: str | None = None,
) -> Path:
    """Loads, groups and draws runs; returns the image's path.

    ``output`` defaults to ``RUN_DIR/curves.png`` for a single run and is required for several.
    """
    run_dirs = [run_dirs] if isinstance(run_dirs, (str, Path)) else list(run_dirs)
    if not run_dirs:
        raise ValueError("no run directories given; pass one or more RUN_DIR")
    if output is None:
        if len(run_dirs) != 1:
            raise ValueError(f"{len(run_dirs)} run directories: pass --output FILE.png (the default is for one run)")
        output = Path(run_dirs[0]) / "curves.png"
    return plot_groups(group_seeds(load_curves(run_dirs, metric)), output, title=title)


__all__ = [
    "AXIS_COLUMNS",
    "DEFAULT_METRIC",
    "DPI",
    "FIGSIZE",
    "IGNORED_FIELDS",
    "Band",
    "Curve",
    "Group",
    "available_metrics",
    "common_band",
    "default_title",
    "experiment_settings",
    "group_seeds",
    "load_curve",
    "load_curves",
    "plot",
    "plot_groups",
]
