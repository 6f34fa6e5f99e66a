"""MetaWorld's scripted experts as tensordict modules (demonstrations, sanity checks)."""

from __future__ import annotations

import warnings

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from clar_rl.core import keys
from clar_rl.envs._tasks import metaworld_name, normalize_task

__all__ = ["ScriptedExpert"]

_ACTION_DIM = 4


class _TaskExpert(TensorDictModuleBase):
    """The expert of ``task`` as a module: ``state`` (*B, 39) in, :meth:`action` of it out as
    ``action`` (*B, 4) float32 in [-1, 1] on the input's device. An unknown task raises
    ``ValueError`` listing the valid names."""

    def __init__(self, task: str) -> None:
        super().__init__()
        self.task = normalize_task(task)
        self.in_keys = [keys.STATE]
        self.out_keys = ["action"]

    def action(self, state: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set("action", self.action(tensordict.get(keys.STATE)))
        return tensordict

    def extra_repr(self) -> str:
        return f"task={self.task!r}"


class ScriptedExpert(_TaskExpert):
    """MetaWorld's hand-written policy of ``task`` (``metaworld.policies.ENV_POLICY_MAP``), reading
    ``state`` (*B, 39), MetaWorld's goal-observable observation, and writing ``action`` (*B, 4)
    float32 on the input's device, clipped to [-1, 1] (the raw expert actions exceed it; MetaWorld
    would clip the xyz part anyway). The policies are stateless: rows are looped in numpy, float64.
    """

    def __init__(self, task: str) -> None:
        super().__init__(task)
        from metaworld.policies import ENV_POLICY_MAP

        self.policy = ENV_POLICY_MAP[metaworld_name(self.task)]()

    def act(self, state: np.ndarray) -> np.ndarray:
        """Expert actions of a numpy batch: ``state`` (*B, 39) -> (*B, 4) float32 in [-1, 1]."""
        state = np.asarray(state, dtype=np.float64)
        if state.shape[-1:] != (39,):
            raise ValueError(f"expected state of shape (*B, 39), got {state.shape}")
        flat = state.reshape(-1, 39)
        out = np.empty((flat.shape[0], _ACTION_DIM), dtype=np.float32)
        with warnings.catch_warnings():
            # MetaWorld warns on every call whose raw action exceeds [-1, 1]; we clip below.
            warnings.filterwarnings("ignore", message="Constant\\(s\\) may be too high")
            for i, row in enumerate(flat):
                # a copy: some policies edit their observation in place (door-open's
                # ``pos_door[0] -= 0.05`` on a view of obs), which would change the caller's states
                out[i] = self.policy.get_action(row.copy())
        np.clip(out, -1.0, 1.0, out=out)
        return out.reshape(*state.shape[:-1], _ACTION_DIM)

    def action(self, state: torch.Tensor) -> torch.Tensor:
        return torch.from_numpy(self.act(state.detach().to("cpu", torch.float64).numpy())).to(state.device)
