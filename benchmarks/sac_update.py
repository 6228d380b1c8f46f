"""Benchmark: median time of one SAC update, TorchRL (`training.SACLearner`) vs plain PyTorch.

Paper sizes (Sec. IV-A): batch 100, actor and two critics with 2x128 ReLU layers, observation 7 (or 8
with the phase), residual action 6. Both implementations do the same work per update: the TD(0) target
from the current actor and the two target critics (no grad), both critic losses, the actor loss on the
detached critics, the alpha loss, one backward, one Adam step, Polyak
averaging of the target critics. They are timed in the same process, interleaved, on the same batch.
The TorchRL update is also timed on every other available device (``--devices``, default: the CPU and
each of CUDA and MPS that this machine has), and with its loss's forward compiled (``agent.compile=true``,
on the CPU; the seconds of compiling printed first; ``--no-compile`` skips it); the plain version runs on
the CPU.

    .venv/bin/python benchmarks/sac_update.py [--obs 7] [--updates 200] [--repeats 5] [--devices cpu cuda]
        [--no-compile]
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import statistics
import time

import torch
import torch.nn.functional as F
from tensordict import TensorDict
from torch import nn
from torch.func import functional_call
from torchrl.data import Bounded

from torchrl_residual.training import SACConfig, SACLearner
from torchrl_residual.training.devices import resolve_device


class PlainSAC:
    """Hand-written SAC v2 update with the same networks, losses and optimiser as :class:`SACLearner`."""

    def __init__(
        self, obs_dim: int, act_dim: int, hidden: int = 128, gamma: float = 0.99, tau: float = 0.005
    ):
        def mlp(i, o):
            return nn.Sequential(
                nn.Linear(i, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, o)
            )

        self.actor = mlp(obs_dim, 2 * act_dim)
        self.q = nn.ModuleList([mlp(obs_dim + act_dim, 1) for _ in range(2)])
        self.q_target = nn.ModuleList([mlp(obs_dim + act_dim, 1) for _ in range(2)])
        self.q_target.load_state_dict(self.q.state_dict())
        self.q_target.requires_grad_(False)
        self.log_alpha = nn.Parameter(torch.zeros(()))
        self.target_entropy = -float(act_dim)
        self.gamma, self.tau = gamma, tau
        self.scale_bias = math.log(math.expm1(1.0 - 0.01))  # biased_softplus_1.0, as NormalParamExtractor
        self.opt = torch.optim.Adam(
            [
                {"params": self.actor.parameters(), "lr": 3e-4},
                {"params": self.q.parameters(), "lr": 3e-4},
                {"params": [self.log_alpha], "lr": 3e-4},
            ],
            foreach=True,
        )
        self.q_params = list(self.q.parameters())
        self.qt_params = list(self.q_target.parameters())

    def sample(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Reparameterised tanh-Gaussian sample and its log-probability. ``[B, A]``, ``[B]``."""
        loc, s = self.actor(obs).chunk(2, -1)
        scale = (F.softplus(s + self.scale_bias) + 0.01).clamp_min(1e-4)
        u = loc + scale * torch.randn_like(loc)
        a = torch.tanh(u)
        log_normal = -0.5 * ((u - loc) / scale) ** 2 - scale.log() - 0.5 * math.log(2 * math.pi)
        log_det = 2.0 * (math.log(2.0) - u - F.softplus(-2.0 * u))
        return a, (log_normal - log_det).sum(-1)

    def update(self, obs, act, rew, next_obs, term):
        alpha = self.log_alpha.detach().exp()
        with torch.no_grad():
            a2, logp2 = self.sample(next_obs)
            x2 = torch.cat([next_obs, a2], -1)
            q_next = torch.min(self.q_target[0](x2), self.q_target[1](x2)).squeeze(-1) - alpha * logp2
            target = rew + self.gamma * (~term).float() * q_next  # [B]
        x = torch.cat([obs, act], -1)
        loss_q = F.mse_loss(self.q[0](x).squeeze(-1), target) + F.mse_loss(self.q[1](x).squeeze(-1), target)
        a, logp = self.sample(obs)
        xa = torch.cat([obs, a], -1)
        q_pi = [
            functional_call(qi, {k: v.detach() for k, v in qi.named_parameters()}, (xa,)) for qi in self.q
        ]
        loss_actor = (alpha * logp - torch.min(q_pi[0], q_pi[1]).squeeze(-1)).mean()
        loss_alpha = (-self.log_alpha * (logp.detach() + self.target_entropy)).mean()
        self.opt.zero_grad(set_to_none=True)
        (loss_q + loss_actor + loss_alpha).backward()
        self.opt.step()
        with torch.no_grad():
            torch._foreach_lerp_(self.qt_params, self.q_params, self.tau)


