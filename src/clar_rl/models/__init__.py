"""clar_rl.models: the CLAR point-cloud encoder (what an agent loads), its pre-training objective
(``CLARPretrainer``, ``build_pretrainer``); the 2D image / text teachers are :mod:`clar_rl.models.teachers`."""

from clar_rl.models._contrastive import LogitScale, info_nce
from clar_rl.models._encoder import Attention, CLAREncoder, CLAREncoderConfig, check_points, encoder_record
from clar_rl.models._local_alignment import DeformableSampler, patch_view_validity
from clar_rl.models._pretrain_objective import (
    LOCAL_NEGATIVES, CLARPretrainConfig, CLARPretrainer, MAEDecoder, build_pretrainer, num_masked, random_mask,
)

__all__ = [
    "Attention", "build_pretrainer", "check_points", "CLAREncoder", "CLAREncoderConfig", "CLARPretrainConfig",
    "CLARPretrainer", "DeformableSampler", "encoder_record", "info_nce", "LOCAL_NEGATIVES", "LogitScale", "MAEDecoder",
    "num_masked", "patch_view_validity", "random_mask",
]
