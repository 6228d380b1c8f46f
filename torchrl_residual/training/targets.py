r"""The directional targets of residual learning: the pose error, the target of a step and the episode store.

SAC learns the residual from the scalar return, in which one 0.1 s decision moves about 0.1 % of Q
(``docs/training-notes.md``). The env observes more than that at every step: the end-effector's pose error
to where it should be, a direction. The impedance controller supplies the prior that turns it into a
correction: shifting the set-point moves the end-effector's equilibrium by about that shift. So each gated
step :math:`t` of a finished episode gets a *directional target*: the set-point :math:`s_t` the env received,
moved by the pose error :math:`e_{t+d}` that remained :math:`d` steps later (the controller's lag),

.. math::
    s^*_{p,t} = s_{p,t} + L_p\, e_{p,t+d}, \qquad s^*_{q,t} = \exp(L_r\, e_{r,t+d}) \circ s_{q,t},
    \qquad e_{t+d} = (r_p - c_p,\; r_q \ominus c_q)_{t+d},

with :math:`c` the end-effector pose and :math:`r` the reference (the nominal pose or the goal; on the
axes of ``follow_nominal``, z by default, the nominal pose :math:`n` always: the descent keeps the
demonstrations' timing, which leaves the lateral correction its time before the piece reaches the pocket),
mapped back through the gate's composition (:class:`~torchrl_residual.transforms.PoseComposition`,
:math:`p = c_p + \alpha (n_p - c_p) + \beta \Delta p`, :math:`q = \exp(\beta \Delta\nu) \circ
\mathrm{slerp}(c_q, n_q, \alpha)`) at the step's own :math:`c_t, n_t, \alpha_t, \beta_t`. Where
:math:`\alpha = 1` this is :math:`a^* = a + L e / (\beta \Delta_{max})`; where :math:`\alpha = 0` (the
distance gate near the goal) the set-point is measured from the current pose. A policy regressed onto
these targets is an iterative learning controller in the state: its fixed point leaves no error.

:class:`DirectionalTargets` keeps them for the last episodes;
:class:`~torchrl_residual.training.directional.DirectionalLearner` regresses a feedback policy onto them and
:class:`~torchrl_residual.training.sac.SACDirectionalLearner` adds them to SAC's actor loss.
"""

from __future__ import annotations

import collections

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import TensorDictReplayBuffer, TensorStorage

from torchrl_residual.geometry import (
    axis_angle_to_quat,
    pose_compose,
    quat_difference,
    quat_multiply,
    quat_normalize,
    quat_slerp,
)

from .checkpoint import tensordict_from_plain, tensordict_to_plain
from .config import POSE_AXES, TargetConfig
from .offset import fit_interest_offset, offset_pose
from .response import estimate_response, response_lead, response_statistics

__all__ = ["pose_error", "directional_target", "DirectionalTargets"]

#: What an episode's targets are computed from.
_POSES = ("ee_pose", "interest_pose", "nominal_pose")
_EPISODE_KEYS = (
    "observation",
    "alpha",
    "beta",
    *_POSES,
    *(("next", k) for k in (*_POSES, "env_action", "done")),
)
#: What the interest object's offset is estimated from (``interest_offset="from_reward"``).
_REWARD_KEYS = (("next", "reward"), ("next", "unstable"))


def pose_error(reference: torch.Tensor, pose: torch.Tensor) -> torch.Tensor:
    """``(r_p - c_p, r_q ⊖ c_q)`` ``[*B, 6]`` of a reference and a pose ``[*B, 7]`` (rotation vector)."""
    rotation = quat_difference(quat_normalize(reference[..., 3:]), quat_normalize(pose[..., 3:]))
    return torch.cat([reference[..., :3] - pose[..., :3], rotation], -1)


