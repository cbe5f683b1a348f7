"""What a run logs: ``metrics.csv`` (one row per iteration), TensorBoard events,
Weights & Biases, the in-memory history of a run without a directory, and the
progress bar."""

from __future__ import annotations

import csv
import io
import json
import math
import secrets
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from ppo_jax.config import TrainConfig
from ppo_jax.host.files import write_atomic


def start_wandb(cfg: TrainConfig, run_dir: Path) -> Any:
    """A Weights & Biases run for ``run_dir`` (continued on resume: its id is kept in
    ``run_dir/wandb_id``); files go under ``run_dir/wandb``."""
    import wandb

    id_file = run_dir / "wandb_id"
    run_id = id_file.read_text().strip() if id_file.exists() else secrets.token_hex(4)
    write_atomic(id_file, run_id)
    return wandb.init(
        project=cfg.wandb_project,
        name=run_dir.name,
        id=run_id,
        resume="allow",
        dir=str(run_dir),
        config=json.loads(cfg.to_json()),
    )


def check_wandb(cfg: TrainConfig) -> None:
    """Raises ``ValueError`` if ``cfg.wandb`` cannot log (before anything compiles)."""
    if not cfg.wandb:
        return
    if cfg.output_dir is None and not cfg.resume:
        raise ValueError("wandb=True logs beside the run directory; set output_dir (or drop --wandb)")
    try:
        import wandb  # noqa: F401
    except ImportError as err:
        raise ValueError("--wandb needs Weights & Biases: pip install 'ppo-jax[wandb]' (or drop --wandb)") from err


class MetricsLog:
    """``metrics.csv`` (one row per iteration), TensorBoard events and, with ``cfg.wandb``,
    Weights & Biases.

    ``metrics.csv`` is only ever appended to. A fresh run's file starts as its header; a
    resumed run's keeps every row up to the checkpoint it resumed from: rows past it (the
    iterations the interrupted process trained after its last save, or a row it was
    cut off in) are dropped by writing the kept rows to a new file that replaces the old
    one atomically (:func:`ppo_jax.host.files.write_atomic`), so a crash at any moment
    leaves either file whole.
    """

    def __init__(self, run_dir: Path, columns: list[str], resume_iteration: int | None, cfg: TrainConfig):
        self.path = run_dir / "metrics.csv"
        self.columns = columns
        if resume_iteration is not None and self.path.exists():
            header, rows = read_rows(self.path)
            kept = [r for r in rows if int(float(r["iteration"])) <= resume_iteration]
            if header != columns or len(kept) != len(rows) or not _ends_with_newline(self.path):
                write_atomic(self.path, _csv_text(columns, kept))
        else:
            write_atomic(self.path, _csv_text(columns, []))
        self._file = self.path.open("a", newline="")
        self._writer = csv.DictWriter(self._file, fieldnames=columns, extrasaction="ignore", lineterminator="\n")
        from tensorboardX import SummaryWriter

        self._tb = SummaryWriter(str(run_dir / "tb"))
        self._wandb = start_wandb(cfg, run_dir) if cfg.wandb else None

    def write(self, row: Mapping[str, float]) -> None:
        self._writer.writerow(
            {k: ("" if not math.isfinite(v) else repr(float(v))) if isinstance(v, float) else v for k, v in row.items()}
        )
        step = int(row["env_steps"])
        scalars = {k: v for k, v in row.items() if "/" in k and isinstance(v, float) and math.isfinite(v)}
        for k, v in scalars.items():
            self._tb.add_scalar(k, v, step)
        if self._wandb is not None:
            self._wandb.log({**scalars, "iteration": row["iteration"], "wall_s": row["wall_s"]}, step=step)

    def flush(self) -> None:
        self._file.flush()
        self._tb.flush()

    def close(self) -> None:
        self._file.close()
        self._tb.close()
        if self._wandb is not None:
            self._wandb.finish()


class MetricsError(ValueError):
    """A ``metrics.csv`` that cannot be read: the message names the file and the line."""


def _ends_with_newline(path: Path) -> bool:
    with path.open("rb") as f:
        f.seek(0, 2)
        if f.tell() == 0:
            return True
        f.seek(-1, 2)
        return f.read(1) == b"\n"


