"""Old import path of the CLAR model, kept so existing ``from clar_rl.models.clar import ...`` lines
work. The code lives in ``clar_rl.models.encoder`` (the encoder an agent loads) and
``clar_rl.models.pretrain_objective`` (decoder, losses, local alignment, ``CLARPretrainer``)."""

from clar_rl.keys import IMAGE_FEATURE_MAP, IMAGE_UV_SCALE
from clar_rl.models.encoder import (
    CLAREncoder,
    CLAREncoderConfig,
    PatchEmbed,
    check_points,
    mask_indices,
)
from clar_rl.models.pretrain_objective import (
    CLARPretrainConfig,
    CLARPretrainer,
    DeformableSampler,
    LogitScale,
    MAEDecoder,
    build_pretrainer,
    info_nce,
    num_masked,
    patch_view_validity,
    random_mask,
)

__all__ = [
    "CLAREncoder",
    "CLAREncoderConfig",
    "CLARPretrainConfig",
    "CLARPretrainer",
    "DeformableSampler",
    "IMAGE_FEATURE_MAP",
    "IMAGE_UV_SCALE",
    "LogitScale",
    "MAEDecoder",
    "PatchEmbed",
    "build_pretrainer",
    "check_points",
    "info_nce",
    "mask_indices",
    "num_masked",
    "patch_view_validity",
    "random_mask",
]
