"""Checkpoints load weights-only: a crafted pickle is refused without running, resume stays exact, and the
user's files (demonstrations, run dir, checkpoint) fail as usage errors, not tracebacks."""

from __future__ import annotations

import csv
import hashlib
import importlib.util
import io
import os
import random
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from test_resume import TOY  # the toy run of the resume tests

from torchrl_residual.training import train
from torchrl_residual.training.checkpoint import (
    CHECKPOINT_FORMAT,
    load_checkpoint,
    numpy_state_from_plain,
    numpy_state_to_plain,
    rng_state,
    save_checkpoint,
    set_rng_state,
    tensordict_from_plain,
    tensordict_to_plain,
)
from torchrl_residual.training.validation import UsageError

ROOT = Path(__file__).resolve().parents[1]


class _Payload:
    """Unpickling this runs ``os.system("touch <marker>")``."""

    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


def _record(state_bytes: bytes, with_format: bool = True) -> dict:
    record = {"sha256": hashlib.sha256(state_bytes).hexdigest(), "state": state_bytes}
    return {"format": CHECKPOINT_FORMAT, **record} if with_format else record


def _crafted(kind: str, marker: Path) -> bytes:
    """A checkpoint file whose unpickling would touch ``marker``: the payload as the whole file, inside a
    current record (with its valid SHA-256), or inside an earlier-format record."""
    out = io.BytesIO()
    if kind == "bare":
        torch.save({"frames": 0, "payload": _Payload(marker)}, out)
        return out.getvalue()
    inner = io.BytesIO()
    torch.save({"frames": 100, "payload": _Payload(marker)}, inner)
    torch.save(_record(inner.getvalue(), with_format=kind == "record"), out)
    return out.getvalue()


def _cfg(*overrides):
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        return compose("config", overrides=list(overrides))


def _run(*cmd, cwd=ROOT) -> subprocess.CompletedProcess:
    env = {**os.environ, "MUJOCO_GL": "egl"}
    return subprocess.run([sys.executable, *map(str, cmd)], cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=600)  # fmt: skip


@pytest.mark.parametrize("kind, message", [
    ("bare", "holds objects other than tensors and plain containers"),
    ("record", "holds objects other than tensors and plain containers"),
    ("old", "earlier format"),
])  # fmt: skip
def test_a_crafted_checkpoint_is_refused_without_running_its_payload(tmp_path, kind, message):
    marker = tmp_path / "pwned"
    path = tmp_path / "checkpoint.pt"
    path.write_bytes(_crafted(kind, marker))
    with pytest.raises(ValueError, match=message) as err:
        load_checkpoint(path)
    assert "checkpoint.pt" in str(err.value)
    assert not marker.exists()
    if kind == "old":  # how to go on
        assert "Rerun the run" in str(err.value) and "convert_checkpoint.py" in str(err.value)


def test_train_py_resume_and_the_diagnostics_refuse_a_crafted_checkpoint(tmp_path):
    run = tmp_path / "run"
    train(_cfg(*TOY, "total_frames=100", "eval.video=false", "agent.updates_per_frame=0.25"), run)
    marker = tmp_path / "pwned"
    # every kind is refused by the loader with a ValueError (the test above); resume turns it into a usage
    # error, which train.py prints without a traceback
    (run / "checkpoint.pt").write_bytes(_crafted("old", marker))
    with pytest.raises(UsageError, match=r"^resume: .*checkpoint\.pt.*earlier format"):
        train(_cfg("resume=true", "total_frames=200"), run, overrides=["resume=true", "total_frames=200"])
    (run / "checkpoint.pt").write_bytes(_crafted("bare", marker))
    resumed = _run(ROOT / "train.py", f"hydra.run.dir={run}", "resume=true", "total_frames=200")
    assert resumed.returncode == 2, resumed.stderr[-3000:]
    assert resumed.stderr.startswith("train.py: error: resume:") and "checkpoint.pt" in resumed.stderr
    assert "Traceback" not in resumed.stderr and not marker.exists()
    scripted = _run("-m", "torchrl_residual.diagnostics.scripted", "--policy", "checkpoint", "--run", run,
                    "--episodes", "1")  # fmt: skip
    assert scripted.returncode == 2 and "checkpoint.pt" in scripted.stderr, scripted.stderr[-3000:]
    assert "Traceback" not in scripted.stderr and not marker.exists()


def _rows(path: Path) -> list[dict]:
    with open(path) as f:
        return list(csv.DictReader(f))


@pytest.mark.parametrize("agent, updates", [
    ("sac", "agent.updates_per_frame=0.25"), ("directional", "agent.updates_per_episode=20"),
])  # fmt: skip
def test_a_resumed_and_extended_run_equals_the_uninterrupted_one(tmp_path, agent, updates):
    # 20-step episodes (no early termination): the checkpoint at 200 frames falls between two episodes;
    # fewer updates than the defaults: the state to restore is the same, the run cheaper
    toy = [*TOY, "logger=none", f"agent={agent}", updates, "env.config.goal_tolerance=0"]
    train(_cfg(*toy, "total_frames=400"), tmp_path / "whole")
    train(_cfg(*toy, "total_frames=200"), tmp_path / "parts")
    state = load_checkpoint(tmp_path / "parts" / "checkpoint.pt")
    assert state["frames"] == 200
    train(_cfg(*toy, "total_frames=400", "resume=true"), tmp_path / "parts", overrides=["total_frames=400"])
    for name in ("metrics.csv", "episodes.csv"):
        whole, parts = _rows(tmp_path / "whole" / name), _rows(tmp_path / "parts" / name)
        assert len(whole) > 3 and parts == whole, name


