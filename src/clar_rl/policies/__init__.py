"""Behaviour-cloning policies: Lift3D's MLP head (stacked for many tasks) over point encoders (one
per task, stacked, when trained) or the simulator's state."""

from clar_rl.policies.encoders import (
    ENCODER_KINDS,
    NORMALIZE_MODES,
    CLARFeature,
    DP3Encoder,
    PointEncoder,
    PointNetEncoder,
    build_encoder,
    normalize_cloud,
)
from clar_rl.policies.grouping import cached_group_index, compute_group_index
from clar_rl.policies.heads import StackedHead
from clar_rl.policies.policy import ROBOT_STATE_DIM, BCPolicy
from clar_rl.policies.stacked import StackedEncoder
from clar_rl.policies.state import STATE_FEATURE_DIM, StateEncoder

__all__ = [
    "BCPolicy",
    "CLARFeature",
    "DP3Encoder",
    "ENCODER_KINDS",
    "NORMALIZE_MODES",
    "PointEncoder",
    "PointNetEncoder",
    "ROBOT_STATE_DIM",
    "STATE_FEATURE_DIM",
    "StackedEncoder",
    "StackedHead",
    "StateEncoder",
    "build_encoder",
    "cached_group_index",
    "compute_group_index",
    "normalize_cloud",
]
