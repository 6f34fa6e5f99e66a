"""Bilinear sampling of feature maps at pixel coordinates (pure torch)."""

from __future__ import annotations

import torch.nn.functional as F
from torch import Tensor


def pixels_to_grid(uv: Tensor, height: int, width: int) -> Tensor:
    """Pixel coordinates to ``grid_sample``'s normalised coordinates (align_corners=False).

    Pixel (i, j) has its centre at (u, v) = (j + 0.5, i + 0.5); the map spans u in [0, W],
    v in [0, H], which align_corners=False maps to [-1, 1].

    Args:
        uv: (..., 2) pixels (u right, v down).

    Returns:
        (..., 2) in [-1, 1] inside the map.
    """
    scale = uv.new_tensor([2.0 / width, 2.0 / height])
    return uv * scale - 1.0


def bilinear_sample(feature_map: Tensor, uv: Tensor) -> Tensor:
    """Sample a feature map bilinearly at pixel coordinates, zero outside the map.

    Args:
        feature_map: (B, C, H, W).
        uv: (B, Q, P, 2) pixels in the map's own pixel grid (u right, v down; pixel (i, j) centre at
            (j + 0.5, i + 0.5)).

    Returns:
        (B, Q, P, C): exact bilinear interpolation of the pixel-centre values; samples within half a
        pixel of the border blend with zero padding, samples a pixel or more outside are 0.
    """
    if feature_map.dim() != 4 or uv.dim() != 4 or uv.shape[-1] != 2:
        raise ValueError(f"expected (B,C,H,W) and (B,Q,P,2), got {tuple(feature_map.shape)} and {tuple(uv.shape)}")
    H, W = feature_map.shape[-2:]
    grid = pixels_to_grid(uv.to(feature_map.dtype), H, W)
    out = F.grid_sample(feature_map, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
    return out.permute(0, 2, 3, 1)

