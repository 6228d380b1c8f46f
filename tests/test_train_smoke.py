"""Smoke, determinism and resume tests of the whole training run (``train.py`` / ``training.train``).

The fast ones run on the physics-free toy env (``env=toy``); the MuJoCo ones are marked ``slow``.
"""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

from torchrl_residual.training import EVAL_KEYS, train
from torchrl_residual.training.loop import PHASES

ROOT = Path(__file__).resolve().parents[1]
CONF = str(ROOT / "conf")
ADAPTATIONS = ["nominal", "always", "variance", "distance", "time", "delayed"]
# toy: 20-step episodes, phase over 15 steps; gates tuned so each opens inside a toy episode
TOY = [
    "env=toy",
    "logger=none",
    "progress=false",
    "residual.nominal_steps=15",
    "adaptation.gate.eps=1",
    "collector.frames_per_batch=50",
    "eval.episodes=2",
    "eval.every_frames=100",
    "checkpoint.every_frames=0",
]
TOY_GATES = {
    "variance": ["adaptation.gate.eps=0.02"],
    "distance": ["adaptation.gate.threshold=0.05"],
    "time": ["adaptation.gate.settling_steps=15"],
    "delayed": ["adaptation.gate.start_step=5"],
}


def _cfg(*overrides):
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        return compose("config", overrides=list(overrides))


def _toy(adaptation, *extra):
    base = [o for o in TOY if not o.startswith("adaptation.gate")]
    return _cfg(f"adaptation={adaptation}", *base, *TOY_GATES.get(adaptation, []), *extra)


def _rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def _check_outputs(run_dir: Path, summary: dict, frames: int):
    on_disk = json.loads((run_dir / "summary.json").read_text())
    for key in (*EVAL_KEYS, "frames", "wall_clock_s", "config", "adaptation", "seed", "num_basis"):
        assert key in on_disk, key
    assert on_disk["frames"] == frames
    assert 0.0 <= on_disk["eval/success_rate"] <= 1.0
    assert 1 <= on_disk["eval/steps_to_success"] <= 20  # toy episodes: 20 steps
    assert on_disk["eval/return"] == pytest.approx(summary["eval/return"])
    rows = _rows(run_dir / "metrics.csv")
    assert int(float(rows[0]["frames"])) == 0 and int(float(rows[-1]["frames"])) == frames
    assert (run_dir / "learning_curves.png").stat().st_size > 1000
    # the run's wall seconds split by phase: every phase reported, the in-loop ones within the loop's time
    phases = {p: on_disk[f"time/{p}_s"] for p in PHASES}
    assert all(v >= 0.0 for v in phases.values()), phases
    inside = ("build", "collect", "learn", "eval", "checkpoint")
    assert sum(phases[p] for p in inside) <= on_disk["wall_clock_s"] + 1e-6
    assert phases["eval"] == pytest.approx(on_disk.get("eval_wall_clock_s", phases["eval"]))
    return on_disk, rows


def test_fast_smoke_always_on_toy(tmp_path):
    summary = train(_toy("always", "total_frames=200", "agent=sac"), tmp_path)
    on_disk, rows = _check_outputs(tmp_path, summary, 200)
    assert on_disk["updates"] == 100  # 100 random frames first, then one update per frame
    assert on_disk["config"]["adaptation"]["name"] == "always"
    for key in ("train/loss_actor", "train/loss_qvalue", "train/alpha", "train/beta_mean"):
        assert rows[-1][key] not in ("", None), key
    assert float(rows[-1]["train/beta_mean"]) == 1.0  # the always-on gate
    episodes = _rows(tmp_path / "episodes.csv")  # one row per training episode
    assert len(episodes) == on_disk["episodes"] >= 10  # toy episodes: at most 20 steps, 200 frames
    ends = [int(e["frames"]) for e in episodes]
    assert ends == [sum(int(e["steps"]) for e in episodes[: i + 1]) for i in range(len(episodes))]
    assert all(1 <= int(e["steps"]) <= 20 and float(e["beta_mean"]) == 1.0 for e in episodes)
    assert all(float(e["success"]) == (int(e["steps"]) < 20) for e in episodes[:-1])
    successes = [float(e["success"]) for e in episodes]
    assert on_disk["train/success_last20"] == pytest.approx(sum(successes) / len(successes))


