"""Reusing the residual transforms on a TorchRL env that is not ours: the pendulum swing-up.

A hand-written energy-based swing-up (plus PD catch near the top) is the nominal policy, wrapped as a
``TensorDictModule`` in :class:`~torchrl_residual.transforms.NominalPolicy`; a
:class:`~torchrl_residual.transforms.DelayedGate` lets the residual act after a delay, and
:class:`~torchrl_residual.transforms.ResidualAction` composes ``a = alpha a_nom + beta s a_res``. The agent
sees ``observation = [cos th, sin th, thdot]`` and acts in [-1, 1]. Run:

    python docs/examples/residual_pendulum.py

The same pieces train a residual through ``train.py`` (``env=custom``: :func:`make_pendulum` builds the env,
:func:`swing_up` the nominal module; SAC, evaluation, logging and checkpoints as for the Panda):

    PYTHONPATH=docs/examples python train.py env=custom env.make._target_=residual_pendulum.make_pendulum \
        env.nominal._target_=residual_pendulum.swing_up env.policy_obs_keys=[pendulum_obs] env.max_steps=200 \
        env.residual_scale=0.5 adaptation=delayed adaptation.gate.start_step=20 total_frames=2000
"""

from __future__ import annotations

import torch
from tensordict.nn import TensorDictModule
from torchrl.envs import PendulumEnv

from torchrl_residual.transforms import DelayedGate, NominalPolicy, ResidualAction, make_residual_env

GRAVITY, LENGTH, MASS, MAX_TORQUE = 10.0, 1.0, 1.0, 2.0  # PendulumEnv's defaults


class SwingUp(torch.nn.Module):
    """Energy pumping towards the upright energy, PD near the top (th = 0 is upright)."""

    def __init__(self, k_energy: float = 1.0, kp: float = 10.0, kd: float = 2.0):
        super().__init__()
        self.k_energy, self.kp, self.kd = k_energy, kp, kd

    def forward(self, th: torch.Tensor, thdot: torch.Tensor):
        th = torch.atan2(torch.sin(th), torch.cos(th))  # [*B] in (-pi, pi]
        c = 1.5 * GRAVITY / LENGTH
        energy = 0.5 * thdot**2 + c * (torch.cos(th) - 1.0)  # 0 upright at rest
        # dE/dt = thdot * 3 u / (m l^2): push along thdot while below the upright energy
        pump = -self.k_energy * energy * torch.where(thdot == 0, torch.ones_like(thdot), thdot)
        catch = -self.kp * th - self.kd * thdot
        torque = torch.where(th.abs() < 0.6, catch, pump).clamp(-MAX_TORQUE, MAX_TORQUE)
        features = torch.stack([torch.cos(th), torch.sin(th), thdot], -1)  # [*B, 3]
        return torque.unsqueeze(-1), features  # [*B, 1], [*B, 3]


def make_pendulum() -> PendulumEnv:
    """The base env (``env.make`` of ``train.py env=custom``)."""
    return PendulumEnv()


def swing_up() -> TensorDictModule:
    """The nominal module (``env.nominal``): the swing-up torque and the agent's features."""
    return TensorDictModule(SwingUp(), in_keys=["th", "thdot"], out_keys=["nominal_action", "pendulum_obs"])


def make_env(start_step: int = 20, scale: float = 0.5, seed: int = 3):
    base = make_pendulum()
    base.set_seed(seed)
    nominal = NominalPolicy(swing_up(), out_key="nominal_action")
    return make_residual_env(
        base,
        nominal,
        DelayedGate(start_step),
        ResidualAction(nominal_key="nominal_action", scale=scale),
        policy_obs_keys=("pendulum_obs",),
    )


def main(steps: int = 100, seed: int = 3) -> dict:
    """Roll out the nominal alone (zero residual) and with a random residual; seed 3 starts hanging down."""
    torch.manual_seed(seed)
    results = {}
    for name, policy in (("nominal", lambda td: td.set("action", torch.zeros(1))), ("random residual", None)):
        env = make_env(seed=seed)
        rollout = env.rollout(steps, policy=policy)
        th = torch.atan2(torch.sin(rollout["next", "th"]), torch.cos(rollout["next", "th"]))
        results[name] = {
            "start th": float(rollout["th"][0]),
            "return": float(rollout["next", "reward"].sum()),
            "final |th|": float(th[-1].abs()),
            "beta": rollout["beta"].squeeze(-1)[[0, -1]].tolist(),
        }
    print(
        f"pendulum from th = {results['nominal']['start th']:.2f} rad, {steps} steps: "
        f"nominal return {results['nominal']['return']:.1f} "
        f"(final |th| {results['nominal']['final |th|']:.3f} rad), nominal + random residual after step 20 "
        f"return {results['random residual']['return']:.1f}"
    )
    return results


if __name__ == "__main__":
    main()
