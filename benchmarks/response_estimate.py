"""Benchmark: the learner's own response estimate against the step-response tool, per axis.

For each finished run (``<run dir>`` of ``python train.py``: its ``metrics.csv`` and ``summary.json``) it
reads the last estimate (``train/response_*`` and ``train/lead``) and runs
``python -m torchrl_residual.diagnostics.step_response`` on the run's task, with the set-point step at the
step where the run's gate opens (``eval/gate_open_step``: the steps the estimate is fitted to are the gated
ones) and the run's lead, then prints one JSON line per run with both rows and the relative difference per
axis (``estimate / tool - 1``).

    .venv/bin/python benchmarks/response_estimate.py RUN_DIR [RUN_DIR ...] [--t0 N] [--starts 10]
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import io
import json
from pathlib import Path

from torchrl_residual.training.config import POSE_AXES


def last_estimate(run: Path) -> tuple[list[float], int]:
    """The run's last logged response ``[6]`` and lead."""
    rows = [r for r in csv.DictReader(open(run / "metrics.csv")) if r.get("train/response_x")]
    if not rows:
        raise SystemExit(f"{run}: no train/response_* in metrics.csv (a run with response=estimate)")
    last = rows[-1]
    return [float(last[f"train/response_{a}"]) for a in POSE_AXES], int(float(last["train/lead"]))


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path)
    parser.add_argument("--t0", type=int, default=None, help="the tool's step (default: the gate's opening)")
    parser.add_argument("--starts", type=int, default=10, help="the tool's starts (default 10)")
    args = parser.parse_args(argv)
    from torchrl_residual.diagnostics import step_response

    out, tools = [], {}  # the tool's row per (task, lead, t0): the same for every seed
    for run in args.runs:
        estimate, lead = last_estimate(run)
        summary = json.loads((run / "summary.json").read_text())
        task = summary.get("config", {}).get("env", {}).get("task", "screw")
        adaptation = summary.get("adaptation", "variance")
        t0 = args.t0 if args.t0 is not None else int(summary.get("eval/gate_open_step") or 15)
        if (task, lead, t0) not in tools:
            with contextlib.redirect_stdout(io.StringIO()):
                tools[task, lead, t0] = step_response.main(
                    ["--lead", str(lead), "--t0", str(t0), "--starts", str(args.starts), f"env.task={task}"]
                )["response"]
        tool = tools[task, lead, t0]
        row = {
            "run": str(run),
            "task": task,
            "adaptation": adaptation,
            "lead": lead,
            "t0": t0,
            "estimate": [round(v, 3) for v in estimate],
            "tool": tool,
            "relative": [round(e / t - 1, 3) if t else None for e, t in zip(estimate, tool)],
        }
        print(json.dumps(row))
        out.append(row)
    return out


if __name__ == "__main__":
    from torchrl_residual.envs import headless_rendering

    headless_rendering()
    main()
