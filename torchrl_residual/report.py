"""The study's report: the paper's Fig. 7 from run directories, the eval curves and the tables.

    python -m torchrl_residual.report runs/study --out docs/results

It reads only run directories (any folder below the study dir holding a ``summary.json``, so hand-made
runs count too), grouped by learner (``agent``) and strategy (``adaptation``). It writes, per learner:

* ``fig7_<learner>.png``: the paper's three panels over training episodes (the exploring policy's own
  episodes, ``episodes.csv``): average reward per episode, steps until the episode succeeds, success rate;
  the mean over seeds with a band of one standard deviation, one colour per strategy, the nominal as a red
  dashed line (its deterministic evaluation: it has no training episodes);
* ``eval_<learner>.png``: the deterministic evaluation over frames (``metrics.csv``), in the same layout;
* ``fig7_best.png``: the best strategy of each learner (by final eval success) overlaid;
* ``strip_<learner>.png``: five frames of the first eval start under the nominal and under the learner's
  best strategy (the paper's Figs. 4 and 5), from the ``final_policy.mp4`` of their first seeds;
* ``promp.png`` (the paper's Fig. 3, of the first run that drew one) and ``cover.png`` (the scene beside each
  learner's eval success over frames under the variance gate);
* with ``--ablation KEY`` (a study made with ``--sweep KEY=...``): ``ablation_<KEY>.png`` and ``.md``, the
  final eval and the last 20 training episodes' success against ``KEY``'s value, and the gate's opening step;
* ``results.md``: one table per learner, mean +- std over seeds of the final and best eval success, the
  training-episode success over the last 20 episodes, the success on new starts, steps to success, return
  and seconds per run; then one row per run (:func:`seed_rows`). Episode curves are smoothed per seed with
  a running mean over ``--window`` episodes (10) before averaging.
"""

from __future__ import annotations

import argparse
import csv
import json
import shutil
import statistics
from collections import defaultdict
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from torchrl_residual.argtypes import at_least  # noqa: E402

__all__ = ["Run", "load_runs", "table_rows", "seed_rows", "write_report", "main"]

PANELS = (("return", "average reward per episode"), ("steps", "steps until success"),
          ("success", "success rate"))  # fmt: skip
#: The nominal's evaluation metric drawn in each training-episode panel.
NOMINAL_KEYS = {"return": "eval/return", "steps": "eval/steps_to_success", "success": "eval/success_rate"}
EVAL_PANELS = (("eval/return", "eval return"), ("eval/steps_to_success", "eval steps to success"),
               ("eval/success_rate", "eval success rate"))  # fmt: skip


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


def _read_csv(path: Path) -> list[dict[str, float]]:
    with open(path) as f:
        return [{k: float(v) for k, v in row.items() if v not in ("", None)} for row in csv.DictReader(f)]


def load_runs(study: Path, check_budgets: bool = True) -> dict[str, dict[str, list[Run]]]:
    """``{learner: {strategy: [runs]}}`` of every run dir below ``study``; the nominal under every learner.

    Raises:
        ValueError: naming the path: no runs, a run without ``metrics.csv``, or runs with different budgets
            under one learner and strategy.
    """
    study = Path(study)
    if not study.is_dir():
        raise ValueError(f"report: {study} is not a directory")
    runs = [Run(p.parent) for p in sorted(study.rglob("summary.json"))]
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


def _mean_std(values: list[float]) -> tuple[float, float]:
    return statistics.fmean(values), (statistics.stdev(values) if len(values) > 1 else 0.0)


def table_rows(strategies: dict[str, list[Run]]) -> list[dict]:
    """Per strategy: ``(mean, std)`` over seeds of the final and best eval success, the training success
    over the last 20 episodes, the eval steps to success and return, and seconds per run."""
    rows = []
    for strategy, runs in sorted(strategies.items()):
        s = [r.summary for r in runs]
        last20 = [r.summary.get("train/success_last20") for r in runs]
        new = [r.summary.get("new/success_rate") for r in runs]
        rows.append({
            "strategy": strategy,
            "seeds": len(runs),
            "final": _mean_std([x["eval/success_rate"] for x in s]),
            "best": _mean_std([x["best/success_rate"] for x in s]),
            "train_last20": None if None in last20 else _mean_std(last20),
            "new": None if None in new else _mean_std(new),
            "steps": _mean_std([x["eval/steps_to_success"] for x in s]),
            "return": _mean_std([x["eval/return"] for x in s]),
            "seconds": _mean_std([x["wall_clock_s"] for x in s]),
        })  # fmt: skip
    return rows


