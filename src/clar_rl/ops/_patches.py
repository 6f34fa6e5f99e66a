"""Point-MAE style patch grouping: FPS centres + KNN neighbourhoods (pure torch)."""

from __future__ import annotations

import torch
from torch import Tensor

from clar_rl.ops._fps import farthest_point_sample
from clar_rl.ops._knn import knn_indices


def gather_points(points: Tensor, idx: Tensor) -> Tensor:
    """points (B, N, C), idx (B, *S) int64 into N -> (B, *S, C)."""
    B, N, C = points.shape
    flat = idx.reshape(B, -1)
    out = points.gather(1, flat.unsqueeze(-1).expand(-1, -1, C))
    return out.reshape(*idx.shape, C)


def patch_indices(
    points: Tensor,
    num_groups: int,
    group_size: int,
    *,
    valid: Tensor | None = None,
) -> tuple[Tensor, Tensor]:
    """The indices of :func:`group_patches` (only xyz read): center_idx (..., G) int64 into N, the FPS
    centres, and idx (..., G, K) int64, each centre's K nearest points (the centre first)."""
    lead, N, C = points.shape[:-2], points.shape[-2], points.shape[-1]
    flat = points.reshape(-1, N, C)
    flat_valid = None if valid is None else valid.reshape(-1, N)
    center_idx = farthest_point_sample(flat, num_groups, valid=flat_valid)
    centers = gather_points(flat[..., :3], center_idx)
    idx = knn_indices(centers, flat[..., :3], group_size, valid=flat_valid)
    return center_idx.reshape(*lead, num_groups), idx.reshape(*lead, num_groups, group_size)


def patches_from_indices(points: Tensor, center_idx: Tensor, idx: Tensor) -> tuple[Tensor, Tensor]:
    """Patches of ``points`` (..., N, C) from :func:`patch_indices`' output (any integer dtype): the
    centers and patches of :func:`group_patches`, bit for bit."""
    lead, N, C = points.shape[:-2], points.shape[-2], points.shape[-1]
    G, K = idx.shape[-2], idx.shape[-1]
    flat = points.reshape(-1, N, C)
    centers = gather_points(flat[..., :3], center_idx.reshape(-1, G).long())
    patches = gather_points(flat, idx.reshape(-1, G, K).long())
    xyz = patches[..., :3] - centers.unsqueeze(-2)
    patches = xyz if C == 3 else torch.cat((xyz, patches[..., 3:]), dim=-1)
    return centers.reshape(*lead, G, 3), patches.reshape(*lead, G, K, C)


def group_patches(
    points: Tensor,
    num_groups: int,
    group_size: int,
    *,
    valid: Tensor | None = None,
) -> tuple[Tensor, Tensor, Tensor]:
    """Split each cloud (..., N, C) world metres into ``num_groups`` patches: FPS centres and their
    ``group_size`` nearest points (``valid`` (..., N): invalid points are neither) -> centers
    (..., G, 3) world metres, patches (..., G, K, C) (xyz relative to the centre, metres) and idx
    (..., G, K) int64 into N."""
    center_idx, idx = patch_indices(points, num_groups, group_size, valid=valid)
    centers, patches = patches_from_indices(points, center_idx, idx)
    return centers, patches, idx
