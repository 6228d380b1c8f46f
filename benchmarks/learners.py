"""Benchmark: the learner table. Each learner on each seed, one ``train.py`` run each, then one table.

    .venv/bin/python benchmarks/learners.py --agents sac directional --seeds 0 1 2 3 4 --out runs/learners
    .venv/bin/python benchmarks/learners.py --agents directional --variant friction2 env.config.effects... \\
        --out runs/robust

Runs go to ``<out>/<agent>_<variant>_seed<s>`` (a finished run, one with a ``summary.json``, is not run again,
so an interrupted benchmark resumes), ``--jobs`` at a time (default 2, one per core; each run uses one
thread). Extra arguments are Hydra overrides applied to every run. Per learner and variant it prints the final
and best eval success per seed (10 fixed starts), the training-episode success over the last 20 episodes
(the paper's metric), the frames until the first evaluation at or above 0.8, and the seconds per run
(``wall_clock_s``: training and evaluation, without the figures and the video), the seconds of those spent
in the evaluations (``eval_wall_clock_s``), and the final policy's success on the ``eval.new_starts`` new
starts of ``eval.new_seed`` (``new/success_rate``; 40 of seed 7000 by default).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import statistics
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from torchrl_residual.study import run_dir_override

ROOT = Path(__file__).resolve().parents[1]


def run_dir(out: Path, agent: str, variant: str, seed: int) -> Path:
    return out / f"{agent}_{variant}_seed{seed}"


def launch(path: Path, agent: str, seed: int, overrides: list[str]) -> int:
    """One ``train.py`` run into ``path`` (skipped when it has finished before); its exit code."""
    if (path / "summary.json").exists():
        return 0
    cmd = [sys.executable, str(ROOT / "train.py"), f"agent={agent}", f"seed={seed}", "logger=none",
           "progress=false", "eval.video=false", run_dir_override(path), *overrides]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    with open(path.parent / f"{path.name}.log", "w") as log:
        return subprocess.run(cmd, cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT).returncode


def frames_to(path: Path, threshold: float = 0.8) -> int | None:
    """The frames of the first evaluation at or above ``threshold`` (``None``: never)."""
    with open(path / "metrics.csv") as f:
        for row in csv.DictReader(f):
            if float(row["eval/success_rate"]) >= threshold:
                return int(float(row["frames"]))
    return None


def row(out: Path, agent: str, variant: str, seeds: list[int]) -> dict:
    summaries = [json.loads((run_dir(out, agent, variant, s) / "summary.json").read_text()) for s in seeds]
    reach = [frames_to(run_dir(out, agent, variant, s)) for s in seeds]
    return {
        "learner": agent,
        "variant": variant,
        "final": [s["eval/success_rate"] for s in summaries],
        "best": [s["best/success_rate"] for s in summaries],
        "train_last20": [s.get("train/success_last20") for s in summaries],
        "frames_to_0.8": reach,
        "new_starts": [s.get("new/success_rate") for s in summaries],
        "new_std": [s.get("new/success_std") for s in summaries],
        "seconds": [round(s["wall_clock_s"]) for s in summaries],
        "eval_seconds": [
            None if s.get("eval_wall_clock_s") is None else round(s["eval_wall_clock_s"]) for s in summaries
        ],
    }


def _fmt(values, digits=1) -> str:
    return ", ".join(
        "-" if v is None else (f"{v:.{digits}f}" if isinstance(v, float) else str(v)) for v in values
    )


def _median(values) -> str:
    known = [v for v in values if v is not None]
    return str(statistics.median(known)) if known else "-"


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agents", nargs="+", default=["sac", "directional", "sac_directional"])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    parser.add_argument("--variant", default="default", help="a name for this set of overrides")
    parser.add_argument("--out", type=Path, default=ROOT / "runs" / "learners")
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("overrides", nargs="*", help="Hydra overrides for every run")
    args = parser.parse_args(argv)
    if args.jobs < 1:
        parser.error(f"--jobs: expected >= 1, got {args.jobs}")
    args.out.mkdir(parents=True, exist_ok=True)
    runs = [(a, s) for a in args.agents for s in args.seeds]
    with ThreadPoolExecutor(args.jobs) as pool:
        codes = list(
            pool.map(lambda r: launch(run_dir(args.out, r[0], args.variant, r[1]), *r, args.overrides), runs)
        )
    failed = [f"{a} seed {s}" for (a, s), c in zip(runs, codes) if c != 0]
    if failed:
        parser.exit(1, f"failed runs (see their .log in {args.out}): {', '.join(failed)}\n")
    rows = [row(args.out, a, args.variant, args.seeds) for a in args.agents]
    seeds = _fmt(args.seeds)
    print(f"| learner ({args.variant}) | final eval, seeds {seeds} | best | training success, last 20 "
          "| frames to 0.8 | new starts | s / run | of which eval |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['learner']} | {_fmt(r['final'])} | {_fmt(r['best'])} | {_fmt(r['train_last20'], 2)} "
              f"| {_fmt(r['frames_to_0.8'])} | {_fmt(r['new_starts'], 3)} "
              f"| {statistics.median(r['seconds'])} | {_median(r['eval_seconds'])} |")  # fmt: skip
    with open(args.out / f"table_{args.variant}.json", "w") as f:
        json.dump(rows, f, indent=1)
    return rows


if __name__ == "__main__":
    main()
