"""Evaluation of the deterministic residual policy on fixed start poses (paper Sec. IV-B, Fig. 5).

Every evaluation re-seeds the eval env with the same ``eval.seed`` and runs ``eval.episodes`` episodes
one after the other, so every strategy, every training seed and every evaluation point sees the same N
start poses. A batched eval env (:func:`~torchrl_residual.training.envs.make_training_env` with
``batch=B``, a ``SerialEnv`` of Ubongo envs under the transforms) runs the same starts ``B`` at a time:
env ``j`` of round ``r`` starts at episode ``r B + j`` of the sequence (``UbongoEnv.seek_episode``), and the
batch steps until all its episodes are done (TorchRL's partial steps), so the policy and the transforms run
once per step for ``B`` episodes. The episodes are the sequential ones: the same starts, successes and steps;
the transforms' float32 arithmetic over a batch rounds differently from one row, so returns and poses agree
to rounding (``tests/test_evaluation_batched.py``). The policy acts with its mean
(``ExplorationType.DETERMINISTIC``: ``tanh(loc)``). Metrics, averaged over the episodes:

* ``eval/success_rate``: fraction of episodes that terminated with success (5 mm and 5 degrees);
* ``eval/steps_to_success``: policy steps until termination, the episode limit (100) when it never succeeds;
* ``eval/return``: undiscounted sum of the paper's dense reward.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase, StepCounter
from torchrl.envs.utils import ExplorationType, set_exploration_type

from .modules import TensorModule

__all__ = [
    "EVAL_KEYS",
    "evaluate",
    "episode_limit",
    "zero_residual_policy",
    "episode_metrics",
    "new_starts",
    "new_start_metrics",
]

#: The metrics of one evaluation (averages over its episodes).
EVAL_KEYS = ("eval/success_rate", "eval/steps_to_success", "eval/return")


def episode_limit(env: EnvBase) -> int:
    """The env's episode length in policy steps (Ubongo: ``config.max_steps``; toy: its horizon; another
    env: the ``max_steps`` of a ``StepCounter`` in its transforms)."""
    for transform in getattr(env, "transform", ()):
        if isinstance(transform, StepCounter) and transform.max_steps is not None:
            return int(transform.max_steps)
    base = getattr(env, "base_env", env)
    envs = _sub_envs(env)
    if envs:  # a batched env: its first env's length
        base = envs[0]
    config = getattr(base, "config", None)
    if config is not None and hasattr(config, "max_steps"):
        return int(config.max_steps)
    horizon = getattr(base, "horizon", None)
    if horizon is not None:
        return int(torch.as_tensor(horizon).max())
    raise ValueError(f"episode_limit: cannot tell the episode length of {type(base).__name__}")


def zero_residual_policy(env: EnvBase) -> TensorModule:
    """A policy writing the zero residual: with the nominal-only gate the env then executes the nominal."""
    shape = env.full_action_spec_unbatched["action"].shape

    class _Zero(torch.nn.Module):
        def forward(self, obs):
            return obs.new_zeros((*obs.shape[:-1], *shape))

    return TensorModule(_Zero(), in_keys=["observation"], out_keys=["action"])


def episode_metrics(rollout: TensorDictBase, limit: int) -> dict[str, float]:
    """Success, steps to success and return of one episode ``[T]`` (``terminated`` is success)."""
    terminated = rollout.get(("next", "terminated")).reshape(-1)  # [T]
    success = bool(terminated.any())
    steps = int(terminated.float().argmax()) + 1 if success else limit
    ret = float(rollout.get(("next", "reward")).sum())
    out = {"success": float(success), "steps_to_success": float(steps), "return": ret}
    beta = rollout.get("beta", None)
    if beta is not None:  # the first step at which the gate lets the residual act (None: never)
        opened = (beta.reshape(-1) > 0).nonzero()
        out["gate_open_step"] = int(opened[0]) if opened.numel() else None
    final = rollout.get(("next", "interest_pose"), None)
    if final is not None:  # the interest object's first position and last pose in T, for figures and failures
        first = rollout.get("interest_pose").reshape(-1, final.shape[-1])  # [T, 7]
        out["start_interest_position"] = first[0, :3].tolist()
        out["final_interest_pose"] = final.reshape(-1, final.shape[-1])[-1].tolist()
    return out


def new_starts(env: EnvBase, policy: Callable, episodes: int, seed: int) -> dict:
    """The final policy on ``episodes`` new starts of ``seed``: success rate with its binomial standard
    error ``sqrt(p (1 - p) / n)``, the episodes' count, their mean steps to success, and how the failures
    ended (``rim`` / ``stall``, :func:`~torchrl_residual.diagnostics.modes.failure_modes`, for envs that
    report the interest pose)."""
    return new_start_metrics(evaluate(env, policy, episodes, seed), seed)


def new_start_metrics(metrics: dict, seed: int) -> dict:
    """:func:`new_starts`'s summary of an :func:`evaluate` result on the new starts of ``seed``."""
    from torchrl_residual.diagnostics.modes import failure_modes

    p, n = metrics["eval/success_rate"], len(metrics["episodes"])
    out = {"new/success_rate": p, "new/success_std": (p * (1.0 - p) / n) ** 0.5, "new/episodes": n,
           "new/seed": seed, "new/steps_to_success": metrics["eval/steps_to_success"]}  # fmt: skip
    if any("final_interest_pose" in e for e in metrics["episodes"]):
        out["new/modes"] = failure_modes(metrics["episodes"])
    return out