def test_fast_smoke_nominal_evaluates_without_learning(tmp_path):
    summary = train(_toy("nominal", "total_frames=150"), tmp_path)
    on_disk, rows = _check_outputs(tmp_path, summary, 0)  # it collects nothing
    assert "updates" not in on_disk and on_disk["episodes"] == 0 and not (tmp_path / "checkpoint.pt").exists()
    assert [int(r["frames"]) for r in rows] == [0]  # one evaluation: the paper's flat red line


@pytest.mark.slow
@pytest.mark.parametrize("adaptation", ["variance", "distance", "time", "delayed"])
def test_smoke_every_adaptation_on_toy(tmp_path, adaptation):
    summary = train(_toy(adaptation, "total_frames=150"), tmp_path)
    on_disk, rows = _check_outputs(tmp_path, summary, 150)
    # the default's one update per four frames, from the batch that fills the replay's first batch (100):
    # round(50 x 0.25) = 12 for each of the two batches of 50 frames
    assert on_disk["updates"] == 2 * 12


def test_same_seed_same_evaluations(tmp_path):
    fewer = "agent.updates_per_frame=0.25"  # the same comparison, cheaper
    a = train(_toy("always", "total_frames=150", "seed=3", fewer), tmp_path / "a")
    b = train(_toy("always", "total_frames=150", "seed=3", fewer), tmp_path / "b")
    ra, rb = _rows(tmp_path / "a" / "metrics.csv"), _rows(tmp_path / "b" / "metrics.csv")
    assert len(ra) == 3  # frames 0, 100, 150
    assert [r["eval/return"] for r in ra] == [r["eval/return"] for r in rb]
    assert [r["train/loss_qvalue"] for r in ra] == [r["train/loss_qvalue"] for r in rb]
    assert a["eval/return"] == b["eval/return"]
    assert ra[-1]["train/loss_qvalue"] not in ("", None)  # it did learn between the evaluations


def _run_train_py(run_dir: Path, *overrides, **kw):
    cmd = [sys.executable, str(ROOT / "train.py"), f"hydra.run.dir={run_dir}", *overrides]
    env = {**os.environ, "MUJOCO_GL": "egl", "WANDB_MODE": "offline", "WANDB_SILENT": "true"}
    return subprocess.Popen(
        cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, **kw
    )


@pytest.mark.slow
def test_resume_after_sigkill(tmp_path):
    """Kill a run with SIGKILL after its first checkpoint, resume it, and it reaches the end."""
    overrides = [o for o in TOY if not o.startswith(("checkpoint", "adaptation.gate"))]
    overrides += ["adaptation=always", "total_frames=1000", "checkpoint.every_frames=200"]
    proc = _run_train_py(tmp_path, *overrides)
    ckpt = tmp_path / "checkpoint.pt"
    deadline = time.time() + 300
    while not ckpt.exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.2)
    assert ckpt.exists(), proc.communicate()[0][-3000:]
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not (tmp_path / "summary.json").exists()  # killed before the end
    resumed = _run_train_py(tmp_path, *overrides, "resume=true")
    out, _ = resumed.communicate(timeout=600)
    assert resumed.returncode == 0, out[-3000:]
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["frames"] == 1000
    rows = _rows(tmp_path / "metrics.csv")
    frames = [int(float(r["frames"])) for r in rows]
    assert frames == sorted(frames) and frames[0] == 0 and frames[-1] == 1000
    assert len(set(frames)) == len(frames)  # the history continued, no point repeated
    # no random frames: round(50 x 0.25) = 12 updates per collected batch of 50 frames from the one that
    # fills a replay batch (100), across the restart: 19 batches
    assert summary["updates"] == 19 * 12


@pytest.mark.slow
@pytest.mark.parametrize("adaptation", ADAPTATIONS)
def test_train_py_ubongo_tiny_budget(tmp_path, adaptation):
    proc = _run_train_py(
        tmp_path,
        f"adaptation={adaptation}",
        "logger=csv",
        "total_frames=150",
        "eval.episodes=1",
        "eval.every_frames=150",
        "checkpoint.every_frames=0",
        "progress=false",
        "eval.video=false",
    )
    out, _ = proc.communicate(timeout=900)
    assert proc.returncode == 0, out[-3000:]
    summary = json.loads((tmp_path / "summary.json").read_text())
    for key in (*EVAL_KEYS, "frames", "wall_clock_s", "config"):
        assert key in summary, key
    assert summary["frames"] == (0 if adaptation == "nominal" else 150)
    assert 1 <= summary["eval/steps_to_success"] <= 100


