"""Behaviour-cloning policies: Lift3D's MLP head over point encoders or the simulator's state."""

from clar_rl.policies._encoders import (
    CLAR_READOUTS,
    ENCODER_KINDS,
    NORMALIZE_MODES,
    CLARFeature,
    DP3Encoder,
    PointEncoder,
    PointNetEncoder,
    build_encoder,
    check_readout,
    clar_readout,
    normalize_cloud,
)
from clar_rl.policies._grouping import GROUPING_CACHE_KIND, cached_group_index
from clar_rl.policies._heads import StackedHead
from clar_rl.policies._policy import ROBOT_STATE_DIM, BCPolicy
from clar_rl.policies._stacked import StackedEncoder
from clar_rl.policies._state import STATE_DIM, STATE_FEATURE_DIM, StateEncoder

__all__ = [
    "BCPolicy",
    "build_encoder",
    "cached_group_index",
    "check_readout",
    "clar_readout",
    "CLAR_READOUTS",
    "CLARFeature",
    "DP3Encoder",
    "ENCODER_KINDS",
    "GROUPING_CACHE_KIND",
    "normalize_cloud",
    "NORMALIZE_MODES",
    "PointEncoder",
    "PointNetEncoder",
    "ROBOT_STATE_DIM",
    "StackedEncoder",
    "StackedHead",
    "STATE_DIM",
    "STATE_FEATURE_DIM",
    "StateEncoder",
]
