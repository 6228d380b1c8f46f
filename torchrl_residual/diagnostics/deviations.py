"""Replayed deviations of a deterministic residual: the action dependence a critic has to learn, measured.

SAC improves its actor along the critic's action gradient, so what matters is how much the return changes
when one decision changes. The training env is deterministic given its seed, so that change is measured
exactly, without a model: replay the seeded episode with the policy, except that residual coordinate ``k``
is moved by ``delta`` (clipped to ``[-1, 1]``) at step ``t0`` only (*one-step*) or at every step from
``t0`` on (*held*), and compare the discounted return from ``t0``,

.. math::
    \\Delta G = \\sum_{t \\ge t_0} \\gamma^{t - t_0} r'_t - \\sum_{t \\ge t_0} \\gamma^{t - t_0} r_t .

For a training run's checkpoint the critic's own prediction of the one-step change,
``Q(s, pi(s) + delta e_k) - Q(s, pi(s))`` (mean of its Q networks), is compared with the replayed one.

    python -m torchrl_residual.diagnostics.deviations --policy feedback --gains 3 3 --starts 6
    python -m torchrl_residual.diagnostics.deviations --policy checkpoint --run outputs/<run> --held false

prints one JSON line (see :func:`summarize`). Start ``i`` is the first episode after seeding the env with
``eval.seed + i``. Extra arguments are Hydra overrides, as for :mod:`~torchrl_residual.diagnostics.scripted`.
"""

from __future__ import annotations

import argparse
import math
import statistics
from collections.abc import Callable, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_residual.argtypes import at_least, in_unit_interval

__all__ = ["Deviation", "return_to_go", "replay_deviations", "critic_values", "summarize", "main"]


class Deviation(TensorDictModuleBase):
    """``policy``, except that ``action[..., coord]`` moves by ``delta`` at step ``step`` (or from it on).

    Reads the env's ``step_count``. With ``step = None`` it is ``policy`` itself.
    """

    def __init__(self, policy: Callable, action_key: str = "action", step_key: str = "step_count"):
        super().__init__()
        self.policy, self.action_key, self.step_key = policy, action_key, step_key
        self.in_keys = list(getattr(policy, "in_keys", [])) + [step_key]
        self.out_keys = list(getattr(policy, "out_keys", [action_key]))
        self.step: int | None = None
        self.coord, self.delta, self.held = 0, 0.0, False

    def set(self, step: int | None, coord: int = 0, delta: float = 0.0, held: bool = False) -> Deviation:
        self.step, self.coord, self.delta, self.held = step, int(coord), float(delta), bool(held)
        return self

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict = self.policy(tensordict)
        if self.step is None:
            return tensordict
        t = tensordict.get(self.step_key).reshape(*tensordict.batch_size, -1)[..., :1]  # [*B, 1]
        active = (t >= self.step) if self.held else (t == self.step)
        action = tensordict.get(self.action_key)
        shift = torch.zeros_like(action)
        shift[..., self.coord] = self.delta
        tensordict.set(self.action_key, torch.where(active, (action + shift).clamp(-1.0, 1.0), action))
        return tensordict


def return_to_go(rollout: TensorDictBase, step: int, gamma: float, step_key: str = "step_count") -> float:
    """The discounted return of an unbatched rollout ``[T]`` from its step ``step`` on."""
    reward = rollout.get(("next", "reward")).reshape(-1)  # [T]
    steps = rollout.get(step_key).reshape(-1)  # [T]
    later = reward[steps >= step]
    return float((later.double() * gamma ** torch.arange(later.numel(), dtype=torch.float64)).sum())


def _replay(env, policy, seed: int, limit: int) -> TensorDictBase:
    env.set_seed(seed)
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        return env.rollout(limit, policy, break_when_any_done=True)


