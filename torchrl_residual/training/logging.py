"""Logging of a training run: TorchRL loggers plus the files every run writes in its directory.

* :func:`make_logger`: TorchRL's ``get_logger`` for ``wandb`` (offline by default: no account or network
  needed; ``logger.mode=online`` syncs), ``csv`` (light, TorchRL's ``CSVLogger``) or ``none``.
* :class:`MetricsHistory`: one row per evaluation/log point, written to ``metrics.csv``.
* :func:`write_summary`: ``summary.json`` (final eval metrics, frames, wall-clock seconds, resolved config).
* :func:`plot_learning_curves`: ``learning_curves.png``, eval success rate, steps to success and return vs
  frames (the three panels of the paper's Fig. 5).
* :func:`write_video`: an MP4 from ``uint8 [T, H, W, 3]`` frames with ``imageio`` + ``imageio-ffmpeg``.
* :class:`RunMedia`: the logger TorchRL's ``VideoRecorder`` writes the final-policy clip to, and the figures:
  files in the run dir, and media in the W&B run.
"""

from __future__ import annotations

import csv
import json
import logging as _pylogging
import math
import os
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .config import TrainConfig, to_dict

__all__ = [
    "make_logger",
    "MetricsHistory",
    "write_summary",
    "plot_learning_curves",
    "write_video",
    "plot_promp",
    "RunMedia",
    "EpisodeTracker",
]

log = _pylogging.getLogger("torchrl_residual.training")


def make_logger(cfg: TrainConfig, run_dir: str | os.PathLike, exp_name: str, run_id: str | None = None):
    """The configured TorchRL logger, or ``None`` for ``logger.backend=none``.

    W&B writes its run under ``<run_dir>/wandb``; ``mode`` ``offline`` sets ``WANDB_MODE=offline`` (no
    login), ``online`` syncs, ``disabled`` turns W&B into a no-op; ``run_id`` (from a checkpoint) continues
    that W&B run. CSV writes ``<run_dir>/logs/<exp_name>``.
    """
    from torchrl.record.loggers import get_logger

    backend = cfg.logger.backend
    run_dir = str(run_dir)
    if backend == "none":
        return None
    if backend == "csv":
        return get_logger("csv", logger_name=os.path.join(run_dir, "logs"), experiment_name=exp_name)
    mode = cfg.logger.mode
    os.environ["WANDB_MODE"] = mode
    # wandb's own import of a deprecated OpenTelemetry module: not this run's business
    warnings.filterwarnings("ignore", message=r"The opentelemetry\._logs module", category=DeprecationWarning)
    os.environ.setdefault("WANDB_SILENT", "true")
    return get_logger(
        "wandb",
        logger_name=run_dir,
        experiment_name=exp_name,
        wandb_kwargs={
            "mode": mode,
            "project": cfg.logger.project,
            "group": cfg.adaptation.name,
            "config": to_dict(cfg),
            "log_env_packages": False,
            **({"id": run_id, "resume": "allow"} if run_id else {}),
        },
    )


class MetricsHistory:
    """Rows of metrics (one per evaluation/log point), appended to ``metrics.csv`` as they come.

    The CSV header is the union of the keys seen so far; when a new key appears the file is rewritten.
    """

    def __init__(self, path: str | os.PathLike, rows: Sequence[Mapping[str, Any]] = ()):
        self.path = Path(path)
        self.rows: list[dict[str, Any]] = [dict(r) for r in rows]
        self._columns: list[str] = []
        for r in self.rows:
            self._add_columns(r)
        if self.rows:
            self._rewrite()

    def _add_columns(self, row: Mapping[str, Any]) -> bool:
        new = [k for k in row if k not in self._columns]
        self._columns.extend(new)
        return bool(new)

    def _rewrite(self) -> None:
        tmp = self.path.with_suffix(".csv.tmp")
        with open(tmp, "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=self._columns)
            writer.writeheader()
            writer.writerows(self.rows)
        os.replace(tmp, self.path)

    def append(self, row: Mapping[str, Any]) -> None:
        row = {k: (v.item() if isinstance(v, (np.floating, np.integer)) else v) for k, v in row.items()}
        self.rows.append(row)
        if self._add_columns(row) or not self.path.exists():
            self._rewrite()
        else:
            with open(self.path, "a", newline="") as f:
                csv.DictWriter(f, fieldnames=self._columns).writerow(row)

    def series(self, key: str) -> tuple[list[float], list[float]]:
        """``(frames, values)`` of the rows that have ``key``."""
        pts = [(r["frames"], r[key]) for r in self.rows if key in r and r[key] not in (None, "")]
        return [p[0] for p in pts], [p[1] for p in pts]


def _jsonable(x: Any) -> Any:
    if isinstance(x, Mapping):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.floating, np.integer)):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if hasattr(x, "tolist"):
        return x.tolist()
    return x


def write_summary(path: str | os.PathLike, summary: Mapping[str, Any]) -> Path:
    """``summary.json`` (atomic write)."""
    path = Path(path)
    tmp = path.with_suffix(".json.tmp")
    with open(tmp, "w") as f:
        json.dump(_jsonable(summary), f, indent=2, sort_keys=False)
    os.replace(tmp, path)
    return path


