"""``TensorModule``: a ``TensorDictModule`` that writes its output tensors as they are.

``TensorDictModule`` (tensordict 0.14) passes each output through ``TensorDict.from_any``, which for a plain
tensor tries every other conversion and ends with ``importlib.util.find_spec("pandas")``: an import-system
search on every call where pandas is not installed, about 0.2 ms per output on the 2-core machine. A SAC
update calls the actor and the critics 7 times (9 outputs with the directional term's actor call), and
every env step calls the behaviour policy once, so the search cost about a tenth of an update
(``benchmarks/sac_update.py``). ``TensorModule`` sets tensors directly and leaves everything else
(tensor collections, ``tensordict_out``, ``inplace`` other than ``True``) to ``TensorDictModule``, so its
outputs are the same tensors (``tests/test_modules.py``).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import torch
from tensordict import TensorDictBase, is_tensor_collection
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey

__all__ = ["TensorModule"]


class TensorModule(TensorDictModule):
    """A :class:`~tensordict.nn.TensorDictModule` whose plain-tensor outputs are set without conversion.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> module = TensorModule(torch.nn.Linear(3, 2), in_keys=["observation"], out_keys=["action"])
        >>> module(TensorDict(observation=torch.zeros(4, 3), batch_size=[4]))["action"].shape
        torch.Size([4, 2])
    """

    def _write_to_tensordict(
        self,
        tensordict: TensorDictBase,
        tensors: Sequence[torch.Tensor],
        tensordict_out: TensorDictBase | None = None,
        out_keys: Iterable[NestedKey] | None = None,
    ) -> TensorDictBase:
        out_keys = list(self.out_keys_source if out_keys is None else out_keys)
        plain = all(isinstance(t, torch.Tensor) and not is_tensor_collection(t) for t in tensors)
        plain = plain and tensordict_out is None and self.inplace is True and len(tensors) == len(out_keys)
        if not plain:
            return super()._write_to_tensordict(tensordict, tensors, tensordict_out, out_keys)
        for key, tensor in zip(out_keys, tensors):
            if key != "_":
                tensordict.set(key, tensor)
        return tensordict
