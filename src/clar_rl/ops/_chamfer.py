"""Chamfer distance (pure torch)."""

from __future__ import annotations

from torch import Tensor

from clar_rl.ops._knn import pairwise_sq_dist


def chamfer_l2(a: Tensor, b: Tensor) -> Tensor:
    """Symmetric squared-L2 Chamfer distance (Point-MAE's ``ChamferDistanceL2``) of a (..., N, 3) and
    b (..., M, 3) metres: ``mean_i min_j |a_i - b_j|^2 + mean_j min_i |a_i - b_j|^2``, (...,) m^2."""
    d2 = pairwise_sq_dist(a, b)
    return d2.min(dim=-1).values.mean(-1) + d2.min(dim=-2).values.mean(-1)
