"""Resuming a run: its own config, safe overrides only, its records kept, damaged checkpoints refused."""

from __future__ import annotations

import csv
import hashlib
import io
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir

from torchrl_residual.training import train
from torchrl_residual.training.checkpoint import load_checkpoint, save_checkpoint
from torchrl_residual.training.resume import override_keys, resumed_config
from torchrl_residual.training.validation import UsageError

ROOT = Path(__file__).resolve().parents[1]
TOY = [
    "env=toy",
    "adaptation=always",
    "logger=csv",
    "progress=false",
    "residual.nominal_steps=15",
    "collector.frames_per_batch=50",
    "eval.episodes=2",
    "eval.every_frames=100",
    "checkpoint.every_frames=100",
]


def _train_py(run_dir: Path, *overrides) -> subprocess.CompletedProcess:
    cmd = [sys.executable, str(ROOT / "train.py"), f"hydra.run.dir={run_dir}", *overrides]
    env = {**os.environ, "MUJOCO_GL": "egl"}
    return subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)


def _digests(run_dir: Path) -> dict[str, str]:
    return {
        str(p.relative_to(run_dir)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(run_dir.rglob("*"))
        if p.is_file()
    }


def _rows(path: Path) -> list[dict]:
    with open(path) as f:
        return list(csv.DictReader(f))


def test_override_keys_and_the_merge_keep_the_runs_config():
    assert override_keys(["env=toy", "++eval.video=false", "hydra.run.dir=x"]) == ["env", "eval.video"]
    run = {
        "seed": 1,
        "total_frames": 300,
        "eval": {"every_frames": 100, "episodes": 2},
        "env": {"name": "toy"},
    }
    now = {
        "seed": 1,
        "total_frames": 500,
        "eval": {"every_frames": 50, "episodes": 10},
        "env": {"name": "ubongo"},
    }
    merged = resumed_config(run, now, ["total_frames", "eval.every_frames"])
    assert merged == {**run, "total_frames": 500, "eval": {"every_frames": 50, "episodes": 2}}
    assert run["eval"]["every_frames"] == 100  # the stored config is not modified
    with pytest.raises(ValueError, match=r"eval\.episodes \(run: 2, now: 10\), env\.name"):
        resumed_config(run, now, None)  # a direct call compares every key
    assert (
        resumed_config(run, {**now, "env": {"name": "toy"}}, ["env", "total_frames"])["total_frames"] == 500
    )


def test_resume_extends_a_finished_run_with_its_own_config_and_refuses_other_changes(tmp_path):
    first = _train_py(tmp_path, *TOY, "total_frames=300", "agent.updates_per_frame=0.25")
    assert first.returncode == 0, first.stderr[-3000:]
    before = _digests(tmp_path)
    rows_before = _rows(tmp_path / "metrics.csv")
    episodes_before = _rows(tmp_path / "episodes.csv")

    # train.py passes the same config and overrides (its usage errors: test_checkpoint_safety)
    changed = ["resume=true", "total_frames=400", "seed=3", "agent.lr=0.01"]
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose("config", overrides=changed)
    with pytest.raises(UsageError, match=r"seed \(run: 0, now: 3\).*agent\.lr"):
        train(cfg, tmp_path, overrides=changed)
    assert _digests(tmp_path) == before  # nothing in the run dir changed

    # without repeating the run's own overrides (env=toy, ...): the run's config, extended by 100 frames
    extended = _train_py(tmp_path, "resume=true", "total_frames=400")
    assert extended.returncode == 0, extended.stderr[-3000:]
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["frames"] == 400 and summary["config"]["env"]["name"] == "toy"
    assert summary["config"]["total_frames"] == 400 and summary["config"]["adaptation"]["name"] == "always"
    for name in (".hydra/config.yaml", ".hydra/overrides.yaml", ".hydra/hydra.yaml"):
        assert _digests(tmp_path)[name] == before[name], name  # the run's records are the first start's
    rows = _rows(tmp_path / "metrics.csv")
    assert rows[: len(rows_before)] == rows_before  # the history continues
    assert [int(float(r["frames"])) for r in rows[len(rows_before) :]] == [400]
    episodes = _rows(tmp_path / "episodes.csv")
    assert episodes[: len(episodes_before)] == episodes_before and len(episodes) > len(episodes_before)
    assert int(episodes[-1]["frames"]) <= 400 < int(episodes[-1]["frames"]) + 20


def test_an_extension_the_replay_buffer_cannot_hold_is_refused(tmp_path):
    conf = str(ROOT / "conf")
    with initialize_config_dir(config_dir=conf, version_base="1.3"):
        cfg = compose("config", overrides=[*TOY, "logger=none", "total_frames=200", "agent.buffer_size=200"])
        longer = compose(
            "config", overrides=[*TOY, "total_frames=300", "resume=true", "agent.buffer_size=200"]
        )
    train(cfg, tmp_path)
    with pytest.raises(ValueError, match=r"agent\.buffer_size: .*200 transitions.*total_frames \(300\)"):
        train(longer, tmp_path, overrides=["total_frames=300", "resume=true"])


def test_sigkill_during_a_checkpoint_write_leaves_the_previous_checkpoint(tmp_path):
    path = tmp_path / "checkpoint.pt"
    save_checkpoint(path, {"frames": 100, "weights": torch.arange(5.0)})
    # a second save killed half-way through writing the file
    script = f"""
import os, signal, torch
from torchrl_residual.training import checkpoint
def partial_save(obj, f, *args, **kwargs):
    if hasattr(f, "fileno"):  # the file on disk, not the in-memory payload
        f.write(b"PK" + bytes(1000)); f.flush()
        os.kill(os.getpid(), signal.SIGKILL)
    return real_save(obj, f, *args, **kwargs)
real_save, torch.save = torch.save, partial_save
checkpoint.save_checkpoint({str(path)!r}, {{"frames": 200, "weights": torch.zeros(5)}})
"""
    proc = subprocess.run(
        [sys.executable, "-c", script], cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    state = load_checkpoint(path)
    assert state["frames"] == 100 and torch.equal(state["weights"], torch.arange(5.0))


def test_a_truncated_or_damaged_checkpoint_is_refused_by_name(tmp_path):
    path = tmp_path / "checkpoint.pt"
    save_checkpoint(path, {"frames": 100, "weights": torch.randn(1000)})
    good = path.read_bytes()
    path.write_bytes(good[: len(good) // 2])
    with pytest.raises(ValueError, match="checkpoint.pt"):
        load_checkpoint(path)
    for where in (200, len(good) // 2, len(good) - 100):  # 16 bytes flipped in the header, data, directory
        damaged = bytearray(good)
        damaged[where : where + 16] = bytes(b ^ 0xFF for b in damaged[where : where + 16])
        path.write_bytes(bytes(damaged))
        with pytest.raises(ValueError, match="checkpoint.pt"):
            load_checkpoint(path)
    # a readable file whose payload no longer matches its digest
    payload = io.BytesIO()
    torch.save({"frames": 100}, payload)
    torch.save({"sha256": "0" * 64, "state": payload.getvalue()}, path)
    with pytest.raises(ValueError, match="checkpoint.pt' is damaged"):
        load_checkpoint(path)
