"""Shared plumbing of the residual transforms: spec registration, reset masks, key checks.

TorchRL conventions this module encodes once, so the transforms do not rediscover them:

* ``Transform._reset`` does not call ``_call`` (pytorch/rl#2595): forward writers call it themselves.
* Every key a transform writes is declared in the observation spec; per-env state is also declared in
  the state spec, so ``SerialEnv``/``ParallelEnv`` ship it to their workers and ``TransformedEnv._reset``
  keeps it.
* On a partial reset the framework (``EnvBase._update_during_reset``) keeps the rows that are not reset,
  so a transform may write fresh values for every row; the private ``"_reset"`` mask is read only in
  :func:`reset_mask`, for transforms that want to skip expensive work on rows that are not reset.
* Only flat keys (``"action"``, ``"done"``) are supported, not MARL nested keys.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
from tensordict import TensorDictBase
from torchrl.data import Composite, TensorSpec
from torchrl.envs.transforms import Transform

__all__ = ["reset_mask", "require_key", "StateWriter"]


def reset_mask(tensordict: TensorDictBase | None, batch_size: torch.Size) -> torch.Tensor:
    """Rows being reset, ``[*B]`` bool: the private ``"_reset"`` entry, or all rows when it is absent."""
    mask = None if tensordict is None else tensordict.get("_reset", None)
    if mask is None:
        return torch.ones(batch_size, dtype=torch.bool)
    mask = mask.reshape(*batch_size, -1).any(-1) if len(batch_size) else mask.reshape(-1).any()
    return mask


def require_key(
    tensordict: TensorDictBase, key: str, owner: str, last_dim: int | None = None
) -> torch.Tensor:
    """``tensordict[key]``, or a ``ValueError`` naming ``owner``, the key and the shapes."""
    value = tensordict.get(key, None)
    if value is None:
        raise ValueError(
            f"{owner}: key {key!r} is missing from the tensordict "
            f"(keys: {sorted(map(str, tensordict.keys()))}); "
            "put the transform that writes it earlier in the Compose"
        )
    if last_dim is not None and value.shape[-1:] != (last_dim,):
        raise ValueError(f"{owner}: {key!r} must have shape [*B, {last_dim}], got {tuple(value.shape)}")
    return value


def check_spec_key(spec: Composite, key: str, owner: str, last_dim: int | None = None) -> TensorSpec:
    """Spec-time version of :func:`require_key`: the leaf spec of ``key``, shape-checked."""
    if key not in spec.keys(True, True):
        raise ValueError(
            f"{owner}: key {key!r} is not in the observation spec (keys: {sorted(map(str, spec.keys()))}); "
            "put the transform that writes it earlier in the Compose"
        )
    leaf = spec[key]
    if last_dim is not None and leaf.shape[-1:] != (last_dim,):
        raise ValueError(
            f"{owner}: {key!r} must have shape [*B, {last_dim}], got spec shape {tuple(leaf.shape)}"
        )
    return leaf


class StateWriter(Transform):
    """Base of the forward transforms that write observations (and optionally per-env state).

    Subclasses implement :meth:`_new_specs` (``{key: spec}`` for batch shape ``shape``) and
    :meth:`_write` (fill those keys in a tensordict); keys named in ``state_keys`` are also declared as state.
    Reset and step both go through :meth:`_write`; subclasses that carry state override ``_reset``/``_step``.
    """

    state_keys: tuple[str, ...] = ()

    def _new_specs(self, shape: torch.Size, device) -> Mapping[str, TensorSpec]:
        raise NotImplementedError

    def _write(self, tensordict: TensorDictBase) -> TensorDictBase:
        raise NotImplementedError

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._write(next_tensordict)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._write(tensordict_reset)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self._write(tensordict)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        for key, spec in self._new_specs(observation_spec.shape, observation_spec.device).items():
            observation_spec[key] = spec
        return observation_spec

    def transform_input_spec(self, input_spec: Composite) -> Composite:
        input_spec = super().transform_input_spec(input_spec)
        if not self.state_keys:
            return input_spec
        if input_spec["full_state_spec"] is None:
            input_spec["full_state_spec"] = Composite(shape=input_spec.shape, device=input_spec.device)
        specs = self._new_specs(input_spec.shape, input_spec.device)
        for key in self.state_keys:
            input_spec["full_state_spec", key] = specs[key].clone()
        return input_spec
