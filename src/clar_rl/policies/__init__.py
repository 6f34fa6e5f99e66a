"""Behaviour-cloning policies: Lift3D's MLP head over point encoders or the simulator's state."""

from clar_rl.policies._encoders import (
    CLAR_READOUTS, ENCODER_KINDS, NORMALIZE_MODES, CLARFeature, DP3Encoder, PointNetEncoder, build_encoder,
    check_readout, clar_readout, normalize_cloud,
)
from clar_rl.policies._grouping import GROUPING_CACHE_KIND, cached_group_index
from clar_rl.policies._heads import StackedHead
from clar_rl.policies._policy import BCPolicy
from clar_rl.policies._stacked import StackedEncoder
from clar_rl.policies._state import STATE_DIM, StateEncoder

__all__ = [
    "BCPolicy", "build_encoder", "cached_group_index", "check_readout", "clar_readout", "CLAR_READOUTS", "CLARFeature",
    "DP3Encoder", "ENCODER_KINDS", "GROUPING_CACHE_KIND", "normalize_cloud", "NORMALIZE_MODES", "PointNetEncoder",
    "StackedEncoder", "StackedHead", "STATE_DIM", "StateEncoder",
]