def _sub_envs(env: EnvBase) -> list:
    """The envs of the ``SerialEnv`` under ``env``'s transforms (none for an unbatched env)."""
    while hasattr(env, "base_env"):
        env = env.base_env
    return list(getattr(env, "_envs", None) or [])  # TorchRL 0.14's SerialEnv keeps them there once started


def _episode_envs(env: EnvBase) -> list:
    """The Ubongo envs of a batched eval env (a ``TransformedEnv`` over a ``SerialEnv``)."""
    envs = _sub_envs(env)
    if not envs or not all(hasattr(e, "seek_episode") for e in envs):
        raise ValueError(
            "env: a batched evaluation needs a SerialEnv of envs with seek_episode (UbongoEnv), got "
            f"{type(env).__name__} of batch {tuple(env.batch_size)}"
        )
    return envs


def _until_done(rollout: TensorDictBase) -> TensorDictBase:
    """One env's steps of a batched rollout ``[T]`` up to its first done (the rest are skipped steps)."""
    done = rollout.get(("next", "done")).reshape(-1)  # [T]
    return rollout[: int(done.float().argmax()) + 1] if bool(done.any()) else rollout


def _batched_episodes(env: EnvBase, policy: Callable, episodes: int, seed: int, limit: int) -> list[dict]:
    envs = _episode_envs(env)
    per_episode = []
    for first in range(0, episodes, len(envs)):
        for j, sub in enumerate(envs):
            sub.seek_episode(seed, first + j)
        rollout = env.rollout(limit, policy, break_when_any_done=False, break_when_all_done=True)  # [B, T]
        if any(sub.reset_draws != 1 for sub in envs):  # a retried start shifts the sequence after it
            raise RuntimeError(
                "evaluate: a start was drawn twice (composer retried a reset); evaluate unbatched"
            )
        for j in range(min(len(envs), episodes - first)):
            per_episode.append(episode_metrics(_until_done(rollout[j]), limit))
    return per_episode


def evaluate(
    env: EnvBase,
    policy: Callable,
    episodes: int,
    seed: int,
) -> dict[str, float]:
    """Run ``episodes`` deterministic episodes from the starts fixed by ``seed``; averaged metrics.

    Args:
        env: the residual eval env: unbatched (episodes one after the other), or batched ``[B]`` over a
            ``SerialEnv`` of Ubongo envs (``B`` episodes at a time, the same starts).
        policy: the actor (or :func:`zero_residual_policy`).
        episodes: number of episodes, >= 1.
        seed: the eval seed; the env is re-seeded with it first, so the starts are the same at every call.

    Returns:
        ``{"eval/success_rate", "eval/steps_to_success", "eval/return"}`` and the per-episode lists under
        ``"episodes"``.
    """
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise ValueError(f"episodes: expected a positive integer, got {episodes!r}")
    limit = episode_limit(env)
    per_episode = []
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        if env.batch_size.numel() > 1:
            per_episode = _batched_episodes(env, policy, episodes, seed, limit)
        else:
            env.set_seed(seed)
            for _ in range(episodes):
                rollout = env.rollout(limit, policy, break_when_any_done=True)
                per_episode.append(episode_metrics(rollout, limit))
    n = len(per_episode)
    return {
        "eval/success_rate": sum(e["success"] for e in per_episode) / n,
        "eval/steps_to_success": sum(e["steps_to_success"] for e in per_episode) / n,
        "eval/return": sum(e["return"] for e in per_episode) / n,
        "episodes": per_episode,
    }
