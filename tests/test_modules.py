"""TensorModule against TensorDictModule: the same outputs, and the same SAC updates bit for bit."""

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.data import Bounded

import torchrl_residual.training.sac as sac
from torchrl_residual.training import SACConfig, SACLearner
from torchrl_residual.training.modules import TensorModule


class _Split(torch.nn.Module):
    def forward(self, x):
        return x * 2.0, x.sum(-1, keepdim=True)


def _td():
    return TensorDict(observation=torch.arange(12.0).reshape(4, 3), batch_size=[4])


def test_outputs_equal_tensordictmodule_for_every_write_mode():
    for kwargs in ({}, {"inplace": False}, {"inplace": "empty"}):
        fast = TensorModule(_Split(), ["observation"], ["double", ("nested", "sum")], **kwargs)
        plain = TensorDictModule(_Split(), ["observation"], ["double", ("nested", "sum")], **kwargs)
        a, b = fast(_td()), plain(_td())
        assert set(a.keys(True, True)) == set(b.keys(True, True))
        assert (a == b).all()
    inplace = _td()
    assert TensorModule(_Split(), ["observation"], ["double", "_"])(inplace) is inplace
    assert set(inplace.keys()) == {"observation", "double"}  # "_" is not written
    out = TensorDict()
    TensorModule(_Split(), ["observation"], ["double", "s"])(_td(), tensordict_out=out)
    assert set(out.keys()) == {"double", "s"}


def test_output_count_mismatch_raises_as_tensordictmodule():
    with pytest.raises(RuntimeError, match="more tensors"):
        TensorModule(_Split(), ["observation"], ["double"])(_td())


def _batch(seed):
    g = torch.Generator().manual_seed(seed)
    return TensorDict(
        {
            "observation": torch.randn(32, 7, generator=g),
            "action": torch.rand(32, 6, generator=g) * 2 - 1,
            "next": {
                "observation": torch.randn(32, 7, generator=g),
                "reward": torch.randn(32, 1, generator=g),
                "done": torch.zeros(32, 1, dtype=torch.bool),
                "terminated": torch.zeros(32, 1, dtype=torch.bool),
            },
        },
        [32],
    )


def _learner_after_updates(updates: int) -> SACLearner:
    torch.manual_seed(0)
    learner = SACLearner(SACConfig(batch_size=32, buffer_size=100), 7, Bounded(-1.0, 1.0, shape=(6,)))
    for i in range(updates):
        learner.update(_batch(i))
    return learner


def test_sac_updates_equal_those_with_tensordictmodule(monkeypatch):
    fast = _learner_after_updates(5)
    monkeypatch.setattr(sac, "TensorModule", TensorDictModule)
    plain = _learner_after_updates(5)
    assert type(plain.qvalue) is TensorDictModule and type(fast.qvalue) is TensorModule
    fast_state, plain_state = fast.loss.state_dict(), plain.loss.state_dict()
    assert fast_state.keys() == plain_state.keys()
    for key in fast_state:
        assert torch.equal(fast_state[key], plain_state[key]), key


def test_foreach_soft_update_equals_torchrls_soft_update_bit_for_bit():
    from torchrl.objectives import SoftUpdate

    spec = Bounded(-1.0, 1.0, shape=(6,))
    losses = []
    for _ in range(2):
        torch.manual_seed(0)
        losses.append(sac.make_loss(SACConfig(), *sac.make_sac_modules(SACConfig(), 8, spec))[0])
    plain, fast = SoftUpdate(losses[0], tau=0.005), sac.ForeachSoftUpdate(losses[1], tau=0.005)
    for step in range(3):
        for loss in losses:  # the same move of the critics, away from their targets
            torch.manual_seed(10 + step)
            with torch.no_grad():
                for p in loss.qvalue_network_params.values(True, True):
                    p.add_(torch.randn_like(p))
        plain.step()
        fast.step()
    targets = [dict(loss.target_qvalue_network_params.items(True, True)) for loss in losses]
    assert targets[0].keys() == targets[1].keys() and len(targets[0]) == 6  # 3 layers, 2 critics stacked
    for key, value in targets[0].items():
        assert torch.equal(value, targets[1][key]), key
    source = dict(losses[0].qvalue_network_params.items(True, True))
    assert not any(torch.equal(v, source[k]) for k, v in targets[0].items())  # the targets lag their sources
