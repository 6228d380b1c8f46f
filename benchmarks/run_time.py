"""Benchmark: where the wall time of one training run goes, beside the bare env's time for its steps.

Runs ``python train.py agent=<agent> seed=<seed>`` (the default command otherwise: the variance gate, the
W&B offline logger, the final video and the 40 new starts) for each agent, one after the other, timing the
process from start to exit, and splits it with the run's ``summary.json`` (``time/<phase>_s``):

* ``start-up``: interpreter, imports, Hydra and the config, and the process's exit (the rest of the wall
  time);
* ``build``: the demonstrations, the ProMP fit, the envs, the learner and the logger;
* ``collect``: the collector's steps (env, transforms, behaviour policy);
* ``learn``: the learner's updates (and the directional targets);
* ``eval``: the evaluations on the fixed starts during the run;
* ``checkpoint``, ``figures``, ``video``, ``new starts``: the rest of the run.

The floor beside it is the bare env's time for the run's env steps (training frames, the evaluations'
steps, the new starts' and the video's): ``UbongoEnv`` without transforms or policy, its set-point held at
the start pose (free space, no contacts: the cheapest step), the median of ``--floor-steps`` steps.
Alone on the machine, one torch thread. ``--overrides`` go to every run.

    .venv/bin/python benchmarks/run_time.py [--agents sac_directional sac] [--seed 0] [--out runs/run_time]
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

from torchrl_residual.training.loop import PHASES  # the phases summary.json reports

ROOT = Path(__file__).resolve().parents[1]


def run(agent: str, seed: int, out: Path, overrides: list[str]) -> dict:
    """One ``train.py`` run into ``out/<agent>``: the process's wall seconds and its summary."""
    run_dir = out / agent
    cmd = [sys.executable, str(ROOT / "train.py"), f"agent={agent}", f"seed={seed}", "progress=false",
           f"hydra.run.dir={run_dir}", *overrides]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    t = time.perf_counter()
    subprocess.run(cmd, cwd=ROOT, env=env, check=True, stdout=subprocess.DEVNULL)
    total = time.perf_counter() - t
    return {
        "total_s": total,
        "summary": json.loads((run_dir / "summary.json").read_text()),
        "run_dir": run_dir,
    }


def env_steps(run_dir: Path, summary: dict) -> int:
    """The run's env steps: training frames, every evaluation's episodes, the new starts and the video."""
    episodes = summary["config"]["eval"]["episodes"]
    with open(run_dir / "metrics.csv") as f:
        evals = [float(r["eval/steps_to_success"]) for r in csv.DictReader(f) if r["eval/steps_to_success"]]
    steps = summary["frames"] + sum(evals) * episodes
    steps += summary.get("new/steps_to_success", 0.0) * summary.get("new/episodes", 0)
    if summary.get("video"):
        steps += evals[-1]  # one episode on the first eval start
    return round(steps)


def bare_step_seconds(steps: int) -> float:
    """Median wall seconds of one bare ``UbongoEnv`` step, the set-point held at the start pose."""
    import torch

    from torchrl_residual.envs import UbongoEnv

    torch.set_num_threads(1)
    env = UbongoEnv()
    env.set_seed(0)
    td = env.reset()
    td["action"] = td["ee_pose"].clone()
    times = []
    for i in range(steps):
        if i % 100 == 99:  # a fresh start every 100 steps, as episodes do (not timed)
            td = env.reset()
            td["action"] = td["ee_pose"].clone()
        t = time.perf_counter()
        td = env.step(td)
        times.append(time.perf_counter() - t)
        td = td["next"].clone().set("action", td["action"])
    env.close()
    return statistics.median(times)


def split(result: dict) -> dict:
    """The run's seconds per phase, start-up being what the phases leave of the process's wall time."""
    s = result["summary"]
    phases = {p: s.get(f"time/{p}_s", 0.0) for p in PHASES}
    return {"start-up": result["total_s"] - sum(phases.values()), **phases}


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agents", nargs="+", default=["sac_directional", "sac"])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("runs/run_time"))
    parser.add_argument("--floor-steps", type=int, default=2000)
    parser.add_argument("--overrides", nargs="*", default=[])
    args = parser.parse_args(argv)
    if args.floor_steps < 1:
        parser.error(f"--floor-steps: expected a positive integer, got {args.floor_steps}")
    step = bare_step_seconds(args.floor_steps)
    rows = []
    for agent in args.agents:
        result = run(agent, args.seed, args.out, args.overrides)
        steps = env_steps(result["run_dir"], result["summary"])
        row = {"agent": agent, "seed": args.seed, "total_s": round(result["total_s"], 1),
               **{f"{k}_s": round(v, 1) for k, v in split(result).items()},
               "env_steps": steps, "bare_env_floor_s": round(steps * step, 1),
               "bare_step_ms": round(step * 1e3, 3)}  # fmt: skip
        print(json.dumps(row), flush=True)
        rows.append(row)
    keys = ["total_s", *(f"{k}_s" for k in ("start-up", *PHASES)), "env_steps", "bare_env_floor_s"]
    print("\n| seconds | " + " | ".join(r["agent"] for r in rows) + " |")
    print("|---|" + "---|" * len(rows))
    for key in keys:
        print(f"| {key} | " + " | ".join(str(r[key]) for r in rows) + " |")
    return rows


if __name__ == "__main__":
    main()
