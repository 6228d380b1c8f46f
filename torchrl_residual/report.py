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
* ``results.md``: one table per learner (one section per task, ``env.task``, where the runs span several),
  mean +- std over seeds of the final and best eval success, the training-episode success over the last 20
  episodes, the success on new starts, steps to success, return and seconds per run; then one row per run
  (:func:`seed_rows`). Episode curves are smoothed per seed with a running mean over ``--window`` episodes
  (10) before averaging.
"""

from __future__ import annotations

import argparse
import shutil
import statistics
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from torchrl_residual.argtypes import at_least  # noqa: E402
from torchrl_residual.runs import Run, cell, load_runs, mean_std, run_tasks  # noqa: E402

__all__ = ["Run", "load_runs", "run_tasks", "table_rows", "seed_rows", "write_report", "main"]

PANELS = (("return", "average reward per episode"), ("steps", "steps until success"),
          ("success", "success rate"))  # fmt: skip
#: The nominal's evaluation metric drawn in each training-episode panel.
NOMINAL_KEYS = {"return": "eval/return", "steps": "eval/steps_to_success", "success": "eval/success_rate"}
EVAL_PANELS = (("eval/return", "eval return"), ("eval/steps_to_success", "eval steps to success"),
               ("eval/success_rate", "eval success rate"))  # fmt: skip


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
            "final": mean_std([x["eval/success_rate"] for x in s]),
            "best": mean_std([x["best/success_rate"] for x in s]),
            "train_last20": None if None in last20 else mean_std(last20),
            "new": None if None in new else mean_std(new),
            "steps": mean_std([x["eval/steps_to_success"] for x in s]),
            "return": mean_std([x["eval/return"] for x in s]),
            "seconds": mean_std([x["wall_clock_s"] for x in s]),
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


def _learner_sections(learners, out: Path, window: int, heading: str = "##", suffix: str = "") -> tuple:
    """Per learner: the figures, the table and the per-seed rows; ``(lines, tables, best)``."""
    lines, tables, best = [], {}, {}
    for agent, strategies in sorted(learners.items()):
        name = f"{agent}{suffix}"
        _figure(strategies, out / f"fig7_{name}.png", f"{agent}: training episodes", window, False)
        _figure(strategies, out / f"eval_{name}.png", f"{agent}: evaluation", window, True)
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
                _strip(videos, out / f"strip_{name}.png")
                lines_strip = [f"![{agent}: nominal and {top}](strip_{name}.png)", ""]
        lines += [f"{heading} {agent}", "", f"![{agent}](fig7_{name}.png)", "",
                  f"![{agent}](eval_{name}.png)", "", *lines_strip,
                  "| strategy | seeds | final eval success | best | training success, last 20 | new starts | "
                  "eval steps | eval return | s / run |", "|---" * 9 + "|"]  # fmt: skip
        for r in rows:
            lines.append(f"| {r['strategy']} | {r['seeds']} | {cell(r['final'])} | {cell(r['best'])} | "
                         f"{cell(r['train_last20'])} | {cell(r['new'])} | {cell(r['steps'])} | "
                         f"{cell(r['return'])} | {cell(r['seconds'])} |")  # fmt: skip
        lines += ["", *_seed_lines(agent, {k: v for k, v in strategies.items() if k != "nominal"})]
    return lines, tables, best


def write_report(study: Path, out: Path, window: int = 10) -> dict[str, list[dict]]:
    """Figures and ``results.md`` of the study dir ``study`` into ``out``; returns the tables' rows (keyed
    ``<task>/<learner>`` where the runs span several tasks, one section per task)."""
    study, out = Path(study), Path(out)
    learners = load_runs(study)
    out.mkdir(parents=True, exist_ok=True)
    lines = [f"# Results of {study}", ""]
    tasks = run_tasks(study)
    cover_task = None if len(tasks) == 1 else ("screw" if "screw" in tasks else tasks[0])
    if _cover(learners if cover_task is None else load_runs(study, task=cover_task), out / "cover.png"):
        shown = "" if cover_task is None else f" (task `{cover_task}`)"
        lines += [f"![the scene and the eval success under the variance gate{shown}](cover.png)", ""]
    if len(tasks) == 1:
        section, tables, best = _learner_sections(learners, out, window)
        lines += section
    else:
        tables, best = {}, {}
        for task in tasks:
            section, task_tables, task_best = _learner_sections(
                load_runs(study, task=task), out, window, "###", f"_{task}"
            )
            lines += [f"## Task `{task}`", "", *section]
            tables.update({f"{task}/{agent}": rows for agent, rows in task_tables.items()})
            best.update({f"{name} ({task})": runs for name, runs in task_best.items()})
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
            from torchrl_residual.ablation import write_ablation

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