def seed_rows(runs: list[Run]) -> list[dict]:
    """One row per run, by seed: ``final`` and ``best`` eval success, ``train_success_last20`` and
    ``train_return_last20`` (means over the last 20 training episodes), ``first_success`` (the index of the
    first successful training episode, ``None`` if none), ``episode0_success``, ``success_first10`` and
    ``gate_open_step`` (the final evaluation's median); the training keys are ``None`` without episodes."""
    rows = []
    for run in sorted(runs, key=lambda r: r.summary["seed"]):
        success = [e["success"] for e in run.episodes]  # [episodes]
        rewards = [e["return"] for e in run.episodes]
        trained = bool(success)
        rows.append({
            "seed": run.summary["seed"],
            "final": run.summary["eval/success_rate"],
            "best": run.summary["best/success_rate"],
            "train_success_last20": statistics.fmean(success[-20:]) if trained else None,
            "train_return_last20": statistics.fmean(rewards[-20:]) if trained else None,
            "first_success": next((i for i, s in enumerate(success) if s > 0.5), None),
            "episode0_success": success[0] if trained else None,
            "success_first10": statistics.fmean(success[:10]) if trained else None,
            "gate_open_step": run.summary.get("eval/gate_open_step"),
            "new": run.summary.get("new/success_rate"), "new_std": run.summary.get("new/success_std"),
        })  # fmt: skip
    return rows


def _value(value, fmt: str = "{:.2f}") -> str:
    return "-" if value is None else fmt.format(value)


