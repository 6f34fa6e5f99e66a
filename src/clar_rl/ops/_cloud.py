"""Calibrated depth views to one fixed-size world-frame point cloud (pure torch).

The one implementation behind the point-cloud transforms, the pre-training data builder and the
RH20T adapter: ``back_project`` (per view) -> ``fuse`` -> ``crop`` -> ``sample`` (FPS), run in that
order by :func:`depth_to_cloud` and by the transforms, so both give bit-identical clouds.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import torch
from torch import Tensor

from clar_rl.ops._camera import check_camera_inputs, depth_to_points
from clar_rl.ops._fps import farthest_point_sample


class Cloud(NamedTuple):
    """A fixed-size cloud: points (*B, N, 3) world metres, colors (*B, N, 3) float32 rgb in [0, 1]
    or None, num_valid (*B,) int64 distinct points (below N the cloud repeats them cyclically)."""

    points: Tensor
    colors: Tensor | None
    num_valid: Tensor


def back_project(
    depth: Tensor,
    intrinsics: Tensor,
    extrinsics: Tensor,
    *,
    rgb: Tensor | None = None,
    max_depth: float | None = None,
) -> tuple[Tensor, Tensor, Tensor | None]:
    """One view's world-frame points (:func:`~clar_rl.ops.depth_to_points`) and colours (``rgb``
    (*B, H, W, 3) uint8) -> points (*B, H*W, 3) world metres (0 where invalid), valid (*B, H*W)
    bool, colors (*B, H*W, 3) float32 in [0, 1] or None."""
    check_camera_inputs(depth, intrinsics, extrinsics)
    batch, (h, w) = depth.shape[:-2], depth.shape[-2:]
    if intrinsics.shape[:-2] != batch or extrinsics.shape[:-2] != batch:
        raise ValueError(
            f"one camera per depth image: depth {tuple(depth.shape)} needs intrinsics {(*batch, 3, 3)} and extrinsics "
            f"{(*batch, 4, 4)}, got {tuple(intrinsics.shape)} and {tuple(extrinsics.shape)}"
        )
    pts, valid = depth_to_points(
        depth.reshape(-1, h, w), intrinsics.reshape(-1, 3, 3), extrinsics.reshape(-1, 4, 4), max_depth=max_depth
    )
    colors = None
    if rgb is not None:
        if rgb.shape != (*batch, h, w, 3):
            raise ValueError(f"rgb must be {(*batch, h, w, 3)} to match depth {tuple(depth.shape)}, got {tuple(rgb.shape)}")
        colors = rgb.reshape(*batch, h * w, 3).to(torch.float32) / 255.0
    return pts.reshape(*batch, h * w, 3), valid.reshape(*batch, h * w), colors


def fuse(
    points: Sequence[Tensor], valid: Sequence[Tensor], colors: Sequence[Tensor] | None = None
) -> tuple[Tensor, Tensor]:
    """Concatenate views already in one world frame: per view points (*B, M_v, 3), valid (*B, M_v),
    optional colors (*B, M_v, 3) (channels 3:6) -> points (*B, M, 3|6), valid (*B, M)."""
    if colors is not None:
        points = [torch.cat([p, c], dim=-1) for p, c in zip(points, colors, strict=True)]
    return torch.cat(list(points), dim=-2), torch.cat(list(valid), dim=-1)


def check_box(low, high) -> tuple[Tensor | None, Tensor | None]:
    """Crop box corners as (3,) float32 tensors (None stays None); ``ValueError`` unless each is
    ``(x, y, z)`` and ``low < high`` on every axis."""
    out = []
    for name, bound in (("low", low), ("high", high)):
        t = None if bound is None else torch.as_tensor(bound, dtype=torch.float32).cpu()
        if t is not None and t.shape != (3,):
            raise ValueError(f"crop {name} must be (x, y, z) in world metres, got {bound!r}")
        out.append(t)
    lo, hi = out
    if lo is not None and hi is not None and bool((lo >= hi).any()):
        raise ValueError(f"crop box needs low < high in x, y, z; got low={lo.tolist()}, high={hi.tolist()}")
    return lo, hi


def crop(
    points: Tensor,
    valid: Tensor,
    *,
    low: Tensor | None = None,
    high: Tensor | None = None,
    table_z: float | None = None,
    cameras: object = None,
) -> Tensor:
    """``valid & low <= xyz <= high & z > table_z`` (each bound optional) of points (*B, M, C>=3)
    world metres -> valid (*B, M); ``low``, ``high``: :func:`check_box`'s. ``cameras``: named in the
    error only. Raises ValueError where a batch row keeps no point."""
    xyz = points[..., :3]
    if low is not None:
        valid = valid & (xyz >= low.to(xyz.device, xyz.dtype)).all(-1)
    if high is not None:
        valid = valid & (xyz <= high.to(xyz.device, xyz.dtype)).all(-1)
    if table_z is not None:
        valid = valid & (xyz[..., 2] > table_z)
    empty = ~valid.any(-1)
    if bool(empty.any()):
        rows = empty.reshape(-1).nonzero().flatten().tolist()
        raise ValueError(
            f"the crop left no point in batch rows {rows[:10]}{'...' if len(rows) > 10 else ''}: box "
            f"low={None if low is None else low.tolist()} high={None if high is None else high.tolist()} "
            f"table_z={table_z}, cameras={cameras if cameras is not None else 'unknown'}; "
            "widen the box or check the cameras"
        )
    return valid


def compact_valid(points: Tensor, valid: Tensor) -> tuple[Tensor, Tensor]:
    """Move each row's valid points (B, M) to the front, keeping their order, and drop the columns
    past the largest valid count M' (unchanged when M' >= 3/4 M): FPS gets cheaper, and the stable
    order keeps its start point and tie rule, so it samples the same points."""
    m_keep = int(valid.sum(-1).max())
    if m_keep >= points.shape[1] * 0.75:
        return points, valid
    order = torch.argsort((~valid).to(torch.uint8), dim=1, stable=True)[:, :m_keep]
    pts = torch.gather(points, 1, order.unsqueeze(-1).expand(-1, -1, points.shape[-1]))
    return pts, torch.gather(valid, 1, order)


def sample(points: Tensor, valid: Tensor | None, num_points: int, *, backend: str = "auto") -> tuple[Tensor, Tensor]:
    """Farthest point sample ``num_points`` of the valid points (*B, M) (None: every finite point)
    of ``points`` (*B, M, C) -> points (*B, N, C), num_valid (*B,) int64 = ``min(valid points, N)``."""
    batch, (m, c) = points.shape[:-2], points.shape[-2:]
    flat = points.reshape(-1, m, c)
    fvalid = None if valid is None else valid.reshape(-1, m)
    if fvalid is not None:
        flat, fvalid = compact_valid(flat, fvalid)
    idx = farthest_point_sample(flat, num_points, valid=fvalid, backend=backend)
    out = torch.gather(flat, 1, idx.unsqueeze(-1).expand(-1, -1, c))
    nvalid = fvalid.sum(-1) if fvalid is not None else torch.full((flat.shape[0],), m, device=points.device)
    return out.reshape(*batch, num_points, c), nvalid.clamp(max=num_points).reshape(batch).to(torch.int64)


def depth_to_cloud(
    depth: Tensor,
    intrinsics: Tensor,
    extrinsics: Tensor,
    *,
    num_points: int,
    rgb: Tensor | None = None,
    low: Sequence[float] | Tensor | None = None,
    high: Sequence[float] | Tensor | None = None,
    table_z: float | None = None,
    max_depth: float | None = None,
    cameras: object = None,
) -> Cloud:
    """One fixed-size world-frame :class:`Cloud` of ``num_points`` per sample from its V views, by
    the transform chain's steps: depth (*B, V, H, W) float metres along the camera axis (0 = miss),
    intrinsics (*B, V, 3, 3) pixels, extrinsics (*B, V, 4, 4) camera-to-world, optional rgb
    (*B, V, H, W, 3) uint8 (the colours); the optional crop ``low``, ``high``, ``table_z`` and far
    limit ``max_depth`` in metres; ``cameras``: view names, for error messages only."""
    if depth.dim() < 3:
        raise ValueError(f"depth must be (*B, V, H, W) (V views), got {tuple(depth.shape)}")
    low, high = check_box(low, high)
    views = depth.shape[-3]
    pts, valid, cols = zip(*(back_project(depth[..., v, :, :], intrinsics[..., v, :, :], extrinsics[..., v, :, :],
                                          rgb=None if rgb is None else rgb[..., v, :, :, :], max_depth=max_depth)
                             for v in range(views)))
    fused, ok = fuse(pts, valid, cols if rgb is not None else None)
    ok = crop(fused, ok, low=low, high=high, table_z=table_z, cameras=cameras if cameras is not None else f"{views} views")
    out, nvalid = sample(fused, ok, num_points)
    if rgb is None:
        return Cloud(out, None, nvalid)
    return Cloud(out[..., :3], out[..., 3:], nvalid)
