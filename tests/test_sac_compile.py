"""The compiled SAC update (``agent.compile=true``) against the eager one."""

from __future__ import annotations

import pytest
import torch
from torchrl.data import Bounded

from torchrl_residual.training import SACConfig, SACLearner

pytestmark = pytest.mark.slow  # compiling the loss takes 18-53 s on the CPU


def _batch(n: int = 100):
    from tensordict import TensorDict

    g = torch.Generator().manual_seed(1)
    return TensorDict(
        {
            "observation": torch.randn(n, 8, generator=g),
            "action": torch.rand(n, 6, generator=g) * 2 - 1,
            "next": {
                "observation": torch.randn(n, 8, generator=g),
                "reward": torch.randn(n, 1, generator=g),
                "done": torch.zeros(n, 1, dtype=torch.bool),
                "terminated": torch.zeros(n, 1, dtype=torch.bool),
            },
        },
        [n],
    )


def test_compiled_updates_equal_the_eager_ones_to_rounding(monkeypatch):
    import torch._inductor.config as inductor

    monkeypatch.setattr(inductor, "fallback_random", True)  # the eager random draws, to compare with
    spec = Bounded(-1.0, 1.0, shape=(6,))
    learners = []
    for compile in (False, True):
        torch.manual_seed(0)
        learners.append(SACLearner(SACConfig(compile=compile, buffer_size=100), 8, spec))
    eager, compiled = learners
    batch = _batch()
    for step in range(3):
        outs = []
        for learner in (eager, compiled):
            torch.manual_seed(100 + step)  # the same actions sampled in both losses
            outs.append(learner.update(batch.clone()))
        for key in ("loss_actor", "loss_qvalue", "loss_alpha"):
            assert float(outs[1][key]) == pytest.approx(float(outs[0][key]), rel=1e-4, abs=1e-6), (step, key)
    for (name, a), (_, b) in zip(eager.loss.named_parameters(), compiled.loss.named_parameters()):
        assert torch.allclose(a, b, rtol=1e-4, atol=1e-6), name
    assert compiled.updates == 3