def plot_learning_curves(
    history: MetricsHistory,
    path: str | os.PathLike,
    title: str = "",
    nominal: Mapping[str, float] | None = None,
) -> Path:
    """Eval success rate, steps to success and return vs frames (paper Fig. 5), one PNG.

    ``nominal`` (the nominal controller's eval metrics) is drawn as a red dashed line, as in the paper.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [
        ("eval/return", "average return"),
        ("eval/steps_to_success", "steps to success"),
        ("eval/success_rate", "success rate"),
    ]
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    for ax, (key, label) in zip(axes, panels):
        x, y = history.series(key)
        ax.plot(x, y, "o-", color="tab:orange", ms=3, label="residual (deterministic eval)")
        if nominal is not None and key in nominal:
            ax.axhline(nominal[key], color="tab:red", ls="--", label="nominal")
        ax.set_xlabel("frames (policy steps)")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[2].set_ylim(-0.05, 1.05)
    axes[0].legend(fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def write_video(frames: Sequence[np.ndarray] | np.ndarray, path: str | os.PathLike, fps: int = 10) -> Path:
    """MP4 (H.264 via imageio-ffmpeg) from ``uint8 [T, H, W, 3]`` frames; ``fps`` 10 = the policy rate."""
    import imageio.v2 as imageio

    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8 or len(frames) == 0:
        raise ValueError(
            f"video frames: expected uint8 [T, H, W, 3] with T >= 1, got {frames.dtype} {frames.shape}"
        )
    path = Path(path)
    with imageio.get_writer(path, fps=fps, codec="libx264", macro_block_size=1) as writer:
        for frame in frames:
            writer.append_data(frame)
    return path


def plot_promp(nominal, start, cond_std: float, path: str | os.PathLike) -> Path | None:
    """The ProMP figure (paper Fig. 3: demonstrations, ProMP and the ProMP conditioned on ``start``).

    Drawn by ``torchrl_residual.promp.plot.plot_promp``; ``start`` is the interest object's start position
    ``[3]`` (the first eval start), conditioned with standard deviation ``cond_std`` (m). Returns ``None``
    (and logs why) when the drawing module is not available.
    """
    try:
        from torchrl_residual.promp.plot import plot_promp as draw
    except ImportError as err:
        log.warning("ProMP figure skipped: torchrl_residual.promp.plot is not available (%s)", err)
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    start = torch.as_tensor(start, dtype=nominal.promp.dtype).reshape(-1)
    conditioned = nominal.promp.condition(0.0, start, cond_std**2)
    fig = draw(nominal.positions, nominal.promp, conditioned, start)
    path = Path(path)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


class RunMedia:
    """A run's videos and figures: kept as files in the run dir, and sent to the logger's run where it holds
    media (W&B: ``wandb.Video`` / ``wandb.Image`` of the files), whatever the backend (``csv``, ``none``).

    It is the logger TorchRL's :class:`~torchrl.record.VideoRecorder` writes to: ``log_video`` takes the
    recorder's ``uint8 [1, T, C, H, W]`` clip.

    Args:
        run_dir: where the files go.
        logger: the run's TorchRL logger (:func:`make_logger`), or ``None``.
        fps: the video's frame rate (10: the policy rate).
    """

    def __init__(self, run_dir: str | os.PathLike, logger=None, fps: int = 10):
        self.run_dir, self.logger, self.fps = Path(run_dir), logger, fps

    def _wandb(self):
        from torchrl.record.loggers import WandbLogger  # does not import wandb itself

        return self.logger.experiment if isinstance(self.logger, WandbLogger) else None

    def log_video(self, name: str, video, step: int | None = None, **kwargs) -> Path:
        """Write ``video`` ``[1, T, C, H, W]`` to ``<run_dir>/<name>.mp4`` and log that file."""
        frames = np.asarray(video[0].permute(0, 2, 3, 1))  # [T, H, W, C]
        path = write_video(frames, self.run_dir / f"{name}.mp4", fps=kwargs.get("fps", self.fps))
        run = self._wandb()
        if run is not None:
            import wandb

            run.log({name: wandb.Video(str(path), format="mp4")}, step=step)
        return path

    def log_image(self, name: str, path: str | os.PathLike | None, step: int | None = None) -> None:
        """Log the figure file ``path`` (already written) as an image."""
        run = self._wandb()
        if run is not None and path is not None and Path(path).exists():
            import wandb

            run.log({name: wandb.Image(str(path))}, step=step)


class EpisodeTracker:
    """One row per finished training episode (the paper's own metric: the exploring policy's episodes):
    its index, the frames so far, return, steps until it ended, success, the gate's mean beta, and whether a
    physics blow-up ended it (``unstable``, 0 for envs without the flag)."""

    def __init__(self, log: MetricsHistory):
        self.log, self.beta_sum, self.steps = log, 0.0, 0  # the open episode's beta sum and length

    def add(self, data, frames_before: int) -> list[dict]:
        done = data["next", "done"].reshape(-1)  # [T]
        beta = data["beta"].reshape(-1).float()  # [T]
        unstable = data.get(("next", "unstable"), torch.zeros_like(done)).reshape(-1)  # [T]
        rows, start = [], 0
        for end in done.nonzero().reshape(-1).tolist():
            self.beta_sum += float(beta[start : end + 1].sum())
            self.steps += end + 1 - start
            row = {
                "episode": len(self.log.rows),
                "frames": frames_before + end + 1,
                "return": float(data["next", "episode_reward"][end]),
                "steps": self.steps,
                "success": float(data["next", "terminated"][end]),
                "beta_mean": self.beta_sum / self.steps,
                "unstable": float(unstable[end]),
            }
            if row["unstable"]:
                log.warning(
                    "episode %d ended in a physics blow-up at frame %d; training goes on",
                    row["episode"],
                    row["frames"],
                )
            self.log.append(row)
            rows.append(row)
            self.beta_sum, self.steps, start = 0.0, 0, end + 1
        self.beta_sum += float(beta[start:].sum())
        self.steps += done.numel() - start
        return rows

    def success_rate(self, last: int) -> float | None:
        recent = self.log.rows[-last:]
        return sum(r["success"] for r in recent) / len(recent) if recent else None