def test_rng_states_and_tensordicts_round_trip_through_weights_only_types(tmp_path):
    torch.manual_seed(3), np.random.seed(4), random.seed(5)
    np.random.normal()  # a cached Gaussian in NumPy's state
    state = rng_state()
    expected = (torch.rand(3), np.random.rand(3), random.random(), np.random.normal())
    path = save_checkpoint(tmp_path / "checkpoint.pt", {"frames": 1, "rng": state})
    set_rng_state(load_checkpoint(path)["rng"])
    again = (torch.rand(3), np.random.rand(3), random.random(), np.random.normal())
    assert torch.equal(expected[0], again[0]) and np.array_equal(expected[1], again[1])
    assert expected[2:] == again[2:]
    gen = np.random.RandomState(7)
    restored = np.random.RandomState(0)
    restored.set_state(numpy_state_from_plain(numpy_state_to_plain(gen.get_state())))
    assert np.array_equal(gen.rand(5), restored.rand(5))

    from tensordict import TensorDict

    data = {"a": torch.arange(6.0).reshape(3, 2), "next": {"b": torch.ones(3, dtype=torch.bool)}}
    td = TensorDict(data, batch_size=[3])
    back = tensordict_from_plain(load_checkpoint(
        save_checkpoint(tmp_path / "td.pt", {"frames": 0, "td": tensordict_to_plain(td)}))["td"])  # fmt: skip
    assert back.batch_size == td.batch_size and (back == td).all()


def test_a_state_that_weights_only_loading_refuses_is_not_written(tmp_path):
    path = tmp_path / "checkpoint.pt"
    with pytest.raises(ValueError, match="weights-only"):
        save_checkpoint(path, {"frames": 0, "rng": np.random.get_state()})  # an ndarray inside
    assert not path.exists() and list(tmp_path.iterdir()) == []


def test_an_earlier_format_checkpoint_converts_with_the_trusted_script_and_resumes(tmp_path):
    toy = [*TOY, "logger=none", "agent=directional", "agent.updates_per_episode=20", "eval.video=false"]
    train(_cfg(*toy, "total_frames=200"), tmp_path)
    path = tmp_path / "checkpoint.pt"
    state = load_checkpoint(path)
    # the earlier format: NumPy's and Python's RNG tuples, TensorDicts pickled whole, no "format" key
    state["rng"]["numpy"] = numpy_state_from_plain(state["rng"]["numpy"])
    py = state["rng"]["python"]
    state["rng"]["python"] = (py["version"], tuple(py["state"]), py["gauss"])
    targets = state["learner"]["targets"]
    targets["episodes"] = [tensordict_from_plain(p) for p in targets["episodes"]]
    targets["raw"] = [tensordict_from_plain(p) for p in targets["raw"]]
    inner, out = io.BytesIO(), io.BytesIO()
    torch.save(state, inner)
    torch.save(_record(inner.getvalue(), with_format=False), out)
    path.write_bytes(out.getvalue())
    with pytest.raises(ValueError, match="earlier format"):
        load_checkpoint(path)
    script_path = ROOT / "docs" / "examples" / "convert_checkpoint.py"
    spec = importlib.util.spec_from_file_location("convert_checkpoint", script_path)
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    script.main([str(path)])  # as `python docs/examples/convert_checkpoint.py <path>` does
    assert (tmp_path / "checkpoint.pt.old").exists()
    summary = train(_cfg(*toy, "total_frames=300", "resume=true"), tmp_path, overrides=["total_frames=300"])
    assert summary["frames"] == 300 and summary["episodes"] > state["episodes"]


def test_nothing_in_the_package_unpickles_beyond_weights_only():
    package = ROOT / "torchrl_residual"
    offenders = [p.name for p in package.rglob("*.py") if "weights_only=False" in p.read_text()]
    assert offenders == []


def test_train_py_turns_bad_demonstrations_into_usage_errors(tmp_path):
    one = tmp_path / "one_csv"
    one.mkdir()
    from torchrl_residual.demos import DEFAULT_DEMOS, load_demonstrations, write_csv_demonstration

    write_csv_demonstration(load_demonstrations(DEFAULT_DEMOS)[0], one / "demo_0.csv")
    missing = tmp_path / "missing"
    out = _run(ROOT / "train.py", f"hydra.run.dir={tmp_path / 'run'}", "env=toy", f"demos={missing}",
               "logger=none", "progress=false")  # fmt: skip
    assert out.returncode == 2, out.stderr[-3000:]
    assert out.stderr.startswith("train.py: error: demos: ") and "no such file or directory" in out.stderr
    assert "Traceback" not in out.stderr
    # a file that fails the validation: the same usage error (train.py prints it as above)
    with pytest.raises(UsageError, match=r"^demos: .*at least 2"):
        train(_cfg("env=toy", f"demos={one}", "logger=none", "progress=false"), tmp_path / "run2")
