"""The evaluations in a worker process (training.background) against the same evaluations in this one."""

from __future__ import annotations

import csv
import multiprocessing
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir

from torchrl_residual.training import train, validate_config
from torchrl_residual.training.background import BackgroundEvaluations, Evaluations, make_evaluations
from torchrl_residual.training.config import to_dict
from torchrl_residual.training.envs import fit_nominal, make_training_env
from torchrl_residual.training.learners import make_learner

CONF = str(Path(__file__).resolve().parents[1] / "conf")


def _cfg(*overrides):
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        return validate_config(compose("config", overrides=["logger=none", *overrides]))


@pytest.fixture(scope="module")
def setup():
    cfg = _cfg("env.config.gains=high")  # stiff: the nominal inserts, so successes are compared too
    nominal = fit_nominal(cfg)
    train_env = make_training_env(cfg, nominal, seed=0)
    policy = make_learner(cfg, train_env).eval_policy
    train_env.close(raise_if_closed=False)
    return cfg, nominal, policy


def test_background_evaluation_equals_in_process_episode_by_episode(setup):
    cfg, nominal, policy = setup
    here = Evaluations(make_training_env(cfg, nominal, seed=cfg.eval.seed, batch=2))
    there = BackgroundEvaluations(to_dict(cfg), nominal, policy, batch=2)
    try:
        for evals in (here, there):
            evals.submit(policy, 3, cfg.eval.seed, tag="first")
        with torch.no_grad():  # other weights for the second request: the worker must take them
            policy.module[0].module[0][-1].bias.add_(0.5)
        for evals in (here, there):
            evals.submit(policy, 3, 4000, tag="second")
        a, b = here.wait(), there.wait()
    finally:
        with torch.no_grad():
            policy.module[0].module[0][-1].bias.sub_(0.5)
        here.close()
        there.close()
    assert [tag for tag, _ in b] == ["first", "second"] == [tag for tag, _ in a]
    assert a[0][1]["eval/success_rate"] >= 1 / 3  # stiff gains insert
    assert a[0][1]["episodes"] != a[1][1]["episodes"]  # other weights, other starts: other episodes
    for (_, x), (_, y) in zip(a, b):
        assert y == x  # float for float: the same env, weights and arithmetic
    assert there.worker_seconds > 0 and here.worker_seconds == 0


def test_a_worker_error_is_raised_with_its_traceback(setup):
    cfg, nominal, policy = setup
    there = BackgroundEvaluations(to_dict(cfg), nominal, policy, batch=None)
    try:
        there.submit(policy, 0, cfg.eval.seed)  # evaluate refuses 0 episodes, in the worker
        with pytest.raises(RuntimeError, match="worker failed(.|\n)*episodes: expected a positive"):
            there.wait()
    finally:
        there.close()


def test_make_evaluations_keeps_what_cannot_go_to_a_worker_here(setup, monkeypatch):
    cfg, nominal, policy = setup
    for evals in (
        make_evaluations(_cfg("env=toy"), fit_nominal(_cfg("env=toy")), policy, batch=None),  # the toy
        make_evaluations(_cfg("eval.background=false"), nominal, policy, batch=None),
        make_evaluations(cfg, nominal, None, batch=None),  # no policy: the nominal's run
    ):
        assert isinstance(evals, Evaluations)
        evals.close()
    # a job in a joblib (loky) worker, as Hydra's joblib launcher runs it: a spawned child could not start
    monkeypatch.setattr(multiprocessing, "get_start_method", lambda allow_none=False: "loky")
    evals = make_evaluations(cfg, nominal, policy, batch=None)
    assert isinstance(evals, Evaluations)
    evals.close()


def _rows(path: Path) -> list[dict]:
    with open(path) as f:
        return list(csv.DictReader(f))


def test_a_run_logs_the_same_with_its_evaluations_in_a_worker(tmp_path):
    """The loop's order: the evaluations' rows, the training logs they held back, the checkpoint's history."""
    runs = {}
    for background in ("true", "false"):
        run = tmp_path / background
        cfg = _cfg("logger=csv", "total_frames=100", "eval.every_frames=50", "eval.episodes=2",
                   "eval.batch=2", "eval.new_starts=2", "eval.video=false", "checkpoint.every_frames=50",
                   "agent.updates_per_frame=0.1", f"eval.background={background}")  # fmt: skip
        runs[background] = (run, train(cfg, run))
    (a, sa), (b, sb) = runs["true"], runs["false"]
    assert _rows(a / "metrics.csv") == _rows(b / "metrics.csv")
    assert [r["frames"] for r in _rows(a / "metrics.csv")] == ["0", "50", "100"]
    scalars = sorted(p.relative_to(b) for p in (b / "logs").rglob("*.csv"))
    assert scalars and scalars == sorted(p.relative_to(a) for p in (a / "logs").rglob("*.csv"))
    for path in scalars:  # every logged scalar at the same steps, in the same order
        assert (a / path).read_text() == (b / path).read_text()
    skip = ("time/", "wall_clock", "eval_wall", "config")  # the seconds, and the config's eval.background
    assert {k: v for k, v in sa.items() if not k.startswith(skip)} == {
        k: v for k, v in sb.items() if not k.startswith(skip)
    }
    assert sa["time/eval_background_s"] > 0 and sb["time/eval_background_s"] == 0
