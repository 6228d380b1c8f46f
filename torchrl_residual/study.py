"""The paper's study (Sec. IV-B): every strategy on every seed for every learner, one ``train.py`` run each.

    python -m torchrl_residual.study --out runs/study [--agents sac directional] [--frames 6000] [--jobs 2]
    python -m torchrl_residual.report runs/study --out docs/results
    python -m torchrl_residual.study --out runs/eps --agents directional --strategies variance \
        --sweep adaptation.gate.eps=0.001,0.002,0.003,0.005          # an ablation: one key, several values
    python -m torchrl_residual.report runs/eps --ablation adaptation.gate.eps --out docs/results
    python -m torchrl_residual.study --out runs/tasks --agents sac_directional --strategies variance \
        --seeds 0 1 2 --tasks screw screw_mirrored bar tight   # the task family (envs.scene.tasks.TASKS)
    python -m torchrl_residual.report runs/tasks --out docs/results/tasks    # one table per task

Runs go to ``<out>/<agent>/<strategy>/seed<s>`` (Hydra run dirs of ``train.py``), ``--jobs`` processes at a
time (one per core, each on one thread). A run with a ``summary.json`` has finished and is not run again, so
an interrupted study resumes where it stopped. ``--tasks`` runs every configuration on each task of the
family, in ``<out>/<agent>/<strategy>/env.task=<task>/seed<s>``. ``<out>/study.json`` records the study's
arguments. Extra arguments are Hydra overrides for every run (``eval.every_frames=1000``). The per-run budget
is ``--frames``; the nominal (``adaptation=nominal``) only evaluates. The runs of the first seed record the
final policy's video (the report's snapshot strips). Each run evaluates in a worker process beside it
(``eval.background=true``) only where a core is left for it (a cluster launcher, or ``--jobs`` at most half
the cores); an ``eval.background=...`` override decides otherwise.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from torchrl_residual.argtypes import at_least

__all__ = ["STRATEGIES", "AGENTS", "run_dir", "run_dir_override", "launch", "launch_multirun", "main"]

ROOT = Path(__file__).resolve().parents[1]
#: The paper's strategies (``conf/adaptation``) and the learners (``conf/agent``).
STRATEGIES = ("nominal", "always", "variance", "distance", "time", "delayed")
AGENTS = ("sac", "directional", "sac_directional")


def run_dir(out: Path, agent: str, strategy: str, seed: int, setting: str | None = None) -> Path:
    """``<out>/<agent>/<strategy>[/<key>=<value>]/seed<seed>``."""
    base = Path(out) / agent / strategy
    return (base if setting is None else base / setting) / f"seed{seed}"


def run_dir_override(path: Path, key: str = "hydra.run.dir") -> str:
    """``<key>=<path>`` quoted for Hydra's override grammar, which refuses a bare ``=`` in a value (an
    ablation's ``<key>=<value>`` folder)."""
    quote = "'" if "'" not in str(path) else '"'
    return f"{key}={quote}{path}{quote}"


def _train_command(agent: str, strategy: str, frames: int, video: bool, *flags: str) -> list[str]:
    """``train.py [flags]`` and the overrides every study run gets (the seed and the run dir aside)."""
    return [sys.executable, str(ROOT / "train.py"), *flags, f"agent={agent}", f"adaptation={strategy}",
            f"total_frames={frames}", "logger=csv", "progress=false",
            f"eval.video={str(video).lower()}"]  # fmt: skip


def _run_logged(cmd: list[str], log_path: Path) -> int:
    """Run ``cmd`` from the repository root on one thread, its output into ``log_path``; its exit code."""
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    with open(log_path, "w") as log:
        return subprocess.run(cmd, cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT).returncode


def sweep_values(text: str) -> tuple[str, list[str]]:
    """``KEY=V1,V2,...`` -> ``(KEY, [V1, V2, ...])`` (an argparse type)."""
    key, _, values = text.partition("=")
    if not key or not values.strip(", "):
        raise argparse.ArgumentTypeError(f"expected KEY=V1,V2,..., got {text!r}")
    return key, [v for v in values.split(",") if v]


def launch(path: Path, agent: str, strategy: str, seed: int, frames: int, overrides: list[str],
           video: bool = False) -> int:  # fmt: skip
    """One ``train.py`` run into ``path`` (skipped when it has finished before); its exit code. ``video``:
    record the final policy's MP4 (the report's snapshot strips)."""
    if (path / "summary.json").exists():
        return 0
    path.mkdir(parents=True, exist_ok=True)
    cmd = [*_train_command(agent, strategy, frames, video), f"seed={seed}", run_dir_override(path)]
    return _run_logged([*cmd, *overrides], path / "study_run.log")


def launch_multirun(base: Path, agent: str, strategy: str, seeds: list[int], frames: int,
                    overrides: list[str], launcher: str, jobs: int, video: bool = False) -> int:  # fmt: skip
    """The runs ``<base>/seed<s>`` of one learner and strategy as one ``train.py -m`` multirun through the
    Hydra launcher ``launcher`` (``joblib`` on this machine's cores, ``submitit_local``, ``submitit_slurm``
    on a cluster); its exit code."""
    base.mkdir(parents=True, exist_ok=True)
    names = [str(s) for s in seeds]
    cmd = [*_train_command(agent, strategy, frames, video, "-m"), f"hydra/launcher={launcher}",
           run_dir_override(base, "hydra.sweep.dir"), "hydra.sweep.subdir=seed${seed}",
           f"seed={','.join(names)}", *([f"hydra.launcher.n_jobs={jobs}"] if launcher == "joblib" else []),
           *overrides]  # fmt: skip
    return _run_logged(cmd, base / f"study_multirun_{'-'.join(names)}.log")


