"""Your own TorchRL env through the training loop: the pendulum example with ``env=custom``."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

from torchrl_residual.training import load_checkpoint, train, validate_config

ROOT = Path(__file__).resolve().parents[1]
PENDULUM = [
    "env=custom",
    "env.make._target_=residual_pendulum.make_pendulum",
    "env.nominal._target_=residual_pendulum.swing_up",
    "env.policy_obs_keys=[pendulum_obs]",
    "env.max_steps=50",
    "env.residual_scale=0.5",
    "adaptation=delayed",
    "adaptation.gate.start_step=20",
    "logger=csv",
    "progress=false",
    "eval.episodes=1",
    "eval.new_starts=2",
    "eval.every_frames=100",
    "checkpoint.every_frames=100",
]


@pytest.fixture(autouse=True)
def _examples_on_path(monkeypatch):
    monkeypatch.syspath_prepend(str(ROOT / "docs" / "examples"))


def _cfg(*overrides):
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        return compose("config", overrides=list(overrides))


def test_the_pendulum_trains_a_residual_through_the_loop(tmp_path):
    summary = train(_cfg(*PENDULUM, "total_frames=200"), tmp_path)
    assert summary["frames"] == 200 and summary["episodes"] == 4  # 50-step episodes
    assert summary["num_basis"] is None and summary["updates"] == 100  # SAC after its 100 random frames
    with open(tmp_path / "episodes.csv") as f:
        episodes = list(csv.DictReader(f))
    assert [int(e["steps"]) for e in episodes] == [50] * 4
    # the delayed gate: beta = 0 for steps 0-19, then 1
    assert all(float(e["beta_mean"]) == pytest.approx(30 / 50) for e in episodes)
    with open(tmp_path / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    assert [int(float(r["frames"])) for r in rows] == [0, 100, 200]
    assert all(float(r["eval/steps_to_success"]) == 50 and float(r["eval/return"]) < 0 for r in rows)
    assert load_checkpoint(tmp_path / "checkpoint.pt")["frames"] == 200
    on_disk = json.loads((tmp_path / "summary.json").read_text())
    assert on_disk["config"]["env"]["make"]["_target_"] == "residual_pendulum.make_pendulum"
    assert (tmp_path / "learning_curves.png").exists() and not (tmp_path / "promp.png").exists()


@pytest.mark.parametrize(
    "overrides, message",
    [
        (["env=custom", "env.max_steps=50"], r"^env.make._target_: Missing mandatory value"),
        (
            [*PENDULUM, "env.make._target_=nope.make_env"],
            r"^env.make._target_: cannot import 'nope.make_env'",
        ),
        ([*PENDULUM, "agent=directional"], r"^agent.name: 'directional' learns from the end-effector"),
        ([*PENDULUM[:6], "adaptation=variance"], r"^adaptation: 'variance' \(VarianceGate\) reads the ProMP"),
        ([*PENDULUM, "env.max_steps=null"], r"^env.max_steps: env=custom needs the episode length"),
    ],
)
def test_a_custom_env_config_is_checked_at_start_up(overrides, message):
    with pytest.raises(ValueError, match=message):
        validate_config(_cfg(*overrides))


def test_the_custom_keys_are_refused_on_the_other_envs():
    with pytest.raises(ValueError, match=r"^env.make: is for env=custom only"):
        validate_config({"env": {"name": "toy", "make": {"_target_": "residual_pendulum.make_pendulum"}}})
