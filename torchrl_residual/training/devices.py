"""Where the learning runs: ``device`` for networks, losses, replay and updates; MuJoCo stays on the CPU.

The simulator steps on the host, so the envs, the collected batches and the evaluation rollouts live on the
CPU. The learner's modules, its replay storage and its updates live on ``device``. The one crossing from
env to policy and back is :class:`OnDevice`, which wraps the acting policies the collector and the
evaluation run; the learner moves the batches it learns from (``learn``) itself.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

__all__ = ["resolve_device", "OnDevice", "on_device"]


def resolve_device(name: str) -> torch.device:
    """The ``torch.device`` of a config's ``device`` (``cpu``, ``cuda``, ``cuda:1``, ``mps``).

    Raises:
        ValueError: naming ``device`` if the name is not a device, or the device is not available here.

    Examples:
        >>> resolve_device("cpu")
        device(type='cpu')
    """
    try:
        device = torch.device(name)
    except (RuntimeError, TypeError) as err:
        raise ValueError(f"device: expected cpu, cuda, cuda:N or mps, got {name!r}") from err
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(
                f"device: {name!r} asked for, but CUDA is not available here (torch {torch.__version__}, "
                f"built with CUDA {torch.version.cuda}); use device=cpu"
            )
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise ValueError(
                f"device: {name!r} asked for, but this machine has {torch.cuda.device_count()} GPU(s)"
            )
    elif device.type == "mps":
        if not torch.backends.mps.is_available():
            raise ValueError(f"device: {name!r} asked for, but MPS is not available here; use device=cpu")
    elif device.type != "cpu":
        raise ValueError(f"device: expected cpu, cuda, cuda:N or mps, got {name!r}")
    return device


class OnDevice(TensorDictModuleBase):
    """A policy on ``device`` acting in an env on another device: inputs go in, outputs come back.

    Reads ``policy.in_keys`` from the env's tensordict, runs ``policy`` on ``device`` and writes
    ``policy.out_keys`` back on the tensordict's own device.
    """

    def __init__(self, policy: TensorDictModuleBase, device: torch.device):
        super().__init__()
        self.policy, self.device = policy, torch.device(device)
        self.in_keys, self.out_keys = list(policy.in_keys), list(policy.out_keys)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        home = tensordict.device if tensordict.device is not None else torch.device("cpu")
        out = self.policy(tensordict.select(*self.in_keys, strict=False).to(self.device))
        return tensordict.update(out.select(*self.out_keys, strict=False).to(home))


def on_device(policy: TensorDictModuleBase, device: torch.device) -> TensorDictModuleBase:
    """``policy`` itself on the CPU, else :class:`OnDevice` around it."""
    return policy if torch.device(device).type == "cpu" else OnDevice(policy, device)
