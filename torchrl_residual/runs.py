"""Run directories of ``train.py`` as the report reads them: :class:`Run` and :func:`load_runs`.

Any folder below a study dir holding a ``summary.json`` is a run, grouped by learner (``agent``) and
strategy (``adaptation``), and by task (``env.task``) on request.
"""

from __future__ import annotations

import csv
import json
import statistics
from collections import defaultdict
from pathlib import Path

__all__ = ["Run", "cell", "load_runs", "mean_std", "run_tasks"]


class Run:
    """One run directory: its ``summary.json``, ``metrics.csv`` rows and ``episodes.csv`` rows."""

    def __init__(self, path: Path):
        self.path = path
        self.summary = json.loads((path / "summary.json").read_text())
        metrics = path / "metrics.csv"
        if not metrics.exists():
            raise ValueError(f"report: {path} has a summary.json but no metrics.csv")
        self.metrics = _read_csv(metrics)
        episodes = path / "episodes.csv"
        self.episodes = _read_csv(episodes) if episodes.exists() else []
        self.agent, self.strategy = self.summary["agent"], self.summary["adaptation"]
        self.budget = int(self.summary["config"]["total_frames"])
        self.task = summary_task(self.summary)


def _read_csv(path: Path) -> list[dict[str, float]]:
    with open(path) as f:
        return [{k: float(v) for k, v in row.items() if v not in ("", None)} for row in csv.DictReader(f)]


def summary_task(summary: dict) -> str:
    """The task (``env.task``) of a run's ``summary.json``; runs from before the task family: the default."""
    return summary["config"].get("env", {}).get("task") or "screw"


def _task_of(path: Path) -> str:
    return summary_task(json.loads(path.read_text()))


def run_tasks(study: Path) -> list[str]:
    """The tasks (``env.task``) of the run dirs below ``study``, sorted (read from their summaries only)."""
    return sorted({_task_of(p) for p in Path(study).rglob("summary.json")})


def load_runs(
    study: Path, check_budgets: bool = True, task: str | None = None
) -> dict[str, dict[str, list[Run]]]:
    """``{learner: {strategy: [runs]}}`` of every run dir below ``study`` (of ``task`` only, when given); the
    nominal under every learner.

    Raises:
        ValueError: naming the path: no runs, a run without ``metrics.csv``, or runs with different budgets
            under one learner and strategy.
    """
    study = Path(study)
    if not study.is_dir():
        raise ValueError(f"report: {study} is not a directory")
    paths = sorted(study.rglob("summary.json"))
    runs = [Run(p.parent) for p in paths if task is None or _task_of(p) == task]
    if not runs:
        raise ValueError(f"report: no run directories (with a summary.json) below {study}")
    groups: dict[str, dict[str, list[Run]]] = defaultdict(lambda: defaultdict(list))
    for run in runs:
        groups[run.agent][run.strategy].append(run)
    for agent, strategies in groups.items():
        for strategy, members in strategies.items():
            budgets = {r.budget for r in members}
            if check_budgets and len(budgets) > 1 and strategy != "nominal":
                shown = ", ".join(f"{r.path} ({r.budget})" for r in members)
                raise ValueError(f"report: {agent} / {strategy} mixes budgets (total_frames): {shown}")
    # the nominal learns nothing: one run per seed, whichever agent ran it
    nominal_by_seed: dict[int, Run] = {}
    for strategies in groups.values():
        for run in strategies.pop("nominal", []):
            nominal_by_seed.setdefault(run.summary["seed"], run)
    nominal = [nominal_by_seed[s] for s in sorted(nominal_by_seed)]
    learners = {a: dict(s) for a, s in groups.items() if s}
    for strategies in learners.values():
        if nominal:
            strategies["nominal"] = nominal
    return learners


def mean_std(values: list[float]) -> tuple[float, float]:
    """``(mean, std)`` of ``values`` (std 0 for one value)."""
    return statistics.fmean(values), (statistics.stdev(values) if len(values) > 1 else 0.0)


def cell(value) -> str:
    return "-" if value is None else f"{value[0]:.2f} +- {value[1]:.2f}"
