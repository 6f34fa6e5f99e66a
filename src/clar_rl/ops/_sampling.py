"""Bilinear sampling of feature maps at pixel coordinates (pure torch)."""

from __future__ import annotations

import torch.nn.functional as F
from torch import Tensor


def pixels_to_grid(uv: Tensor, height: int, width: int) -> Tensor:
    """Pixels ``uv`` (..., 2) (u right, v down, centres at +0.5) -> ``grid_sample``'s normalised
    coordinates (align_corners=False), [-1, 1] inside the map."""
    scale = uv.new_tensor([2.0 / width, 2.0 / height])
    return uv * scale - 1.0


def bilinear_sample(feature_map: Tensor, uv: Tensor) -> Tensor:
    """Sample ``feature_map`` (B, C, H, W) bilinearly at ``uv`` (B, Q, P, 2) map pixels (centres at
    +0.5) -> (B, Q, P, C), zero padding outside the map."""
    if feature_map.dim() != 4 or uv.dim() != 4 or uv.shape[-1] != 2:
        raise ValueError(f"expected (B,C,H,W) and (B,Q,P,2), got {tuple(feature_map.shape)} and {tuple(uv.shape)}")
    H, W = feature_map.shape[-2:]
    grid = pixels_to_grid(uv.to(feature_map.dtype), H, W)
    out = F.grid_sample(feature_map, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
    return out.permute(0, 2, 3, 1)

