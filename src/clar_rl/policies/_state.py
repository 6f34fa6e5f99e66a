"""The state upper bound: the policy sees the simulator's state instead of a point cloud.

MetaWorld's 39-D observation (``state``, recorded by the demos and by every rollout) is
``[hand xyz (3), gripper opening (1), object 1 xyz + quaternion (7), object 2 xyz + quaternion (7)]``
for the current step, the same 18 values for the previous step, then the goal xyz (3).
:class:`StateEncoder` keeps the current step's 18 values and, by default, the goal xyz: what a
perfect perception of the cloud could give (hand, gripper, the objects' positions and orientations,
and the goal, which the clouds show as MuJoCo's goal-marker site in most tasks). It leaves out the
previous step (a cloud policy sees one frame). ``goal=False`` drops the goal (what clouds without
sites show). A row with this encoder therefore separates
what vision costs from what the protocol itself (25 demos, the MLP head, 200 steps) costs.
"""

from __future__ import annotations

import torch
from torch import nn

from clar_rl.core import keys

__all__ = ["STATE_DIM", "STATE_FEATURE_DIM", "STATE_GOAL", "StateEncoder"]

STATE_DIM = 39
STATE_FEATURE_DIM = 18           # the current step's hand, gripper and objects
STATE_GOAL = slice(36, 39)       # the goal xyz in MetaWorld's observation


class StateEncoder(nn.Module):
    """``state (*B, 39)`` MetaWorld observation -> ``(*B, 21)``: the current step's hand xyz, gripper
    opening and both objects' xyz + quaternion (zeros where a task has one object), then the goal
    xyz; ``(*B, 18)`` without the goal (``goal=False``). No weights: behaviour cloning treats it as
    a frozen encoder (features computed once per demo set)."""

    in_key = keys.STATE

    def __init__(self, goal: bool = True) -> None:
        super().__init__()
        self.goal = bool(goal)
        self.out_dim = STATE_FEATURE_DIM + (3 if self.goal else 0)

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        if state.shape[-1] != STATE_DIM:
            raise ValueError(f"StateEncoder reads MetaWorld's {STATE_DIM}-D {keys.STATE!r}, got shape {tuple(state.shape)}")
        if self.goal:
            return torch.cat([state[..., :STATE_FEATURE_DIM], state[..., STATE_GOAL]], -1).float()
        return state[..., :STATE_FEATURE_DIM].float()
