"""Scripted residuals through the training env: the reference points of the learning problem.

A learned residual should at least match what a hand-written one does in the same env, gate and
evaluation. :func:`feedback_residual` is a proportional law on the end-effector's error to its goal, read
from the agent's own (normalised) observation,

.. math::
    a_{pos} = -k_p\\, (p - p_{goal}) / \\Delta p_{max}, \\qquad
    a_{rot} = k_r\\, (q_{goal} \\ominus q) / \\Delta\\nu_{max},

clipped to ``[-1, 1]``: a deterministic residual of the paper's form that the residual SAC could represent.
:func:`constant_residual` holds one action. Both are ``TensorDictModule`` policies for
:func:`~torchrl_residual.training.evaluation.evaluate`.

    python -m torchrl_residual.diagnostics.scripted --policy feedback --gains 3 3 --episodes 30
    python -m torchrl_residual.diagnostics.scripted --policy constant --action 0 0 -0.66 0 0 0
    python -m torchrl_residual.diagnostics.scripted --policy checkpoint --run outputs/<date>/<run>

prints one JSON line (success rate, steps to success, return, and how the episodes ended: see
:func:`~torchrl_residual.diagnostics.modes.failure_modes`). Extra arguments are Hydra overrides of
``conf/config.yaml``, so the env, gate and residual range are the training run's; ``--policy checkpoint``
evaluates the deterministic policy of a training run's ``checkpoint.pt`` (any learner) with the config in
its ``summary.json`` (the overrides then apply on top).
"""

from __future__ import annotations

import argparse
import json
import os
from collections.abc import Sequence

import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.envs import ObservationNorm, TransformedEnv

from torchrl_residual.argtypes import at_least
from torchrl_residual.geometry import quat_difference, quat_normalize
from torchrl_residual.training.config import TrainConfig

from .modes import failure_modes

__all__ = [
    "feedback_residual",
    "constant_residual",
    "checkpoint_learner",
    "setup",
    "main",
]


def _transform(env: TransformedEnv, cls, in_key: str | None = None):
    found = [t for t in env.transform if isinstance(t, cls) and (in_key is None or in_key in t.in_keys)]
    if not found:
        raise ValueError(f"env: the training env has no {cls.__name__} transform")
    return found[-1]


class _Feedback(nn.Module):
    def __init__(self, loc, scale, max_delta, gains):
        super().__init__()
        self.register_buffer("loc", loc[:7].clone())  # the end-effector goal pose [7]
        self.register_buffer("scale", scale[:7].clone())
        self.register_buffer("max_delta", max_delta.clone())  # [6]
        self.kp, self.kr = float(gains[0]), float(gains[1])

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        pose = observation[..., :7] * self.scale + self.loc  # [*B, 7], the end-effector pose in T
        goal_q = self.loc[3:].expand_as(pose[..., 3:])
        rot_error = quat_difference(goal_q, quat_normalize(pose[..., 3:]))  # [*B, 3], q_goal ⊖ q
        pos = -self.kp * (pose[..., :3] - self.loc[:3]) / self.max_delta[:3]
        rot = self.kr * rot_error / self.max_delta[3:]
        return torch.cat([pos, rot], -1).clamp(-1.0, 1.0)  # [*B, 6]


def feedback_residual(env: TransformedEnv, gains: Sequence[float] = (3.0, 3.0)) -> TensorDictModule:
    """The proportional residual of the module doc for the training env ``env`` (gains ``(k_p, k_r)``)."""
    from torchrl_residual.transforms import PoseComposition

    if len(gains) != 2 or any(not float(g) >= 0 for g in gains):
        raise ValueError(f"gains: expected two numbers >= 0 (k_p, k_r), got {list(gains)}")
    norm = _transform(env, ObservationNorm, "observation")
    comp = _transform(env, PoseComposition)
    max_delta = torch.cat([comp.max_delta_pos, comp.max_delta_rot]).float()
    module = _Feedback(norm.loc.float(), norm.scale.float(), max_delta, gains)
    return TensorDictModule(module, in_keys=["observation"], out_keys=["action"])


class _Constant(nn.Module):
    def __init__(self, action):
        super().__init__()
        self.register_buffer("value", action)

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        return self.value.expand(*observation.shape[:-1], -1).clone()


def constant_residual(action: Sequence[float]) -> TensorDictModule:
    """A policy that always sends the residual ``action`` (6 numbers in ``[-1, 1]``)."""
    value = torch.as_tensor(action, dtype=torch.float32)
    if value.shape != (6,) or bool((value.abs() > 1).any()):
        raise ValueError(f"action: expected 6 numbers in [-1, 1], got {list(action)}")
    return TensorDictModule(_Constant(value), in_keys=["observation"], out_keys=["action"])


def checkpoint_learner(run_dir: str, env, cfg: TrainConfig):
    """The learner of a training run (``<run_dir>/checkpoint.pt``, e.g. a
    :class:`~torchrl_residual.training.SACLearner` with its critics) for the env ``env``."""
    from torchrl_residual.training.checkpoint import CHECKPOINT_NAME, load_checkpoint
    from torchrl_residual.training.learners import make_learner

    path = os.path.join(run_dir, CHECKPOINT_NAME)
    if not os.path.exists(path):
        raise ValueError(
            f"--run: no {CHECKPOINT_NAME} in {run_dir!r} (train with checkpoint.every_frames > 0)"
        )
    learner = make_learner(cfg, env)
    learner.load_state_dict(load_checkpoint(path)["learner"])
    return learner


