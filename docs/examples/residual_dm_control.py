"""The residual transforms on a dm_control suite task, with a nominal controller you write yourself.

``point_mass/easy``: a point mass on a plane is to reach the origin. The nominal is a hand-tuned PD law on
the observed position and velocity, ``a_nom = clip(-kp p - kd v)``, wrapped as a ``TensorDictModule`` in
:class:`~torchrl_residual.transforms.NominalPolicy`. A :class:`~torchrl_residual.transforms.DelayedGate`
lets the residual act once the nominal has brought the mass near the goal (``beta = 1`` from step 50), and
:class:`~torchrl_residual.transforms.ResidualAction` composes ``a = alpha a_nom + beta s a_res``. The env is
TorchRL's ``DMControlEnv``; the stack casts its float64 specs to float32 (``DoubleToFloat``). Run:

    python docs/examples/residual_dm_control.py

It prints the return (dm_control's reward: 1 within the target, a smooth tolerance outside) and the final
distance for no control at all, for the nominal with a zero residual, and for the gated stack with random
residuals.
"""

from __future__ import annotations

import torch
from tensordict.nn import TensorDictModule
from torchrl.envs import DMControlEnv
from torchrl.envs.utils import check_env_specs

from torchrl_residual.transforms import DelayedGate, NominalPolicy, ResidualAction, make_residual_env


class PointMassPD(torch.nn.Module):
    """``a = clip(-kp p - kd v, -1, 1)`` on the point mass's position and velocity ``[*B, 2]``."""

    def __init__(self, kp: float = 5.0, kd: float = 1.5):
        super().__init__()
        self.kp, self.kd = kp, kd

    def forward(self, position: torch.Tensor, velocity: torch.Tensor) -> torch.Tensor:
        return (-self.kp * position - self.kd * velocity).clamp(-1.0, 1.0)  # [*B, 2]


def nominal() -> NominalPolicy:
    """The PD law reading the env's keys and writing ``nominal_action``."""
    module = TensorDictModule(PointMassPD(), in_keys=["position", "velocity"], out_keys=["nominal_action"])
    return NominalPolicy(module, out_key="nominal_action")


def make_base(seed: int = 0) -> DMControlEnv:
    env = DMControlEnv("point_mass", "easy")
    env.set_seed(seed)
    return env


def make_env(start_step: int = 50, scale: float = 0.5, seed: int = 0):
    """The residual env on ``point_mass/easy``: ``observation = [position, velocity]`` (the env's own
    vectors), the agent's action a residual in ``[-1, 1]^2`` scaled by ``scale``."""
    env = make_residual_env(
        make_base(), nominal(), DelayedGate(start_step), ResidualAction(scale=scale), max_steps=200
    )
    env.set_seed(seed)
    return env


def _summary(rollout) -> dict[str, float]:
    return {
        "return": float(rollout["next", "reward"].sum()),
        "final |p|": float(rollout["next", "position"][-1].norm()),
    }


def main(steps: int = 200) -> dict[str, dict]:
    base = make_base()
    zero = torch.zeros(base.action_spec.shape, dtype=base.action_spec.dtype)
    results = {"no control": _summary(base.rollout(steps, lambda td: td.set("action", zero)))}
    env = make_env()
    zero_residual = torch.zeros(env.full_action_spec_unbatched["action"].shape)
    rollout = env.rollout(steps, lambda td: td.set("action", zero_residual))
    results["nominal (zero residual)"] = {**_summary(rollout), "beta": rollout["beta"].reshape(-1).tolist()}
    results["gated, random residuals"] = _summary(env.rollout(steps))  # the action spec's random residuals
    for name, r in results.items():
        print(f"{name}: return {r['return']:.1f}, final distance {r['final |p|']:.3f} m")
    return results


if __name__ == "__main__":
    check_env_specs(make_env())
    main()