def _launch_multiruns(args: argparse.Namespace, settings: list[str | None]) -> None:
    """The runs that have not finished, one multirun per learner, strategy, setting and video (the first
    seed records the final policy's video)."""
    for agent in args.agents:
        for strategy in args.strategies:
            for setting in settings:
                dirs = {seed: run_dir(args.out, agent, strategy, seed, setting) for seed in args.seeds}
                todo = [seed for seed, path in dirs.items() if not (path / "summary.json").exists()]
                overrides = [*args.overrides, *([setting] if setting else [])]
                for video in (True, False):
                    seeds = [seed for seed in todo if (seed == args.seeds[0]) == video]
                    if seeds:
                        base = dirs[seeds[0]].parent
                        launch_multirun(base, agent, strategy, seeds, args.frames, overrides, args.launcher,
                                        args.jobs, video)  # fmt: skip


def _spare_core(args: argparse.Namespace) -> bool:
    """Whether each run can have a core for its evaluation worker (``eval.background``): a launcher that
    runs them elsewhere (submitit), or ``--jobs`` at most half this machine's cores. Two runs at a time on two
    cores took 92 s with the workers against 82 s without (one run alone: 59 s against 80 s)."""
    return args.launcher not in (None, "joblib") or 2 * args.jobs <= (os.cpu_count() or 1)


def main(argv: list[str] | None = None) -> list[Path]:
    parser = argparse.ArgumentParser(
        prog="python -m torchrl_residual.study", description=__doc__.splitlines()[0]
    )
    parser.add_argument("--out", type=Path, default=Path("runs/study"))
    parser.add_argument("--agents", nargs="+", choices=AGENTS, default=["sac", "directional"])
    parser.add_argument("--strategies", nargs="+", choices=STRATEGIES, default=list(STRATEGIES))
    parser.add_argument("--seeds", type=at_least(0), nargs="+", default=[0, 1, 2, 3, 4])
    parser.add_argument("--frames", type=at_least(1), default=6000, help="the budget of each run")
    parser.add_argument("--jobs", type=at_least(1), default=2, help="runs at a time (one per core)")
    parser.add_argument("--sweep", type=sweep_values, default=None, metavar="KEY=V1,V2",
                        help="an ablation: every run once per value of one config key")  # fmt: skip
    parser.add_argument("--tasks", nargs="+", default=None, metavar="TASK",
                        help="run every configuration on each task (envs.scene.tasks.TASKS)")  # fmt: skip
    parser.add_argument("--launcher", default=None, metavar="NAME",
                        help="hand the runs to a Hydra launcher (hydra/launcher=NAME: joblib, "
                             "submitit_local, submitit_slurm), a train.py multirun per learner and "
                             "strategy")  # fmt: skip
    parser.add_argument("overrides", nargs="*", help="Hydra overrides for every run")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    if not any(o.partition("=")[0].lstrip("+") == "eval.background" for o in args.overrides):
        args.overrides.append(f"eval.background={str(_spare_core(args)).lower()}")
    record = {k: v for k, v in vars(args).items() if k != "out"}
    if args.tasks is not None:
        from torchrl_residual.envs.scene.tasks import TASKS

        unknown = sorted(set(args.tasks) - set(TASKS))
        if unknown:
            parser.error(f"--tasks: unknown task(s) {unknown}; known tasks: {sorted(TASKS)}")
        if args.sweep is not None:
            parser.error("--tasks and --sweep: give one of them (the runs' folders hold one setting)")
        args.sweep = ("env.task", list(dict.fromkeys(args.tasks)))
    settings = [None] if args.sweep is None else [f"{args.sweep[0]}={v}" for v in args.sweep[1]]
    study_file = args.out / "study.json"
    if study_file.exists() and json.loads(study_file.read_text()).get("frames") != args.frames:
        parser.error(f"--frames: {study_file} was made with another budget; use another --out")
    study_file.write_text(json.dumps(record, indent=1))
    runs = [
        (a, s, seed, x) for a in args.agents for s in args.strategies for x in settings for seed in args.seeds
    ]
    t0 = time.perf_counter()

    def one(run) -> int:
        agent, strategy, seed, setting = run
        overrides = [*args.overrides, *([setting] if setting else [])]
        path = run_dir(args.out, agent, strategy, seed, setting)
        return launch(path, agent, strategy, seed, args.frames, overrides, video=seed == args.seeds[0])

    paths = [run_dir(args.out, a, s, seed, x) for a, s, seed, x in runs]
    if args.launcher is None:
        with ThreadPoolExecutor(args.jobs) as pool:
            codes = list(pool.map(one, runs))
    else:
        _launch_multiruns(args, settings)
        codes = [0 if (p / "summary.json").exists() else 1 for p in paths]
    failed = [str(p) for p, c in zip(paths, codes) if c != 0]
    if failed:
        parser.exit(1, f"failed runs (see their study_run.log): {', '.join(failed)}\n")
    print(f"{len(runs)} runs in {args.out} ({time.perf_counter() - t0:.0f} s); report: "
          f"python -m torchrl_residual.report {args.out}")  # fmt: skip
    return paths


if __name__ == "__main__":
    main()
