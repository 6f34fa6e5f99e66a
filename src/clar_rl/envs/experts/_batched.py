"""MetaWorld's scripted experts as torch code over a batch (any device), for all 50 MetaWorld v3 tasks:
the same actions as :class:`~clar_rl.envs.experts.ScriptedExpert` (MetaWorld's per-env policies),
from their torch ports (:mod:`clar_rl.envs.experts._policies`), cast to float32 and clipped to [-1, 1].
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from clar_rl.core import keys
from clar_rl.envs.experts._expert import ScriptedExpert, _TaskExpert
from clar_rl.envs.experts._policies import POLICIES as _POLICIES
from clar_rl.envs._tasks import normalize_task

__all__ = ["BatchedScriptedExpert", "TaskExperts", "batched_expert_action"]


def batched_expert_action(task: str, state: torch.Tensor) -> torch.Tensor:
    """Expert actions of ``task``: ``state`` (*B, 39) -> (*B, 4) float32 in [-1, 1], same device."""
    if state.shape[-1:] != (39,):
        raise ValueError(f"expected state of shape (*B, 39), got {tuple(state.shape)}")
    flat = state.reshape(-1, 39).to(torch.float64)
    target, p, grab = _POLICIES[normalize_task(task)](flat)
    delta = p * (target - flat[:, :3])
    action = torch.cat([delta, grab[:, None]], -1).to(torch.float32).clamp(-1.0, 1.0)
    return action.reshape(*state.shape[:-1], 4)


class BatchedScriptedExpert(_TaskExpert):
    """:func:`batched_expert_action` of ``task`` as a module: reads ``state`` (*B, 39), writes
    ``action`` (*B, 4). An unknown task raises ``ValueError`` listing the valid ones."""

    def action(self, state: torch.Tensor) -> torch.Tensor:
        return batched_expert_action(self.task, state)


class TaskExperts(TensorDictModuleBase):
    """Scripted experts of several tasks over one batch: row i uses the expert of ``task_id[i]``
    (an index into ``tasks``); in ``state`` (E, 39), ``task_id`` (E,); out ``action`` (E, 4) float32
    on ``state``'s device. ``batched``: the torch ports, computed on that device; ``False``:
    MetaWorld's numpy policies on the host (:meth:`clar_rl.rollout.TaskPool.expert` picks one).
    """

    def __init__(self, tasks: Sequence[str], *, batched: bool = False):
        super().__init__()
        self.experts = [BatchedScriptedExpert(t) if batched else ScriptedExpert(t) for t in tasks]
        self.in_keys = [keys.STATE, keys.TASK_ID]
        self.out_keys = ["action"]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        state = td.get(keys.STATE).detach()
        tid = td.get(keys.TASK_ID).cpu()
        action = torch.zeros(state.shape[0], 4, device=state.device)
        for i, expert in enumerate(self.experts):
            rows = (tid == i).nonzero().flatten().to(state.device)
            if rows.numel():
                action[rows] = expert.action(state[rows])
        td.set("action", action)
        return td