def directional_target(
    error: torch.Tensor,
    setpoint: torch.Tensor,
    ee: torch.Tensor,
    nominal: torch.Tensor,
    alpha: torch.Tensor,
    beta: torch.Tensor,
    gain: torch.Tensor,
    max_delta: torch.Tensor,
    lead: int,
    beta_min: float = 1e-3,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The directional targets ``a* [T, 6]`` of one episode and their weights ``beta [T]`` (module doc).

    Args:
        error: the pose error to the reference before each step and after the last ``[T + 1, 6]``
            (:func:`pose_error`).
        setpoint: the pose the env received at each step ``[T, 7]`` (``("next", "env_action")``).
        ee: the end-effector pose at each step ``[T, 7]`` (the composition's current pose).
        nominal: the nominal pose the composition used ``[T, 7]``.
        alpha, beta: the gate's adaptation parameters ``[T, 1]``.
        gain: ``G`` per axis ``[6]`` (set-point change per unit of error: position, rotation vector).
        max_delta: the residual range per axis ``[6]`` (metres, radians).
        lead: ``d >= 0``; errors past the episode's end are read at its last pose.
        beta_min: steps with ``beta <= beta_min`` get weight 0 (the residual does not reach the env).

    Returns:
        ``(target [T, 6], weight [T])``; targets are clipped to ``[-1, 1]``.

    Examples:
        >>> T, pose = 2, torch.tensor([0.0, 0, 0.1, 1, 0, 0, 0])
        >>> error = torch.tensor([[0.002, 0, 0, 0, 0, 0]]).expand(T + 1, 6)  # 2 mm short in x
        >>> target, weight = directional_target(error, pose.expand(T, 7), pose.expand(T, 7),
        ...     pose.expand(T, 7), torch.ones(T, 1), torch.ones(T, 1), torch.full((6,), 2.0),
        ...     torch.tensor([0.01] * 3 + [0.1] * 3), lead=1)
        >>> [round(v, 3) for v in target[0].tolist()], weight.tolist()  # 2 x 2 mm in x: 0.4 of the 1 cm
        ([0.4, 0.0, 0.0, 0.0, 0.0, 0.0], [1.0, 1.0])
    """
    T = setpoint.shape[0]
    later = (torch.arange(T) + lead).clamp(max=error.shape[0] - 1)  # [T]
    correction = gain * error[later]  # [T, 6]
    s_p = setpoint[:, :3] + correction[:, :3]  # [T, 3]
    s_q = quat_multiply(axis_angle_to_quat(correction[:, 3:]), quat_normalize(setpoint[:, 3:]))  # [T, 4]
    base_p = ee[:, :3] + alpha * (nominal[:, :3] - ee[:, :3])  # [T, 3]
    base_q = quat_slerp(quat_normalize(ee[:, 3:]), quat_normalize(nominal[:, 3:]), alpha)  # [T, 4]
    b = beta.clamp(min=beta_min)  # [T, 1]
    delta = torch.cat([(s_p - base_p) / b, quat_difference(s_q, base_q) / b], -1)  # [T, 6]
    weight = torch.where(beta.reshape(-1) > beta_min, beta.reshape(-1), torch.zeros(()))  # [T]
    return (delta / max_delta).clamp(-1.0, 1.0), weight


class DirectionalTargets:
    """The directional targets of the last ``cfg.keep_episodes`` episodes, built from collected batches.

    :meth:`add` takes the collector's batches ``[T]`` (one env) as they come; steps of an unfinished episode
    wait until it ends. Each finished episode contributes its gated steps as ``observation``, ``target``
    and ``weight``; the kept episodes' targets fill a ``TensorDictReplayBuffer`` that :meth:`sample` draws
    uniform batches from. With ``cfg.interest_offset = "from_reward"`` the interest object's unobserved
    offset is refit to the rewards of the kept episodes after each finished one
    (:func:`~torchrl_residual.training.offset.fit_interest_offset`); with ``cfg.response`` or ``cfg.lead``
    ``"estimate"`` the controller's step response and the lead are refit to their set-points and poses
    (:mod:`~torchrl_residual.training.response`; no targets until the first fit, after a few episodes);
    every kept episode's targets are then recomputed. The state (for checkpoints) holds the finished
    episodes only: a resumed run starts a new episode.

    Args:
        cfg: the target's reference, lead, gains, memory and offset estimate.
        max_delta: the residual range per axis ``[6]``.
        goal: the interest object's goal pose in T ``[7]`` (``reference="interest_goal"``).
        ee_goal: the end-effector's goal pose ``[7]`` (``reference="ee_goal"``).
        reward_model: the env's reward of true interest poses ``[N, 7] -> [N]`` (its ``interest_reward``),
            needed by ``interest_offset="from_reward"``.
    """

    def __init__(
        self, cfg: TargetConfig, max_delta: torch.Tensor, goal: torch.Tensor, ee_goal: torch.Tensor,
        reward_model=None,
    ):  # fmt: skip
        self.cfg, self.max_delta, self.goal, self.ee_goal = cfg, max_delta, goal, ee_goal
        self.follow_nominal = [POSE_AXES.index(a) for a in cfg.follow_nominal]  # indices of [6]
        self.estimate_response = cfg.response == "estimate" or cfg.lead == "estimate"
        # r(d) [6] and d: fixed, or None until the first fit
        fixed = cfg.response != "estimate"
        self.response = torch.tensor(cfg.response, dtype=torch.float32) if fixed else None
        self.lead = None if cfg.lead == "estimate" else int(cfg.lead)
        self.estimate_offset = cfg.interest_offset == "from_reward"
        self.keep_raw = self.estimate_offset or self.estimate_response
        if self.estimate_offset and reward_model is None:
            raise ValueError(
                "agent.target.interest_offset: 'from_reward' needs the env's reward of the interest pose "
                "(an interest_reward method, as UbongoEnv and PoseLagEnv have); use 'none'"
            )
        self.reward_model = reward_model
        self.offset = torch.zeros(6)  # (delta_p, delta_nu): the true interest pose is interest_pose o offset
        self.offset_rms = float("nan")  # the reward residual of the last fit
        self.episodes: collections.deque[TensorDictBase] = collections.deque(maxlen=cfg.keep_episodes)
        self.raw: collections.deque[TensorDictBase] = collections.deque(maxlen=cfg.keep_episodes)
        self.statistics: collections.deque[tuple] = collections.deque(maxlen=cfg.keep_episodes)  # of raw
        self.open: TensorDictBase | None = None  # the steps of the episode still running
        self.replay: TensorDictReplayBuffer | None = None  # the kept episodes' targets, refilled per episode

    def episode_error(self, episode: TensorDictBase) -> torch.Tensor:
        """The pose error to the configured reference ``[T + 1, 6]`` of one finished episode ``[T]``; on the
        axes of ``cfg.follow_nominal`` the end-effector's to the nominal pose."""

        def poses(key):  # [T + 1, 7]: before each step, and after the last
            return torch.cat([episode[key], episode["next", key][-1:]])

        if self.cfg.reference == "interest_goal":
            interest = poses("interest_pose")
            if self.estimate_offset:  # the estimated true pose of the interest object
                offset = offset_pose(self.offset).to(interest.dtype)
                interest = pose_compose(interest, offset.expand_as(interest))
            error = pose_error(self.goal.expand_as(interest), interest)
        elif self.cfg.reference == "ee_goal":
            ee = poses("ee_pose")
            error = pose_error(self.ee_goal.expand_as(ee), ee)
        else:
            return pose_error(poses("nominal_pose"), poses("ee_pose"))
        if self.follow_nominal:  # these axes aim at the nominal's pose instead (its timing along them)
            nominal = pose_error(poses("nominal_pose"), poses("ee_pose"))  # [T + 1, 6]
            error[:, self.follow_nominal] = nominal[:, self.follow_nominal]
        return error

    @property
    def ready(self) -> bool:
        """Whether the response and the lead are known (fixed, or fitted once)."""
        return self.response is not None and self.lead is not None

    @property
    def gain(self) -> torch.Tensor:
        """``G = L / r(d)`` per axis ``[6]`` (a damped Newton step through the response), at most
        ``cfg.max_gain``."""
        return (self.cfg.gain / self.response).clamp(max=self.cfg.max_gain)

    def episode_targets(self, episode: TensorDictBase) -> TensorDictBase:
        """``observation``, ``target`` and ``weight`` of the gated steps of one finished episode ``[T]``."""
        target, weight = directional_target(
            self.episode_error(episode),
            episode["next", "env_action"],
            episode["ee_pose"],
            episode["nominal_pose"],
            episode["alpha"],
            episode["beta"],
            self.gain,
            self.max_delta,
            self.lead,
        )
        gated = weight > 0
        return TensorDict(
            {"observation": episode["observation"][gated], "target": target[gated], "weight": weight[gated]},
            batch_size=[int(gated.sum())],
        )

    def fit_offset(self) -> None:
        """Refit the offset to the rewards of the kept episodes."""
        steps = torch.cat(list(self.raw))
        stable = ~steps.get(("next", "unstable"), torch.zeros(steps.shape[0], 1, dtype=torch.bool))
        stable = stable.reshape(-1)  # [N]: an unstable step's reward is not the pose's
        observed = steps["next", "interest_pose"][stable]  # [N, 7]
        reward = steps["next", "reward"].reshape(-1)[stable]  # [N]
        offset, self.offset_rms = fit_interest_offset(observed, reward, self.reward_model, self.offset)
        self.offset = offset.float()

    def fit_response(self) -> None:
        """Refit the step response (and the lead, or the fixed lead's row of it) to the kept episodes."""
        curve = estimate_response(list(self.statistics))
        if curve is None:  # too few gated steps yet: keep the last fit
            return
        if self.cfg.lead == "estimate":
            self.lead = response_lead(curve)
        if self.cfg.response == "estimate":
            self.response = curve[max(self.lead, 1) - 1].clamp(min=1e-3)  # r(d) [6]

    def refit(self) -> None:
        """Refit what is estimated from the kept episodes, then recompute their targets."""
        if self.estimate_offset:
            self.fit_offset()
        if self.estimate_response:
            self.fit_response()
        targets = (self.episode_targets(e) for e in self.raw) if self.ready else ()
        self.episodes = collections.deque(targets, maxlen=self.cfg.keep_episodes)

    def add(self, data: TensorDictBase) -> int:
        """Split ``data [T]`` at its episode ends, store each finished episode's targets; returns how many."""
        selected = data.select(*_EPISODE_KEYS)
        if self.estimate_offset:  # strict=False: the toy env has no unstable flag
            selected.update(data.select(*_REWARD_KEYS, strict=False))
        steps = selected if self.open is None else torch.cat([self.open, selected])
        ends = steps["next", "done"].reshape(-1).nonzero().reshape(-1).tolist()
        start = 0
        for end in ends:
            episode = steps[start : end + 1]
            if self.keep_raw:  # its targets come with the refit below
                self.raw.append(episode)
                if self.estimate_response:
                    self.statistics.append(response_statistics(episode))
            else:
                self.episodes.append(self.episode_targets(episode))
            start = end + 1
        self.open = steps[start:] if start < steps.shape[0] else None
        if ends:
            if self.keep_raw:
                self.refit()
            self._refill()
        return len(ends)

    def _refill(self) -> None:
        """The replay holds exactly the kept episodes' targets (they change with each refit)."""
        episodes = list(self.episodes)
        self.replay = TensorDictReplayBuffer(storage=TensorStorage(torch.cat(episodes))) if episodes else None

    def sample(self, batch_size: int) -> TensorDictBase:
        """A uniform batch ``[batch_size]`` of stored targets (TorchRL's ``RandomSampler``: torch's global
        generator, one ``randint`` per call)."""
        return self.replay.sample(batch_size)

    def metrics(self) -> dict[str, float]:
        """The estimates: the offset (millimetres, degrees) and its fit's reward residual, the response per
        axis (``response_x`` ... ``response_rz``) and the lead."""
        out = {}
        if self.estimate_offset:
            p, nu = self.offset[:3] * 1000.0, self.offset[3:] * (180.0 / torch.pi)
            out.update({f"offset_{axis}_mm": float(v) for axis, v in zip("xyz", p)})
            out.update({f"offset_r{axis}_deg": float(v) for axis, v in zip("xyz", nu)})
            out["offset_fit_rms"] = self.offset_rms
        if self.estimate_response and self.ready:
            out.update({f"response_{axis}": float(v) for axis, v in zip(POSE_AXES, self.response)})
            out["lead"] = float(self.lead)
        return out

    def __len__(self) -> int:
        return 0 if self.replay is None else len(self.replay)

    def state_dict(self) -> dict:
        """The kept episodes as nested dicts of tensors (weights-only loadable) and the offset ``[6]``."""
        return {
            "episodes": [tensordict_to_plain(td) for td in self.episodes],
            "raw": [tensordict_to_plain(td) for td in self.raw],
            "offset": self.offset.clone(),
            "response": None if self.response is None else self.response.clone(),
            "lead": self.lead,
        }

    def load_state_dict(self, state: dict) -> None:
        """Restore :meth:`state_dict`'s output (episodes as plain dicts, or as TensorDicts)."""

        def restored(items):
            return [p if isinstance(p, TensorDictBase) else tensordict_from_plain(p) for p in items]

        self.episodes = collections.deque(restored(state["episodes"]), maxlen=self.cfg.keep_episodes)
        self.raw = collections.deque(restored(state.get("raw", [])), maxlen=self.cfg.keep_episodes)
        self.offset = state.get("offset", torch.zeros(6)).float()
        if self.estimate_response:  # the fit's statistics are the raw episodes'; the last fit's values
            self.statistics = collections.deque(
                (response_statistics(e) for e in self.raw), maxlen=self.cfg.keep_episodes
            )
            if self.cfg.response == "estimate" and state.get("response") is not None:
                self.response = state["response"].float()
            if self.cfg.lead == "estimate" and state.get("lead") is not None:
                self.lead = int(state["lead"])
        self.open = None
        self.replay = None
        if self.episodes:
            self._refill()