def test_scripted_cli_re_evaluates_a_run_checkpoint_exactly(tmp_path, capsys):
    from torchrl_residual.diagnostics.scripted import main

    # a key added with "+" (as the robustness variants add env.config.effects): the run's own config holds it
    summary = train(
        _toy("always", "total_frames=300", "checkpoint.every_frames=300", "+env.config.bias=[0.004,0,0]",
             "agent.updates_per_frame=0.25"),  # fmt: skip
        tmp_path,
    )
    # the default run logs to W&B: its logger keys must not break the re-evaluation (which logs nothing)
    on_disk = json.loads((tmp_path / "summary.json").read_text())
    on_disk["config"]["logger"] = {"backend": "wandb", "mode": "offline", "project": "torchrl-residual"}
    (tmp_path / "summary.json").write_text(json.dumps(on_disk))
    out = main(["--policy", "checkpoint", "--run", str(tmp_path), "--episodes", "2"])
    assert out["eval/success_rate"] == pytest.approx(summary["eval/success_rate"])
    assert out["eval/return"] == pytest.approx(summary["eval/return"], abs=1e-4)  # printed to 4 decimals
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1]) == out
    with pytest.raises(SystemExit):  # an argparse error naming the missing file, not a traceback
        main(["--policy", "checkpoint", "--run", str(tmp_path / "missing"), "--episodes", "1"])
    assert "summary.json" in capsys.readouterr().err
    (tmp_path / "checkpoint.pt").unlink()
    with pytest.raises(SystemExit):
        main(["--policy", "checkpoint", "--run", str(tmp_path), "--episodes", "1"])
    assert "checkpoint.pt" in capsys.readouterr().err


def test_the_final_policy_is_measured_on_new_starts_with_its_binomial_spread(tmp_path, capsys):
    from torchrl_residual.diagnostics.scripted import main

    overrides = ("total_frames=200", "checkpoint.every_frames=200", "eval.new_starts=7", "eval.new_seed=11",
                 "agent.updates_per_frame=0.25")  # fmt: skip
    summary = train(_toy("always", *overrides), tmp_path)
    assert summary["new/episodes"] == 7 and summary["new/seed"] == 11
    p = summary["new/success_rate"]
    assert p * 7 == pytest.approx(round(p * 7))  # a count of the 7 episodes
    assert summary["new/success_std"] == pytest.approx((p * (1 - p) / 7) ** 0.5)
    # the same starts, re-evaluated from the checkpoint, give the same rate
    out = main(["--policy", "checkpoint", "--run", str(tmp_path), "--episodes", "7", "eval.seed=11"])
    assert out["eval/success_rate"] == pytest.approx(p)
    none = train(_toy("always", "total_frames=100", "eval.new_starts=0"), tmp_path / "none")
    assert not any(k.startswith("new/") for k in none)


if __name__ == "__main__":
    pytest.main([__file__, "-q"])


@pytest.mark.parametrize("adaptation", ["always", "variance", "distance", "time", "delayed"])
def test_the_directional_learner_trains_under_every_adaptation(tmp_path, adaptation):
    # fewer refit steps than the default 50: the targets and the offset fit are what is checked; the toy's
    # known response (75 % two steps after a step): an estimate waits for 100 gated steps (5 episodes)
    known = ("agent.target.lead=2", "agent.target.response=[0.75,0.75,0.75,0.75,0.75,0.75]")
    summary = train(_toy(adaptation, "agent=directional", "agent.updates_per_episode=20", "total_frames=100",
                         *known), tmp_path)  # fmt: skip
    rows = _rows(tmp_path / "metrics.csv")
    assert summary["frames"] == 100 and summary["episodes"] >= 5  # 20-step episodes or shorter
    stored = float(rows[-1]["train/stored_targets"])  # the gated steps of the finished episodes
    assert 0 < stored <= 100
    assert abs(float(rows[-1]["train/offset_x_mm"])) < 0.5  # the toy observes its interest pose truly


def test_train_py_prints_the_run_dir_and_its_result(tmp_path):
    """train.py's last line: where the run is and what it reached, the numbers of its summary.json."""
    proc = _run_train_py(
        tmp_path, *TOY, "total_frames=100", "eval.every_frames=100", "checkpoint.every_frames=0",
        "agent.updates_per_frame=0.25",
    )
    out, _ = proc.communicate(timeout=600)
    assert proc.returncode == 0, out[-3000:]
    summary = json.loads((tmp_path / "summary.json").read_text())
    last = out.strip().splitlines()[-1]
    assert last.startswith(f"{tmp_path}: final eval success {summary['eval/success_rate']:.2f} ")
    assert f"{summary['frames']} frames in " in last
