"""Shared plumbing for clar_rl's TorchRL transforms."""

from __future__ import annotations

from tensordict import TensorDictBase
from torchrl.envs.transforms import Transform


class TensorDictTransform(Transform):
    """A transform whose :meth:`_transform` reads and writes whole tensordicts, run on env outputs
    and, through :meth:`forward`, on any tensordict (replay-buffer samples)."""

    def _transform(self, tensordict: TensorDictBase) -> TensorDictBase:  # pragma: no cover - abstract
        raise NotImplementedError

    def _need(self, tensordict: TensorDictBase, key, hint: str):
        """``tensordict[key]``, else ``KeyError`` naming this transform, ``key``, ``hint`` (where the
        entry comes from) and the keys found."""
        value = tensordict.get(key, None)
        if value is None:
            raise KeyError(f"{type(self).__name__} needs {key!r} ({hint}); found keys {list(tensordict.keys())}")
        return value

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._transform(next_tensordict)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self._transform(tensordict)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._transform(tensordict_reset)


class DropKeys(TensorDictTransform):
    """Remove whole entries, nested nodes such as ``"cameras"`` included (``ExcludeTransform``
    matches only leaf keys in the specs), from the outputs and their specs."""

    def __init__(self, *keys_to_drop):
        super().__init__(in_keys=[], out_keys=[])
        self.keys_to_drop = list(keys_to_drop)

    def _transform(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict.exclude(*self.keys_to_drop)

    def transform_observation_spec(self, observation_spec):
        for key in self.keys_to_drop:
            if key in observation_spec.keys(True):
                del observation_spec[key]
        return observation_spec
