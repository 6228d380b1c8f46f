"""Benchmark: the calibration of every task of the family, the paper's premise on each (Sec. IV-B).

For each task of ``torchrl_residual.envs.scene.tasks.TASKS`` (or ``--tasks``), the ProMP nominal of the task's
demonstrations under the default low gains and under stiff ones
(``python -m torchrl_residual.envs.tools.nominal_check --task <task> --gains low|high``), ``--episodes``
starts each: one JSON line per task and gains, then a Markdown table. The targets: at most 0.1 at the low
gains, at least 0.9 stiff (``docs/tasks.md``).

    .venv/bin/python benchmarks/tasks.py [--episodes 50] [--tasks screw bar]
"""

from __future__ import annotations

import argparse
import json

from torchrl_residual.envs import headless_rendering


def main(argv: list[str] | None = None) -> list[dict]:
    from torchrl_residual.envs.scene.tasks import TASKS
    from torchrl_residual.envs.tools.nominal_check import run_nominal_check

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--tasks", nargs="+", choices=sorted(TASKS), default=list(TASKS))
    args = parser.parse_args(argv)
    rows = []
    for task in args.tasks:
        for gains in ("low", "high"):
            summary = run_nominal_check(episodes=args.episodes, gains=gains, task=task)
            print(json.dumps(summary))
            rows.append(summary)
    print("| task | low gains | stiff | low: final error mm / deg | stiff: final error mm / deg |")
    print("|---|---|---|---|---|")
    for task in args.tasks:
        low, high = (r for r in rows if r["task"] == task)
        err = "{final_position_error_mm:.1f} / {final_orientation_error_deg:.2f}"
        mm_deg = [err.format(**r) for r in (low, high)]
        rates = f"{low['success_rate']:.2f} | {high['success_rate']:.2f}"
        print(f"| `{task}` | {rates} | {mm_deg[0]} | {mm_deg[1]} |")
    return rows


if __name__ == "__main__":
    headless_rendering()
    main()