def _seed_lines(agent: str, strategies: dict[str, list[Run]]) -> list[str]:
    lines = [f"Per run ({agent}):", "",
             "| strategy | seed | final eval | best | training success, last 20 | training return, last 20 | "
             "first successful episode | episode 0 succeeds | success, first 10 | gate opens at step | "
             "new starts (+- binomial std) |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for strategy, runs in sorted(strategies.items()):
        for r in seed_rows(runs):
            cells = [strategy, r["seed"], _value(r["final"], "{:.1f}"), _value(r["best"], "{:.1f}"),
                     _value(r["train_success_last20"]), _value(r["train_return_last20"], "{:.1f}"),
                     _value(r["first_success"], "{}"), _value(r["episode0_success"], "{:.0f}"),
                     _value(r["success_first10"], "{:.1f}"), _value(r["gate_open_step"], "{:g}"),
                     "-" if r["new"] is None else f"{r['new']:.3f} +- {r['new_std']:.3f}"]  # fmt: skip
            lines.append("| " + " | ".join(str(c) for c in cells) + " |")
    return [*lines, ""]


def _smooth(values: list[float], window: int) -> np.ndarray:
    x = np.asarray(values, dtype=float)
    return np.array([x[max(0, i - window + 1) : i + 1].mean() for i in range(len(x))])


def _band(ax, curves: list[np.ndarray], x0: float, dx: float, label: str, color, rate: bool = False) -> None:
    n = min(len(c) for c in curves)
    stack = np.stack([c[:n] for c in curves])  # [seeds, n]
    x = x0 + dx * np.arange(n)
    mean, std = stack.mean(0), stack.std(0)
    ax.plot(x, mean, color=color, label=label)
    low, high = (np.clip(mean - std, 0, 1), np.clip(mean + std, 0, 1)) if rate else (mean - std, mean + std)
    ax.fill_between(x, low, high, color=color, alpha=0.2)  # a rate's band stays within [0, 1]


def _eval_band(ax, runs: list[Run], key: str, label: str, color) -> None:
    """``key`` of each run's evaluations (``metrics.csv``) over frames, as a band over the runs."""
    step = runs[0].metrics[1]["frames"] if len(runs[0].metrics) > 1 else 1.0
    curves = [np.array([row[key] for row in r.metrics]) for r in runs]
    _band(ax, curves, 0.0, step, label, color, rate=key == "eval/success_rate")


def _figure(strategies: dict[str, list[Run]], path: Path, title: str, window: int, evaluation: bool) -> Path:
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    panels = EVAL_PANELS if evaluation else PANELS
    colors = plt.get_cmap("tab10")
    for i, (strategy, runs) in enumerate(sorted(strategies.items())):
        for ax, (key, name) in zip(axes, panels):
            if strategy == "nominal":  # the paper's red dashed line: the nominal's own evaluation
                level = statistics.fmean(r.summary[key if evaluation else NOMINAL_KEYS[key]] for r in runs)
                ax.axhline(level, color="red", linestyle="--", label="nominal")
            elif evaluation:
                _eval_band(ax, runs, key, strategy, colors(i))
            elif all(r.episodes for r in runs):
                curves = [_smooth([e[key] for e in r.episodes], window) for r in runs]
                _band(ax, curves, 0.0, 1.0, strategy, colors(i), rate=key == "success")
            ax.set_xlabel("frames" if evaluation else "episode")
            ax.set_title(name)
    axes[0].legend(fontsize=7)
    fig.suptitle(title)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _frames(video: Path, count: int = 5) -> list[np.ndarray]:
    import imageio.v2 as imageio

    frames = imageio.mimread(video, memtest=False)
    return [frames[i] for i in np.linspace(0, len(frames) - 1, count).round().astype(int)]


def _strip(rows: dict[str, Path], path: Path) -> Path:
    """Five evenly spaced frames of each video, one row per name (the paper's Figs. 4 and 5)."""
    fig, axes = plt.subplots(len(rows), 5, figsize=(12, 2.2 * len(rows)), squeeze=False)
    for r, (name, video) in enumerate(rows.items()):
        for c, frame in enumerate(_frames(video)):
            axes[r, c].imshow(frame)
            axes[r, c].set_xticks([])
            axes[r, c].set_yticks([])
        axes[r, 0].set_ylabel(name, fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _first_video(runs: list[Run]) -> Path | None:
    videos = [r.path / "final_policy.mp4" for r in sorted(runs, key=lambda r: r.summary["seed"])]
    return next((v for v in videos if v.exists()), None)


def _cover(learners: dict[str, dict[str, list[Run]]], path: Path, strategy: str = "variance") -> Path | None:
    """The scene (the first and last frame of a learner's first recorded eval video under ``strategy``) beside
    the eval success over frames of every learner under ``strategy`` (mean over seeds, one-std band) and the
    nominal's level; ``None`` when no learner ran ``strategy``."""
    curves = {a: s[strategy] for a, s in sorted(learners.items()) if strategy in s}
    if not curves:
        return None

    # the scene of the first seed of the learner with the best final eval success
    shown = max(curves, key=lambda a: statistics.fmean(r.summary["eval/success_rate"] for r in curves[a]))
    video = _first_video(curves[shown])
    scene = _frames(video, 2) if video is not None else []
    fig = plt.figure(figsize=(12 if scene else 6.5, 3.6))
    grid = fig.add_gridspec(1, 3 if scene else 1, width_ratios=[1, 1, 1.7] if scene else None)
    captions = (f"start of an eval episode, {strategy} gate", f"its end, agent={shown}")
    for i, (frame, caption) in enumerate(zip(scene, captions)):
        ax = fig.add_subplot(grid[0, i])
        ax.imshow(frame)
        ax.set_title(caption, fontsize=9)
        ax.axis("off")
    ax = fig.add_subplot(grid[0, -1])
    colors = plt.get_cmap("tab10")
    for i, (agent, runs) in enumerate(curves.items()):
        _eval_band(ax, runs, "eval/success_rate", f"agent={agent} ({len(runs)} seeds)", colors(i))
    nominal = next((s["nominal"] for s in learners.values() if "nominal" in s), [])
    if nominal:
        level = statistics.fmean(r.summary["eval/success_rate"] for r in nominal)
        ax.axhline(level, color="red", linestyle="--", label="nominal ProMP")
    ax.set_ylim(-0.05, 1.05)
    ax.set_xlabel("frames (policy steps at 10 Hz; 100 per episode)")
    ax.set_ylabel("eval success rate (10 fixed starts)")
    ax.set_title(f"python train.py adaptation={strategy}", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="center right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def config_value(run: Run, key: str):
    """The value of the dotted ``key`` in a run's resolved config."""
    node = run.summary["config"]
    for part in key.split("."):
        if not isinstance(node, dict) or part not in node:
            raise ValueError(f"report: --ablation {key}: {run.path} has no such config key")
        node = node[part]
    return node


def _ablation_row(value, members: list[Run]) -> dict:
    last20 = [r.summary.get("train/success_last20") for r in members]
    opens = [r.summary.get("eval/gate_open_step") for r in members]
    return {
        "value": value,
        "seeds": len(members),
        "final": _mean_std([r.summary["eval/success_rate"] for r in members]),
        "train_last20": None if None in last20 else _mean_std(last20),
        "gate_open_step": None if None in opens else statistics.median(opens),
    }


def write_ablation(study: Path, key: str, out: Path) -> dict[str, list[dict]]:
    """The ablation over ``key``: per learner and strategy, one row per value (mean +- std over seeds)."""
    study, out = Path(study), Path(out)
    learners = load_runs(study, check_budgets=False)
    out.mkdir(parents=True, exist_ok=True)
    tables: dict[str, list[dict]] = {}
    fig, ax = plt.subplots(figsize=(5.5, 3.6))
    lines = [f"# Ablation over {key} ({study})", "", f"![ablation](ablation_{key}.png)", "",
             f"| learner | strategy | {key} | seeds | final eval success | training success, last 20 | "
             "gate opens at step |", "|---|---|---|---|---|---|---|"]  # fmt: skip
    for agent, strategies in sorted(learners.items()):
        for strategy, runs in sorted(strategies.items()):
            by_value: dict = defaultdict(list)
            for run in runs:
                by_value[config_value(run, key)].append(run)
            rows = tables[f"{agent}/{strategy}"] = [_ablation_row(v, m) for v, m in sorted(by_value.items())]
            for r in rows:
                lines.append(f"| {agent} | {strategy} | {r['value']} | {r['seeds']} | {_cell(r['final'])} | "
                             f"{_cell(r['train_last20'])} | {r['gate_open_step']} |")  # fmt: skip
            mean, std = np.array([r["final"] for r in rows]).T
            ax.errorbar([float(r["value"]) for r in rows], mean, yerr=std, marker="o", capsize=3,
                        label=f"{agent} {strategy}")  # fmt: skip
    ax.set_xlabel(key)
    ax.set_ylabel("final eval success")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / f"ablation_{key}.png", dpi=110)
    plt.close(fig)
    (out / f"ablation_{key}.md").write_text("\n".join(lines) + "\n")
    return tables


def _cell(value) -> str:
    return "-" if value is None else f"{value[0]:.2f} +- {value[1]:.2f}"


def write_report(study: Path, out: Path, window: int = 10) -> dict[str, list[dict]]:
    """Figures and ``results.md`` of the study dir ``study`` into ``out``; returns the tables' rows."""
    study, out = Path(study), Path(out)
    learners = load_runs(study)
    out.mkdir(parents=True, exist_ok=True)
    tables, best = {}, {}
    lines = [f"# Results of {study}", ""]
    if _cover(learners, out / "cover.png"):
        lines += ["![the scene and the eval success under the variance gate](cover.png)", ""]
    for agent, strategies in sorted(learners.items()):
        _figure(strategies, out / f"fig7_{agent}.png", f"{agent}: training episodes", window, False)
        _figure(strategies, out / f"eval_{agent}.png", f"{agent}: evaluation", window, True)
        rows = tables[agent] = table_rows(strategies)
        learned = [r for r in rows if r["strategy"] != "nominal"]
        lines_strip = []
        if learned:
            top = max(learned, key=lambda r: r["final"][0])["strategy"]
            best[f"{agent} {top}"] = strategies[top]
            videos = {
                "nominal": _first_video(strategies.get("nominal", [])),
                top: _first_video(strategies[top]),
            }
            if all(videos.values()):
                _strip(videos, out / f"strip_{agent}.png")
                lines_strip = [f"![{agent}: nominal and {top}](strip_{agent}.png)", ""]
        lines += [f"## {agent}", "", f"![{agent}](fig7_{agent}.png)", "", f"![{agent}](eval_{agent}.png)", "",
                  *lines_strip,
                  "| strategy | seeds | final eval success | best | training success, last 20 | new starts | "
                  "eval steps | eval return | s / run |", "|---" * 9 + "|"]  # fmt: skip
        for r in rows:
            lines.append(f"| {r['strategy']} | {r['seeds']} | {_cell(r['final'])} | {_cell(r['best'])} | "
                         f"{_cell(r['train_last20'])} | {_cell(r['new'])} | {_cell(r['steps'])} | "
                         f"{_cell(r['return'])} | {_cell(r['seconds'])} |")  # fmt: skip
        lines += ["", *_seed_lines(agent, {k: v for k, v in strategies.items() if k != "nominal"})]
    if best:
        _figure(best, out / "fig7_best.png", "best strategy of each learner", window, False)
    drawn = sorted(study.rglob("promp.png"))
    if drawn:
        shutil.copyfile(drawn[0], out / "promp.png")
    (out / "results.md").write_text("\n".join(lines))
    return tables


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(
        prog="python -m torchrl_residual.report", description=__doc__.splitlines()[0]
    )
    parser.add_argument("study", type=Path, help="a study dir (python -m torchrl_residual.study) or any runs")
    parser.add_argument("--out", type=Path, default=Path("docs/results"))
    parser.add_argument("--window", type=at_least(1), default=10, help="episodes in the running mean")
    parser.add_argument("--ablation", metavar="KEY", default=None, help="a swept config key (study --sweep)")
    args = parser.parse_args(argv)
    try:
        if args.ablation is not None:
            tables = write_ablation(args.study, args.ablation, args.out)
            print(f"{args.out / f'ablation_{args.ablation}.md'}: {', '.join(tables)}")
            return tables
        tables = write_report(args.study, args.out, args.window)
    except ValueError as err:
        parser.error(str(err))
    print(f"{args.out / 'results.md'}: {', '.join(f'{a} ({len(r)} strategies)' for a, r in tables.items())}")
    return tables


if __name__ == "__main__":
    main()