def critic_values(agent, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    """``Q(s, a)`` of every Q network of a :class:`~torchrl_residual.training.SACLearner`: ``[C, N]``."""
    loss = agent.loss
    td = TensorDict({"observation": observation, "action": action}, [observation.shape[0]])
    values = []
    with torch.no_grad():
        for i in range(loss.num_qvalue_nets):
            with loss.qvalue_network_params[i].to_module(loss.qvalue_network):
                values.append(loss.qvalue_network(td.clone())["state_action_value"].reshape(-1))
    return torch.stack(values)


def replay_deviations(
    env,
    policy: Callable,
    starts: Sequence[int],
    steps: Sequence[int],
    *,
    seed: int,
    gamma: float = 0.99,
    delta: float = 0.3,
    held: bool = True,
    limit: int | None = None,
    critic: Callable[[torch.Tensor, torch.Tensor], torch.Tensor] | None = None,
) -> list[dict]:
    """One record per (start, step) the base episode reaches: its return-to-go and, for each coordinate and
    sign of ``delta``, the replayed change ``dG`` and outcome (and the held one, and the critic's ``dQ``).

    ``critic(observation [N, D], action [N, A]) -> [C, N]`` (e.g. :func:`critic_values`); ``None`` skips it.
    """
    from torchrl_residual.training.evaluation import episode_limit

    if not delta > 0:
        raise ValueError(f"delta: expected a positive deviation, got {delta}")
    limit = episode_limit(env) if limit is None else int(limit)
    dev = Deviation(policy)
    records = []
    for start in starts:
        base = _replay(env, dev.set(None), seed + int(start), limit)
        base_steps = base.get("step_count").reshape(-1)
        base_success = bool(base.get(("next", "terminated")).reshape(-1)[-1])
        for step in steps:
            at = (base_steps == int(step)).nonzero()
            if at.numel() == 0:  # the base episode ended before this step
                continue
            g0 = return_to_go(base, int(step), gamma)
            record = {
                "start": int(start),
                "step": int(step),
                "return": g0,
                "success": base_success,
                "one": [],
            }
            if held:
                record["held"] = []
            obs, act = base.get("observation")[at[0, 0]], base.get("action")[at[0, 0]]  # [D], [A]
            for coord in range(act.shape[-1]):
                for sign in (1.0, -1.0):
                    for kind in ("one", "held") if held else ("one",):
                        dev.set(int(step), coord, sign * delta, kind == "held")
                        out = _replay(env, dev, seed + int(start), limit)
                        record[kind].append(
                            {
                                "coord": coord,
                                "delta": sign * delta,
                                "dG": return_to_go(out, int(step), gamma) - g0,
                                "success": bool(out.get(("next", "terminated")).reshape(-1)[-1]),
                            }
                        )
            if critic is not None:  # Q at the base action and at every one-step deviation, in one batch
                actions = act.repeat(len(record["one"]) + 1, 1)  # [1 + 2A, A]
                for i, entry in enumerate(record["one"], start=1):
                    actions[i, entry["coord"]] = (act[entry["coord"]] + entry["delta"]).clamp(-1.0, 1.0)
                q = critic(obs.expand(actions.shape[0], -1), actions).mean(0)  # [1 + 2A]
                record["q"] = float(q[0])
                for i, entry in enumerate(record["one"], start=1):
                    entry["dQ"] = float(q[i] - q[0])
            records.append(record)
    return records


def _spread(values: list[float]) -> dict[str, float]:
    a = sorted(abs(v) for v in values)
    return {"median_abs": statistics.median(a), "p90_abs": a[min(len(a) - 1, int(0.9 * len(a)))]}


def summarize(records: list[dict], significant: float = 0.5) -> dict:
    """The study in numbers: for the one-step and held deviations the median and 90th percentile of
    ``|dG|`` and how many change the outcome; with a critic, the ratio of its ``Q(s, pi(s))`` to the replayed
    return (median), the correlation of ``dQ`` with ``dG``, how often their signs agree where
    ``|dG| > significant``, and in how many states the critic's best deviation is the replay's."""
    if not records:
        raise ValueError("records: no (start, step) was reached by the base episodes")
    out = {"states": len(records), "base_success": sum(r["success"] for r in records) / len(records)}
    for kind in ("one", "held"):
        entries = [(r, e) for r in records for e in r.get(kind, [])]
        if entries:
            out[kind] = {
                "n": len(entries),
                **_spread([e["dG"] for _, e in entries]),
                "outcome_changes": sum(e["success"] != r["success"] for r, e in entries),
            }
    if "q" in records[0]:
        pairs = [(e["dG"], e["dQ"]) for r in records for e in r["one"]]
        g, q = zip(*pairs)
        mg, mq = statistics.fmean(g), statistics.fmean(q)
        cov = sum((a - mg) * (b - mq) for a, b in pairs)
        norm = math.sqrt(sum((a - mg) ** 2 for a in g) * sum((b - mq) ** 2 for b in q))
        big = [(a, b) for a, b in pairs if abs(a) > significant]
        best = sum(
            max(r["one"], key=lambda e: e["dQ"]) is max(r["one"], key=lambda e: e["dG"]) for r in records
        )
        out["critic"] = {
            "q_over_return_median": statistics.median(r["q"] / r["return"] for r in records if r["return"]),
            "dQ": _spread(list(q)),
            "correlation": cov / norm if norm > 0 else float("nan"),
            "sign_agreement": [sum(a * b > 0 for a, b in big), len(big)],
            "best_matches": [best, len(records)],
        }
    return out


def main(argv: list[str] | None = None) -> dict:
    from .scripted import add_policy_arguments, report, setup

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_policy_arguments(parser)
    parser.add_argument("--starts", type=at_least(1), default=6, help="eval starts 0 .. N-1")
    parser.add_argument("--steps", type=at_least(0), nargs="+", default=[42, 48, 54, 60], help="the steps t0")
    parser.add_argument(
        "--delta", type=in_unit_interval, default=0.3, help="the deviation, in residual units"
    )
    parser.add_argument("--held", choices=("true", "false"), default="true", help="also the held deviations")
    args = parser.parse_args(argv)
    cfg, env, policy, agent = setup(args, parser)
    critic = None if not hasattr(agent, "loss") else (lambda o, a: critic_values(agent, o, a))
    records = replay_deviations(
        env,
        policy,
        range(args.starts),
        args.steps,
        seed=cfg.eval.seed,
        gamma=getattr(cfg.agent, "gamma", 0.99),
        delta=args.delta,
        held=args.held == "true",
        critic=critic,
    )
    out = {"policy": args.policy, "delta": args.delta, "steps": args.steps, **summarize(records)}
    return report(out, env)


if __name__ == "__main__":
    from torchrl_residual.envs import headless_rendering

    headless_rendering()  # before dm_control is imported
    main()