def _run_config(run_dir: str) -> dict:
    """The resolved config a training run wrote to its ``summary.json``."""
    path = os.path.join(run_dir, "summary.json")
    if not os.path.exists(path):
        raise ValueError(f"--run: no summary.json in {run_dir!r}")
    with open(path) as f:
        return json.load(f)["config"]


def add_policy_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``--policy`` / ``--run`` / ``--gains`` / ``--action`` arguments and the Hydra overrides."""
    policies = ("zero", "constant", "feedback", "checkpoint")
    parser.add_argument("--policy", choices=policies, default="feedback")
    parser.add_argument("--run", default=None, help="a training run's directory (--policy checkpoint)")
    parser.add_argument("--gains", type=float, nargs=2, default=(3.0, 3.0), metavar=("KP", "KR"))
    parser.add_argument("--action", type=float, nargs=6, default=None, help="the constant residual")
    parser.add_argument("overrides", nargs="*", help="Hydra overrides of conf/config.yaml")


def setup(args: argparse.Namespace, parser: argparse.ArgumentParser):
    """The validated config, the training env (eval seed) and the policy the arguments name.

    Returns:
        ``(cfg, env, policy, learner)``; ``learner`` is the run's learner for ``--policy checkpoint``, else
        ``None``.
    """
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    from torchrl_residual.training.envs import fit_nominal, make_training_env
    from torchrl_residual.training.validation import validate_config

    conf = os.path.join(os.path.dirname(__file__), "..", "..", "conf")
    run, groups = None, []
    if args.policy == "checkpoint":
        if args.run is None:
            parser.error("--policy checkpoint needs --run DIR")
        try:
            run = _run_config(args.run)
        except ValueError as err:
            parser.error(str(err))
        run.pop("logger", None)  # evaluation logs nothing
        run.pop("device", None)  # and runs on this machine's CPU, wherever the run trained
        groups = [f"adaptation={run['adaptation']['name']}", f"env={run['env']['name']}"]
        groups.append(f"agent={run['agent']['name']}")
    with initialize_config_dir(config_dir=os.path.abspath(conf), version_base="1.3"):
        cfg = compose("config", overrides=["logger=none", *groups, *([] if run else args.overrides)])
    if run is not None:  # today's defaults, the run's own config, then the overrides (dotted keys)
        OmegaConf.set_struct(cfg, False)  # the run may hold keys it added with "+" overrides
        cfg = OmegaConf.merge(cfg, OmegaConf.create(run), OmegaConf.from_dotlist(args.overrides))
    try:
        cfg = validate_config(cfg)
    except ValueError as err:
        parser.error(str(err))
    torch.set_num_threads(cfg.num_threads)
    try:  # the demonstrations and the env's arguments are the user's: usage errors
        env = make_training_env(cfg, fit_nominal(cfg), seed=cfg.eval.seed)
    except ValueError as err:
        parser.error(str(err))
    learner = None
    if args.policy == "feedback":
        policy = feedback_residual(env, args.gains)
    elif args.policy == "checkpoint":
        try:
            learner = checkpoint_learner(args.run, env, cfg)
        except ValueError as err:
            parser.error(str(err))
        policy = learner.eval_policy  # as the run's own evaluation
    else:
        action = args.action if args.policy == "constant" else [0.0] * 6
        if action is None:
            parser.error("--policy constant needs --action (6 numbers)")
        policy = constant_residual(action)
    return cfg, env, policy, learner


def report(out: dict, env) -> dict:
    """Print ``out`` as one JSON line and close ``env``: the end of each diagnostics CLI."""
    print(json.dumps(out))
    env.close(raise_if_closed=False)
    return out


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_policy_arguments(parser)
    parser.add_argument("--episodes", type=at_least(1), default=10)
    args = parser.parse_args(argv)
    from torchrl_residual.training.envs import innermost_env
    from torchrl_residual.training.evaluation import evaluate

    cfg, env, policy, _ = setup(args, parser)
    metrics = evaluate(env, policy, args.episodes, cfg.eval.seed)
    out = {
        "policy": args.policy,
        "gains": list(args.gains) if args.policy == "feedback" else None,
        "action": args.action if args.policy == "constant" else None,
        "episodes": args.episodes,
        "overrides": args.overrides,
        **{k: round(v, 4) for k, v in metrics.items() if k.startswith("eval/")},
    }
    if any("final_interest_pose" in e for e in metrics["episodes"]):
        scene = getattr(getattr(innermost_env(env), "config", None), "scene", None)
        out["modes"] = failure_modes(metrics["episodes"], getattr(scene, "cube_size", 0.035))
    return report(out, env)


if __name__ == "__main__":
    from torchrl_residual.envs import headless_rendering

    headless_rendering()  # before dm_control is imported
    main()
