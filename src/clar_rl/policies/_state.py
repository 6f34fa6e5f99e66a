"""The state upper bound: the policy sees the simulator's state instead of a point cloud.

MetaWorld's 39-D observation is ``[hand xyz, gripper opening, object 1 xyz + quaternion, object 2
xyz + quaternion]`` (18) for the current step, the same for the previous step, then the goal xyz.
"""

from __future__ import annotations

import torch
from torch import nn

from clar_rl.core import keys

STATE_DIM = 39
STATE_FEATURE_DIM = 18           # the current step's hand, gripper and objects
STATE_GOAL = slice(36, 39)       # the goal xyz in MetaWorld's observation


class StateEncoder(nn.Module):
    """``state (*B, 39)`` -> ``(*B, 21)``: the current step's 18 values, then the goal xyz (``(*B, 18)``
    with ``goal=False``). No weights: a frozen encoder."""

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
