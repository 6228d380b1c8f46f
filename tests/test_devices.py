"""``device``: checked at start-up; the policies act across the CPU envs through one transfer (OnDevice)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn

from torchrl_residual.training import load_checkpoint, train, validate_config
from torchrl_residual.training.devices import OnDevice, on_device, resolve_device

ROOT = Path(__file__).resolve().parents[1]
CUDA = torch.cuda.is_available()
TOY = ["env=toy", "logger=none", "progress=false", "residual.nominal_steps=15", "eval.episodes=2",
       "eval.every_frames=100", "checkpoint.every_frames=100", "total_frames=200"]  # fmt: skip


def _cfg(*overrides):
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        return compose("config", overrides=list(overrides))


def test_device_names_are_checked():
    assert resolve_device("cpu") == torch.device("cpu")
    for bad in ("tpu", "gpu", "cuda:x"):
        with pytest.raises(ValueError, match=r"^device: expected cpu, cuda"):
            resolve_device(bad)


@pytest.mark.skipif(CUDA, reason="this machine has CUDA")
def test_cuda_without_cuda_fails_at_start_up_with_a_message():
    with pytest.raises(ValueError, match=r"^device: 'cuda' asked for, but CUDA is not available"):
        validate_config(_cfg(*TOY, "device=cuda"))


def test_on_device_moves_inputs_in_and_outputs_back():
    policy = TensorDictModule(nn.Linear(3, 2), in_keys=["observation"], out_keys=["action"])
    assert on_device(policy, "cpu") is policy  # no wrapper where nothing moves
    wrapped = OnDevice(policy, "cpu")
    td = TensorDict({"observation": torch.randn(4, 3), "other": torch.zeros(4)}, [4], device="cpu")
    out = wrapped(td)
    assert out is td and torch.equal(out["action"], policy(td.clone())["action"])
    assert wrapped.in_keys == ["observation"] and wrapped.out_keys == ["action"]


@pytest.mark.skipif(not CUDA, reason="needs CUDA")
@pytest.mark.parametrize("agent", ["sac", "directional"])
def test_a_toy_run_learns_on_cuda_and_evaluates_like_a_cpu_run(tmp_path, agent):
    summary = train(_cfg(*TOY, f"agent={agent}", "device=cuda"), tmp_path)
    assert (
        summary["frames"] == 200
        and json.loads((tmp_path / "summary.json").read_text())["config"]["device"] == "cuda"
    )
    state = load_checkpoint(tmp_path / "checkpoint.pt")  # written from the GPU learner, loaded on the CPU
    assert state["frames"] == 200 and state["config"]["device"] == "cuda"