def make_batch(batch: int, obs_dim: int, act_dim: int) -> TensorDict:
    return TensorDict(
        {
            "observation": torch.randn(batch, obs_dim),
            "action": torch.rand(batch, act_dim) * 2 - 1,
            "next": {
                "observation": torch.randn(batch, obs_dim),
                "reward": torch.randn(batch, 1),
                "done": torch.zeros(batch, 1, dtype=torch.bool),
                "terminated": torch.zeros(batch, 1, dtype=torch.bool),
            },
        },
        [batch],
    )


def time_it(fn, n: int, device: torch.device | None = None) -> float:
    synchronize = torch.cuda.synchronize if device is not None and device.type == "cuda" else (lambda: None)
    synchronize()
    t0 = time.perf_counter()
    for _ in range(n):
        fn()
    synchronize()  # queued GPU work counts
    return (time.perf_counter() - t0) / n


def available_devices() -> list[str]:
    """The CPU, then CUDA and MPS where this machine has them."""
    return ["cpu"] + ["cuda"] * torch.cuda.is_available() + ["mps"] * torch.backends.mps.is_available()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--obs", type=int, default=7)
    parser.add_argument("--act", type=int, default=6)
    parser.add_argument("--batch", type=int, default=100)
    parser.add_argument("--updates", type=int, default=200, help="updates per repeat")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--devices", nargs="+", default=None, help="default: every available device")
    parser.add_argument("--no-compile", action="store_true", help="skip the compiled loss (agent.compile)")
    args = parser.parse_args()
    devices = args.devices or available_devices()
    for name in devices:
        try:
            resolve_device(name)
        except ValueError as err:
            parser.error(str(err))
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)

    td = make_batch(args.batch, args.obs, args.act)
    plain_args = (
        td["observation"],
        td["action"],
        td["next", "reward"].squeeze(-1),
        td["next", "observation"],
        td["next", "terminated"].squeeze(-1),
    )
    spec = Bounded(-1.0, 1.0, shape=(args.act,))
    config = SACConfig(buffer_size=max(args.batch, 100))
    fns: dict[str, tuple] = {}  # name -> (update, device)
    for name in devices:
        device = torch.device(name)
        agent, batch = SACLearner(config, args.obs, spec, device=device), td.to(device)
        fns[f"torchrl SACLoss ({name})"] = (lambda a=agent, b=batch: a.update(b)), device
    if not args.no_compile:  # the loss's forward through torch.compile (agent.compile=true), on the CPU
        agent = SACLearner(dataclasses.replace(config, compile=True), args.obs, spec)
        t = time.perf_counter()
        for _ in range(3):  # the first calls compile (and recompile once)
            agent.update(td)
        print(f"compiling the loss: {time.perf_counter() - t:.1f} s (the first 3 updates)")
        fns["torchrl SACLoss compiled (cpu)"] = (lambda a=agent: a.update(td)), torch.device("cpu")
    plain = PlainSAC(args.obs, args.act)
    fns["plain pytorch (cpu)"] = (lambda: plain.update(*plain_args)), torch.device("cpu")
    for fn, device in fns.values():  # warm-up
        time_it(fn, 20, device)
    times: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(args.repeats):  # interleaved, so machine noise hits every variant alike
        for name, (fn, device) in fns.items():
            times[name].append(time_it(fn, args.updates, device))

    print(
        f"SAC update, batch {args.batch}, obs {args.obs}, act {args.act}, 2x128 nets, "
        f"{args.threads} CPU thread(s), median of {args.repeats} x {args.updates} updates"
    )
    base = statistics.median(times["plain pytorch (cpu)"])
    for name, ts in times.items():
        med = statistics.median(ts)
        print(
            f"  {name:32s} {1e3 * med:6.2f} ms  (min {1e3 * min(ts):.2f}, max {1e3 * max(ts):.2f})  "
            f"ratio to plain {med / base:.2f}"
        )


if __name__ == "__main__":
    main()