def _csv_text(columns: list[str], rows: list[dict[str, str]]) -> str:
    out = io.StringIO()
    writer = csv.DictWriter(out, fieldnames=columns, extrasaction="ignore", restval="", lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    return out.getvalue()


def read_rows(path: str | Path) -> tuple[list[str], list[dict[str, str]]]:
    """``(header, rows)`` of a ``metrics.csv``, every value checked to be a number (or empty).

    A cut last row (what a process killed while appending it leaves: too few fields, or a
    last number cut short with no line end) is skipped with a warning naming the file and
    the line; any other bad row raises :class:`MetricsError` naming them.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as err:
        raise MetricsError(f"cannot read {path}: {getattr(err, 'strerror', None) or err}") from err
    lines = text.splitlines()
    if not lines:
        raise MetricsError(f"{path} is empty (not even its header): the run wrote no metrics")
    header = next(csv.reader([lines[0]]))
    if "iteration" not in header or "env_steps" not in header:
        raise MetricsError(f"{path} line 1 is not a metrics header (no 'iteration' and 'env_steps' columns)")
    cut_off = not text.endswith("\n")
    rows = []
    for n, line in enumerate(lines[1:], start=2):
        last = n == len(lines)
        fields = next(csv.reader([line]), [])
        problem = _row_problem(header, fields)
        if problem is None and last and cut_off:
            problem = "it has no line end"
        if problem is None:
            rows.append(dict(zip(header, fields, strict=True)))
        elif last and (cut_off or len(fields) < len(header)):
            warnings.warn(
                f"{path} line {n} is cut short ({problem}): a process stopped while writing it; it is skipped",
                stacklevel=2,
            )
        else:
            raise MetricsError(
                f"{path} line {n}: {problem}; the file is damaged (repair or delete that line to read the run)"
            )
    return header, rows


def _row_problem(header: list[str], fields: list[str]) -> str | None:
    if len(fields) != len(header):
        return f"{len(fields)} fields where the header has {len(header)}"
    for name, value in zip(header, fields, strict=True):
        if value == "" and name in ("iteration", "env_steps"):
            return f"{name} is empty"
        if value == "":
            continue
        try:
            float(value)
        except ValueError:
            return f"{name}={value!r} is not a number"
    return None


def read_metrics(run_dir: str | Path) -> dict[str, np.ndarray]:
    """Reads ``metrics.csv`` into float arrays (missing values as NaN); see :func:`read_rows`
    for a damaged file."""
    header, rows = read_rows(Path(run_dir) / "metrics.csv")
    if not rows:
        return {}
    return {k: np.array([float(r[k]) if r[k] != "" else np.nan for r in rows]) for k in header}


#: The evaluation's columns of ``metrics.csv`` (NaN in rows without an evaluation).
EVAL_COLUMNS = ("eval/return", "eval/return_std", "eval/length")


def evals_from_metrics(metrics: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    keep = np.isfinite(metrics.get("eval/return", np.array([])))
    out = {"env_steps": metrics["env_steps"][keep]} if keep.any() else {"env_steps": np.array([])}
    for k in ("return", "return_std", "length"):
        out[k] = metrics[f"eval/{k}"][keep] if keep.any() else np.array([])
    return out


class History:
    """Every row logged in this process (for a run without a directory) and the run's logs."""

    def __init__(self, columns: list[str], logger: MetricsLog | None):
        self.columns, self.logger = columns, logger
        self.values: dict[str, list[float]] = {k: [] for k in columns}

    def record(self, row: Mapping[str, Any]) -> None:
        for k in self.columns:
            self.values[k].append(float(row.get(k, math.nan)))
        if self.logger is not None:
            self.logger.write(row)

    def arrays(self) -> dict[str, np.ndarray]:
        return {k: np.asarray(v) for k, v in self.values.items()}


def chunk_rows(
    metrics: Mapping[str, np.ndarray], first_iteration: int, cfg: TrainConfig, wall: float, ev: Mapping[str, float]
) -> list[dict[str, Any]]:
    """One row per iteration of a chunk; the evaluation (if any) on the last."""
    n = cfg.iterations_per_chunk
    rows = []
    for i in range(n):
        it = first_iteration + i + 1
        row: dict[str, Any] = {"iteration": it, "env_steps": it * cfg.batch_size, "wall_s": wall}
        row.update({k: float(v[i]) for k, v in metrics.items()})
        if row["episode/count"] == 0:  # no episode ended in this iteration
            row["episode/return"] = row["episode/length"] = math.nan
        row.update(ev if i == n - 1 else dict.fromkeys(EVAL_COLUMNS, math.nan))
        rows.append(row)
    return rows


def progress_bar(cfg: TrainConfig, chunks: int, desc: str) -> Any:
    """A tqdm bar over the env steps of ``chunks`` chunks (``None`` without ``cfg.progress``)."""
    if not cfg.progress:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=chunks * cfg.steps_per_chunk, unit="step", unit_scale=True, dynamic_ncols=True, desc=desc)


def progress_fields(rate: float, episode_return: float, reward_per_step: float, eval_return: float) -> dict[str, str]:
    """The progress bar's fields: speed, the last training episode's return (until one has
    ended, the mean reward per step so far) and the latest evaluation (NaN: none yet).
    A sweep shows the means over its live runs."""
    fields = {"steps/s": f"{rate:,.0f}"}
    if math.isfinite(episode_return):
        fields["return"] = f"{episode_return:.1f}"
    else:
        fields["episodes"] = "none ended yet"
        fields["reward/step"] = f"{reward_per_step:.3f}"
    if math.isfinite(eval_return):
        fields["eval"] = f"{eval_return:.1f}"
    return fields


def eval_row(returns: np.ndarray, lengths: np.ndarray) -> dict[str, float]:
    """The ``eval/`` values of one evaluation's episodes."""
    return {
        "eval/return": float(np.mean(returns)),
        "eval/return_std": float(np.std(returns)),
        "eval/length": float(np.mean(lengths)),
    }
