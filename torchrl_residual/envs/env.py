"""TorchRL env of the simulated Ubongo insertion (paper Sec. IV-A), wrapping the composer task intact.

:class:`UbongoEnv` is an :class:`~torchrl.envs.EnvBase` around a ``dm_control.composer.Environment``
(:class:`~torchrl_residual.envs.environment.UbongoEnvironment`: the 100 controller ticks of a step in one
native call) running :class:`~torchrl_residual.envs.scene.task.UbongoInsertion`. It casts dm_control's
float64 to float32 for the agent (actions back to float64 for the physics), maps the episode end to TorchRL's
flags (success -> ``terminated``; the step limit or a physics blow-up -> ``truncated``, the latter with
``unstable=True``) and seeds composer's random state. Keys (docs/design.md): ``ee_pose``, ``interest_pose``
``[*B, 7]`` float32, ``step_count`` ``[*B, 1]`` int64, ``success``, ``unstable`` ``[*B, 1]`` bool,
``action`` ``[*B, 7]`` float32, ``reward`` and ``done``/``terminated``/``truncated`` ``[*B, 1]``; with
``from_pixels=True`` also ``pixels`` ``[*B, H, W, 3]`` uint8.

``make_env(config=None, seed=None, from_pixels=False, **overrides)`` is the entry point.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from torchrl_residual.demos import GOAL_POSE, StartRegion
from torchrl_residual.envs.config import UbongoEnvConfig
from torchrl_residual.envs.environment import UbongoEnvironment
from torchrl_residual.envs.scene.task import UbongoInsertion, episode_seed, pose_reward

__all__ = ["UbongoEnv", "make_env", "DEFAULT_RENDER_KWARGS"]

#: Frame size and camera of ``render()`` and of the ``pixels`` observation.
DEFAULT_RENDER_KWARGS = {"height": 240, "width": 320, "camera_id": "front"}


class UbongoEnv(EnvBase):
    """The Ubongo insertion as a TorchRL env (unbatched; batch it with ``SerialEnv``/``ParallelEnv``).

    Args:
        config: :class:`UbongoEnvConfig` (default: the paper's set-up with low gains).
        from_pixels: also return rendered frames under ``pixels``.
        render_kwargs: ``height``, ``width``, ``camera_id`` for ``render()`` and ``pixels``.
        device: torch device of the tensordicts (the physics runs on the CPU).

    Attributes:
        grasp_pose: the *assumed* grasp ``X_IE`` (float32 ``[7]``), what a nominal must use.
        goal_pose: the inserted pose of I in T (float32 ``[7]``, the identity).
        start_region: the :class:`StartRegion` the red shape starts in.
        task: the composer task; ``composer_env``: the composer environment.

    Examples:
        >>> from torchrl.envs import SerialEnv
        >>> from torchrl_residual.envs import UbongoEnv, UbongoEnvConfig
        >>> env = UbongoEnv(UbongoEnvConfig(gains="high"))
        >>> _ = env.set_seed(0)  # seeds composer's random state (the start poses)
        >>> td = env.rollout(2)
        >>> td["next", "reward"].shape, td["next", "success"].dtype
        (torch.Size([2, 1]), torch.bool)
        >>> batched = SerialEnv(2, UbongoEnv)
        >>> batched.reset()["ee_pose"].shape
        torch.Size([2, 7])
    """

    def __init__(
        self,
        config: UbongoEnvConfig | None = None,
        *,
        from_pixels: bool = False,
        render_kwargs: dict[str, Any] | None = None,
        device: torch.device | str | None = None,
    ):
        config = config if config is not None else UbongoEnvConfig()
        if not isinstance(config, UbongoEnvConfig):
            raise ValueError(f"config: expected an UbongoEnvConfig, got {type(config).__name__}")
        render_kwargs = {**DEFAULT_RENDER_KWARGS, **(render_kwargs or {})}
        unknown = sorted(set(render_kwargs) - set(DEFAULT_RENDER_KWARGS))
        if unknown:
            raise ValueError(
                f"render_kwargs: unknown key(s) {unknown}; valid are {sorted(DEFAULT_RENDER_KWARGS)}"
            )
        super().__init__(device=device, batch_size=torch.Size([]))
        self.config = config
        self.from_pixels = bool(from_pixels)
        self.render_kwargs = render_kwargs
        self.task = UbongoInsertion(self.config)
        self.composer_env = UbongoEnvironment(
            self.task,
            time_limit=float("inf"),  # episodes end on the task's integer step counter
            raise_exception_on_physics_error=False,
            strip_singleton_obs_buffer_dim=True,
            recompile_mjcf_every_episode=False,
            max_reset_attempts=3,
        )
        self.composer_env.reset()  # compiles the model: the grasp and the target frame become known
        self._last_reward = 0.0
        self._make_specs()

    # ------------------------------------------------------------------ specs
    def _make_specs(self) -> None:
        cfg = self.config
        low = torch.tensor([*cfg.workspace.low, -1.0, -1.0, -1.0, -1.0], dtype=torch.float32)
        high = torch.tensor([*cfg.workspace.high, 1.0, 1.0, 1.0, 1.0], dtype=torch.float32)
        flag = Categorical(2, shape=(1,), dtype=torch.bool, device=self.device)
        obs = {
            "ee_pose": Unbounded(shape=(7,), dtype=torch.float32, device=self.device),
            "interest_pose": Unbounded(shape=(7,), dtype=torch.float32, device=self.device),
            "step_count": Bounded(0, cfg.max_steps, shape=(1,), dtype=torch.int64, device=self.device),
            "success": flag.clone(),
            "unstable": flag.clone(),
        }
        if self.from_pixels:
            h, w = int(self.render_kwargs["height"]), int(self.render_kwargs["width"])
            obs["pixels"] = Bounded(0, 255, shape=(h, w, 3), dtype=torch.uint8, device=self.device)
        self.observation_spec = Composite(obs, shape=())
        self.action_spec = Bounded(low, high, shape=(7,), dtype=torch.float32, device=self.device)
        self.reward_spec = Unbounded(shape=(1,), dtype=torch.float32, device=self.device)
        self.done_spec = Composite(
            done=flag.clone(), terminated=flag.clone(), truncated=flag.clone(), shape=()
        )

    # ------------------------------------------------------------------ properties
    @property
    def grasp_pose(self) -> torch.Tensor:
        return torch.as_tensor(self.task.grasp_pose, dtype=torch.float32, device=self.device)

    @property
    def goal_pose(self) -> torch.Tensor:
        return GOAL_POSE.to(dtype=torch.float32, device=self.device)

    def interest_reward(self, interest_pose: torch.Tensor) -> torch.Tensor:
        """The reward ``[*B]`` of true interest poses ``[*B, 7]`` in T: the task's
        :func:`~torchrl_residual.envs.scene.task.pose_reward` with this env's weights, for learners that
        estimate what the observations do not show
        (:func:`~torchrl_residual.training.offset.fit_interest_offset`)."""
        goal = GOAL_POSE.to(dtype=interest_pose.dtype, device=interest_pose.device)
        return pose_reward(interest_pose, goal, self.config.reward.w_p, self.config.reward.w_q)

    @property
    def start_region(self) -> StartRegion:
        return self.config.start_region

    @property
    def physics(self):
        return self.composer_env.physics

    # ------------------------------------------------------------------ env API
    def _observation(self, obs: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
        # Poses from composer's observables; counter and flags from the task itself: after a blow-up composer
        # stops the physics loop early and does not refresh its observables (the poses stay the last stable
        # ones, which beats the reset state MuJoCo jumps to).
        task = self.task
        out = {
            "ee_pose": torch.as_tensor(obs["ee_pose"], dtype=torch.float32),
            "interest_pose": torch.as_tensor(obs["interest_pose"], dtype=torch.float32),
            "step_count": torch.tensor([task.step_count], dtype=torch.int64),
            "success": torch.tensor([task.success]),
            "unstable": torch.tensor([task.unstable]),
        }
        if self.from_pixels:
            out["pixels"] = self.render()
        return out

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        self.task.start_draws = 0
        timestep = self.composer_env.reset()
        out = self._observation(timestep.observation)
        false = torch.zeros(1, dtype=torch.bool)
        out.update(done=false, terminated=false.clone(), truncated=false.clone())
        return TensorDict(out, batch_size=(), device=self.device)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action").detach().to("cpu", torch.float64).numpy()
        timestep = self.composer_env.step(action)
        out = self._observation(timestep.observation)
        unstable = bool(out["unstable"])
        terminated = bool(out["success"])
        truncated = not terminated and (unstable or timestep.last())
        # a blow-up keeps the last stable reward: neither a bonus (composer reports 0) nor garbage
        reward = self._last_reward if unstable else float(timestep.reward)
        self._last_reward = reward
        out.update(
            reward=torch.tensor([reward], dtype=torch.float32),
            done=torch.tensor([terminated or truncated]),
            terminated=torch.tensor([terminated]),
            truncated=torch.tensor([truncated]),
        )
        return TensorDict(out, batch_size=(), device=self.device)

    def _set_seed(self, seed: int | None) -> None:
        if seed is not None:
            self.composer_env.random_state.seed(seed)

    @property
    def reset_draws(self) -> int:
        """The episode seeds the last reset drew: 1, more where composer retried a failed start."""
        return self.task.start_draws

    def seek_episode(self, seed: int, episode: int) -> None:
        """Seed the start poses with ``seed`` and skip ``episode`` starts without running them.

        The next reset then starts where the ``episode``-th reset (counted from 0) after ``set_seed(seed)``
        would, provided no earlier reset needed a second draw (``reset_draws``): one env of a batch can
        start at any episode of a sequence, as a batched evaluation of fixed starts needs.
        """
        if isinstance(episode, bool) or not isinstance(episode, int) or episode < 0:
            raise ValueError(f"episode: expected a non-negative integer, got {episode!r}")
        random_state = self.composer_env.random_state
        random_state.seed(seed)
        for _ in range(episode):
            episode_seed(random_state)

    def render(self, height: int | None = None, width: int | None = None, camera_id: int | str | None = None):
        """An RGB frame of the current state, ``uint8 [H, W, 3]`` tensor (headless EGL rendering)."""
        kw = self.render_kwargs
        frame = self.composer_env.physics.render(
            height=int(height or kw["height"]),
            width=int(width or kw["width"]),
            camera_id=kw["camera_id"] if camera_id is None else camera_id,
        )
        return torch.from_numpy(np.ascontiguousarray(frame)).to(self.device)

    def close(self, *, raise_if_closed: bool = True) -> None:
        try:
            self.composer_env.close()
        except AttributeError:  # already closed: composer sets physics to None
            pass
        super().close(raise_if_closed=raise_if_closed)


def make_env(
    config: UbongoEnvConfig | dict | None = None,
    seed: int | None = None,
    from_pixels: bool = False,
    task: str | None = None,
    **overrides: Any,
) -> UbongoEnv:
    """The TorchRL Ubongo insertion env.

    Args:
        config: an :class:`UbongoEnvConfig`, a plain dict for :meth:`UbongoEnvConfig.from_dict` (over the
            task's config when ``task`` is given), or ``None`` (the defaults, or the task's).
        seed: seeds composer's random state (start poses); ``None`` leaves it self-seeded.
        from_pixels: add rendered frames under ``pixels``.
        task: a name in :data:`~torchrl_residual.envs.scene.tasks.TASKS` (its scene and start region),
            or ``None``.
        **overrides: config keys applied on top (e.g. ``gains="high"``, ``reward={"w_p": 10.0}``),
            plus ``render_kwargs`` and ``device`` for the env itself.

    Examples:
        >>> from torchrl_residual.envs import make_env
        >>> env = make_env(seed=0)
        >>> td = env.rollout(3)
        >>> td["next", "ee_pose"].shape
        torch.Size([3, 7])
    """
    env_kwargs = {k: overrides.pop(k) for k in ("render_kwargs", "device") if k in overrides}
    if task is not None:
        from torchrl_residual.envs.scene.tasks import get_task

        if isinstance(config, UbongoEnvConfig):
            raise ValueError("task: give the task or a whole UbongoEnvConfig, not both")
        config = get_task(task).config(**dict(config or {}))
    if config is None:
        config = UbongoEnvConfig()
    elif isinstance(config, dict):
        config = UbongoEnvConfig.from_dict(config)
    elif not isinstance(config, UbongoEnvConfig):
        raise ValueError(f"config: expected an UbongoEnvConfig, a dict or None, got {type(config).__name__}")
    if overrides:
        config = config.replace(**overrides)
    env = UbongoEnv(config, from_pixels=from_pixels, **env_kwargs)
    if seed is not None:
        env.set_seed(seed)
    return env
