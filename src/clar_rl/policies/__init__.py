"""Behaviour-cloning policies: Lift3D's MLP head (stacked for many tasks) over point encoders."""

from clar_rl.policies.encoders import ENCODER_KINDS, CLARFeature, DP3Encoder, PointNetEncoder, build_encoder
from clar_rl.policies.heads import StackedHead
from clar_rl.policies.policy import ROBOT_STATE_DIM, BCPolicy

__all__ = [
    "BCPolicy",
    "CLARFeature",
    "DP3Encoder",
    "ENCODER_KINDS",
    "PointNetEncoder",
    "ROBOT_STATE_DIM",
    "StackedHead",
    "build_encoder",
]
