"""Point-MAE style patch grouping: FPS centres + KNN neighbourhoods (pure torch)."""

from __future__ import annotations

import torch
from torch import Tensor

from clar_rl.ops._fps import Backend, farthest_point_sample
from clar_rl.ops._knn import knn_indices


def gather_points(points: Tensor, idx: Tensor) -> Tensor:
    """Gather points along the point axis.

    Args:
        points: (B, N, C).
        idx: (B, *S) int64 into N.

    Returns:
        (B, *S, C).
    """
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
    backend: Backend = "auto",
) -> tuple[Tensor, Tensor]:
    """The weight-free half of patch grouping: FPS centres and their k nearest points, as indices.

    Args:
        points: (..., N, 3+) world metres (only xyz is read).
        num_groups, group_size, valid, backend: as :func:`group_patches`.

    Returns:
        center_idx: (..., G) int64 into N (the FPS centres).
        idx: (..., G, K) int64 into N (each centre's K nearest points, the centre itself first).
    """
    lead, N, C = points.shape[:-2], points.shape[-2], points.shape[-1]
    flat = points.reshape(-1, N, C)
    flat_valid = None if valid is None else valid.reshape(-1, N)
    center_idx = farthest_point_sample(flat, num_groups, valid=flat_valid, backend=backend)
    centers = gather_points(flat[..., :3], center_idx)
    idx = knn_indices(centers, flat[..., :3], group_size, valid=flat_valid)
    return center_idx.reshape(*lead, num_groups), idx.reshape(*lead, num_groups, group_size)


def patches_from_indices(points: Tensor, center_idx: Tensor, idx: Tensor) -> tuple[Tensor, Tensor]:
    """Patches of ``points`` from :func:`patch_indices`' output (e.g. cached per frame): the same
    tensors, bit for bit, as :func:`group_patches` on the same cloud.

    Args:
        points: (..., N, C) world metres (xyz first).
        center_idx: (..., G) integer indices into N (any integer dtype).
        idx: (..., G, K) integer indices into N.

    Returns:
        centers: (..., G, 3) world metres.
        patches: (..., G, K, C), xyz relative to the patch centre (metres).
    """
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
    backend: Backend = "auto",
) -> tuple[Tensor, Tensor, Tensor]:
    """Split each cloud into patches: FPS centres, their k nearest points, centre-relative
    (:func:`patch_indices`, then :func:`patches_from_indices`).

    Args:
        points: (..., N, 3) world metres. (Extra channels (..., N, C>3) are grouped too; only the
            first 3 are made centre-relative.)
        num_groups: G, number of patches (FPS centres).
        group_size: K, points per patch (KNN of each centre, the centre itself first).
        valid: optional (..., N) bool; invalid points are neither centres nor patch members.
        backend: FPS backend, see ``farthest_point_sample``.

    Returns:
        centers: (..., G, 3) world metres.
        patches: (..., G, K, C) with xyz relative to the patch centre (metres).
        idx: (..., G, K) int64 into N.
    """
    center_idx, idx = patch_indices(points, num_groups, group_size, valid=valid, backend=backend)
    centers, patches = patches_from_indices(points, center_idx, idx)
    return centers, patches, idx
