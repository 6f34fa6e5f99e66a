"""K nearest neighbours and the Chamfer distance, by exact squared distances (pure torch)."""

from __future__ import annotations

import math

import torch
from torch import Tensor

# upper bound on the (B, G_chunk, M) temporaries of one query chunk, in elements
_MAX_CHUNK_ELEMENTS = 1 << 24


def pairwise_sq_dist(a: Tensor, b: Tensor) -> Tensor:
    """Exact squared distances (..., N, M) of a (..., N, 3) and b (..., M, 3), by differences (the
    |a|^2 + |b|^2 - 2ab expansion's cancellation can reorder near neighbours)."""
    diff = a.unsqueeze(-2) - b.unsqueeze(-3)
    return diff.square().sum(-1)


def knn_indices(query: Tensor, points: Tensor, k: int, *, valid: Tensor | None = None) -> Tensor:
    """Indices (..., G, k) int64 into M of the k nearest ``points`` (..., M, 3) to each ``query``
    (..., G, 3), nearest first (ties arbitrary); ``valid`` (..., M): False (or non-finite) points are
    never chosen. Raises ValueError where k < 1 or k exceeds the valid points of a row."""
    M = points.shape[-2]
    if k < 1 or k > M:
        raise ValueError(f"k must be in [1, {M}], got {k}")
    usable = torch.isfinite(points).all(-1)
    if valid is not None:
        usable = usable & valid.to(torch.bool)
    if valid is not None or not bool(usable.all()):
        n_usable = int(usable.sum(-1).min())
        if n_usable < k:
            raise ValueError(f"knn_indices: k={k} but a row has only {n_usable} valid points")
    G = query.shape[-2]
    batch = math.prod(torch.broadcast_shapes(query.shape[:-2], points.shape[:-2]))
    chunk = max(1, _MAX_CHUNK_ELEMENTS // max(1, batch * M * 3))
    parts = [_knn_chunk(query[..., s : s + chunk, :], points, k, usable) for s in range(0, G, chunk)]
    return parts[0] if len(parts) == 1 else torch.cat(parts, dim=-2)


def _knn_chunk(query: Tensor, points: Tensor, k: int, usable: Tensor) -> Tensor:
    """KNN of a chunk of queries (..., g, 3) -> (..., g, k)."""
    d2 = pairwise_sq_dist(query, points)
    d2 = d2.masked_fill(~usable.unsqueeze(-2) | torch.isnan(d2), float("inf"))
    return d2.topk(k, dim=-1, largest=False, sorted=True).indices


def chamfer_l2(a: Tensor, b: Tensor) -> Tensor:
    """Symmetric squared-L2 Chamfer distance (Point-MAE's ``ChamferDistanceL2``) of a (..., N, 3) and
    b (..., M, 3) metres: ``mean_i min_j |a_i - b_j|^2 + mean_j min_i |a_i - b_j|^2``, (...,) m^2."""
    d2 = pairwise_sq_dist(a, b)
    return d2.min(dim=-1).values.mean(-1) + d2.min(dim=-2).values.mean(-1)
