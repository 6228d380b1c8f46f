"""Faults in training: a physics blow-up, a NaN from the env, a full disk while a checkpoint is written."""

from __future__ import annotations

import csv
import errno
import json
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir

from torchrl_residual.testing import PoseLagEnv
from torchrl_residual.training import load_checkpoint, save_checkpoint, train

ROOT = Path(__file__).resolve().parents[1]
TOY = ["env=toy", "adaptation=always", "logger=none", "progress=false", "residual.nominal_steps=15",
       "eval.episodes=2", "eval.every_frames=100", "checkpoint.every_frames=0"]  # fmt: skip


def _cfg(*overrides):
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        return compose("config", overrides=list(overrides))


def test_a_nan_reward_is_refused_before_the_learner_with_the_frame_named(tmp_path, monkeypatch):
    step = PoseLagEnv._step

    def nan_at_step_7(self, tensordict):
        out = step(self, tensordict)
        if int(out["step_count"].reshape(-1)[0]) == 7:
            out["reward"] = torch.full_like(out["reward"], float("nan"))
        return out

    monkeypatch.setattr(PoseLagEnv, "_step", nan_at_step_7)
    with pytest.raises(ValueError, match=r"next/reward is not finite at frame 7 \(step 6 of the batch\)"):
        train(_cfg(*TOY, "total_frames=100"), tmp_path)
    assert not (tmp_path / "summary.json").exists()


def test_a_full_disk_during_a_checkpoint_write_keeps_the_last_good_one(tmp_path, monkeypatch):
    path = tmp_path / "checkpoint.pt"
    save_checkpoint(path, {"frames": 100, "weights": torch.arange(3.0)})
    save = torch.save

    def disk_full(obj, f, *args, **kwargs):
        if hasattr(f, "fileno"):  # the write to disk, not the in-memory payload
            f.write(b"PK\x03\x04")
            raise OSError(errno.ENOSPC, "No space left on device")
        return save(obj, f, *args, **kwargs)

    monkeypatch.setattr(torch, "save", disk_full)
    with pytest.raises(OSError, match="No space left"):
        save_checkpoint(path, {"frames": 200, "weights": torch.zeros(3)})
    monkeypatch.setattr(torch, "save", save)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["checkpoint.pt"]  # no temporary file left behind
    state = load_checkpoint(path)
    assert state["frames"] == 100 and torch.equal(state["weights"], torch.arange(3.0))


def test_a_physics_blow_up_ends_its_episode_is_counted_and_training_goes_on(tmp_path, monkeypatch):
    from torchrl_residual.envs.scene.task import UbongoInsertion

    after_step = UbongoInsertion.after_step

    def blow_up_at_step_30(self, physics, random_state):
        after_step(self, physics, random_state)
        if self.step_count == 30:
            self.unstable, self.success = True, False

    monkeypatch.setattr(UbongoInsertion, "after_step", blow_up_at_step_30)
    overrides = ["logger=none", "progress=false", "total_frames=150", "eval.episodes=1", "eval.video=false",
                 "eval.every_frames=150", "checkpoint.every_frames=0", "agent=directional",
                 "agent.updates_per_episode=20", "eval.new_starts=0",
                 "eval.background=false"]  # the patch is this process's  # fmt: skip
    summary = train(_cfg(*overrides), tmp_path)
    assert summary["frames"] == 150  # training went on after each blow-up
    with open(tmp_path / "episodes.csv") as f:
        episodes = list(csv.DictReader(f))
    assert [int(e["steps"]) for e in episodes] == [30] * 5  # each episode ended at the injected step
    assert all(float(e["unstable"]) == 1.0 and float(e["success"]) == 0.0 for e in episodes)
    assert summary["unstable_episodes"] == 5
    assert json.loads((tmp_path / "summary.json").read_text())["eval/steps_to_success"] == 100
