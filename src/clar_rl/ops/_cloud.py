"""Calibrated depth views to one fixed-size world-frame point cloud (pure torch).

The one implementation behind the point-cloud transforms (``DepthToPointCloud`` ->
``FusePointClouds`` -> ``CropWorkspace`` -> ``FarthestPointSample``), the pre-training data builder
and the RH20T adapter, so an encoder pre-trained on the builder's clouds sees the same clouds in an
agent. Stages, each usable alone::

    back_project  per view: depth (*B, H, W) -> world points (*B, H*W, 3), valid, colours
    fuse          concatenate the views (already in one world frame)
    crop          keep the points inside a world box and above the table plane
    sample        compact the valid points to the front, farthest point sample N of them

and :func:`depth_to_cloud` runs them in that order. The transforms call the stages on the same
tensors in the same order, so for the same images they give bit-identical clouds.

Conventions: ``docs/CONTRACTS.md`` (metres, MuJoCo camera frame, pixel centres at +0.5).
"""

from __future__ import annotations

import operator
from collections.abc import Sequence
from typing import NamedTuple

import torch
from torch import Tensor

from clar_rl.ops._camera import check_camera_inputs, depth_to_points
from clar_rl.ops._fps import farthest_point_sample

__all__ = [
    "Cloud",
    "back_project",
    "check_box",
    "check_num_points",
    "compact_valid",
    "crop",
    "depth_to_cloud",
    "fuse",
    "sample",
]


class Cloud(NamedTuple):
    """A fixed-size cloud.

    Attributes:
        points: (*B, N, 3) float world metres (``(*B, N, 6)`` xyz + rgb when asked for as one tensor).
        colors: (*B, N, 3) float32 rgb in [0, 1], or None without rgb.
        num_valid: (*B,) int64 distinct points in the cloud, ``min(kept points, N)``; below N the
            cloud repeats its points cyclically.
    """

    points: Tensor
    colors: Tensor | None
    num_valid: Tensor


def check_num_points(num_points, name: str = "num_points") -> int:
    """``num_points`` as an int, or ``ValueError`` if it is not a positive integer (2.5, "1024", True)."""
    if isinstance(num_points, bool):
        raise ValueError(f"{name} must be a positive integer (points per cloud), got {num_points!r}")
    try:
        n = operator.index(num_points)  # ints and integer tensors/numpy scalars; never rounds a float
    except TypeError:
        raise ValueError(
            f"{name} must be a positive integer (points per cloud), got {num_points!r} "
            f"({type(num_points).__name__}); pass an int such as 1024"
        ) from None
    if n < 1:
        raise ValueError(f"{name} must be a positive integer (points per cloud), got {n}")
    return int(n)


def back_project(
    depth: Tensor,
    intrinsics: Tensor,
    extrinsics: Tensor,
    *,
    rgb: Tensor | None = None,
    max_depth: float | None = None,
) -> tuple[Tensor, Tensor, Tensor | None]:
    """One view's world-frame points (``clar_rl.ops._camera.depth_to_points``) and colours.

    Args:
        depth: (*B, H, W) float metres along the camera axis, 0 = miss.
        intrinsics: (*B, 3, 3) pinhole K in pixels; extrinsics: (*B, 4, 4) camera-to-world.
        rgb: optional (*B, H, W, 3) uint8.
        max_depth: optional far limit, metres.

    Returns:
        points (*B, H*W, 3) world metres (0 where invalid), valid (*B, H*W) bool, colors
        (*B, H*W, 3) float32 in [0, 1] or None.
    """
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
    """Concatenate views already in one world frame.

    Args:
        points: per view (*B, M_v, 3); valid: per view (*B, M_v) bool; colors: optional per view
            (*B, M_v, 3), appended to each point as channels 3:6.

    Returns:
        points (*B, M, 3|6) with M = sum M_v, valid (*B, M); invalid points stay in place.
    """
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
    low: Sequence[float] | Tensor | None = None,
    high: Sequence[float] | Tensor | None = None,
    table_z: float | None = None,
    cameras: object = None,
) -> Tensor:
    """``valid & low <= xyz <= high & z > table_z`` (each bound optional).

    Args:
        points: (*B, M, C>=3) world metres; valid: (*B, M) bool.
        low, high: (3,) box corners, world metres; table_z: points with ``z <= table_z`` are removed.
        cameras: named in the error message only (a zero-argument callable is called only then).

    Returns:
        valid (*B, M) bool.

    Raises:
        ValueError: a batch row keeps no point (names the rows, the box and ``cameras``), rather
        than an empty cloud going on; or ``low >= high`` on some axis.
    """
    lo, hi = check_box(low, high)
    xyz = points[..., :3]
    if lo is not None:
        valid = valid & (xyz >= lo.to(xyz.device, xyz.dtype)).all(-1)
    if hi is not None:
        valid = valid & (xyz <= hi.to(xyz.device, xyz.dtype)).all(-1)
    if table_z is not None:
        valid = valid & (xyz[..., 2] > table_z)
    empty = ~valid.any(-1)
    if bool(empty.any()):
        rows = empty.reshape(-1).nonzero().flatten().tolist()
        if callable(cameras):
            cameras = cameras()
        raise ValueError(
            f"the crop left no point in batch rows {rows[:10]}{'...' if len(rows) > 10 else ''}: box "
            f"low={None if lo is None else lo.tolist()} high={None if hi is None else hi.tolist()} "
            f"table_z={table_z}, cameras={cameras if cameras is not None else 'unknown'}; "
            "widen the box or check the cameras"
        )
    return valid


def compact_valid(points: Tensor, valid: Tensor) -> tuple[Tensor, Tensor]:
    """Move each row's valid points to the front, keeping their order, and drop the columns past the
    largest valid count.

    A cropped camera cloud is mostly invalid (misses, table, outside the box); FPS cost grows with
    the number of columns, so this pays for itself. The stable order keeps FPS's start point (first
    valid point) and its lowest-index tie rule, so the sampled points are the same as without it.

    Args:
        points: (B, M, C); valid: (B, M) bool.
    Returns:
        points (B, M', C), valid (B, M') with M' = max_b valid[b].sum() (unchanged when that is at
        least 3/4 of M).
    """
    m_keep = int(valid.sum(-1).max())
    if m_keep >= points.shape[1] * 0.75:
        return points, valid
    order = torch.argsort((~valid).to(torch.uint8), dim=1, stable=True)[:, :m_keep]
    pts = torch.gather(points, 1, order.unsqueeze(-1).expand(-1, -1, points.shape[-1]))
    return pts, torch.gather(valid, 1, order)


def sample(points: Tensor, valid: Tensor | None, num_points: int, *, backend: str = "auto") -> tuple[Tensor, Tensor]:
    """A fixed-size cloud by farthest point sampling of the valid points (``clar_rl.ops._fps``).

    Start: the first valid point; fewer valid points than ``num_points``: the distinct picks, then
    repeated cyclically.

    Args:
        points: (*B, M, C) (C = 3 xyz, or more channels carried along); valid: (*B, M) bool or None
            (every finite point).

    Returns:
        points (*B, N, C), num_valid (*B,) int64 = ``min(valid points, N)``, the distinct points.
    """
    n = num_points  # checked where it entered (CloudSpec, a config); FPS refuses a non-count
    batch, (m, c) = points.shape[:-2], points.shape[-2:]
    flat = points.reshape(-1, m, c)
    fvalid = None if valid is None else valid.reshape(-1, m)
    if fvalid is not None:
        flat, fvalid = compact_valid(flat, fvalid)
    idx = farthest_point_sample(flat, n, valid=fvalid, backend=backend)
    out = torch.gather(flat, 1, idx.unsqueeze(-1).expand(-1, -1, c))
    nvalid = fvalid.sum(-1) if fvalid is not None else torch.full((flat.shape[0],), m, device=points.device)
    return out.reshape(*batch, n, c), nvalid.clamp(max=n).reshape(batch).to(torch.int64)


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
    backend: str = "auto",
    cameras: object = None,
) -> Cloud:
    """One fixed-size world-frame cloud per sample from all of its views.

    Back-projects each view, fuses the views, crops to ``low <= xyz <= high`` and ``z > table_z``
    (each bound optional; per-task boxes: :func:`clar_rl.envs._tasks.workspace_for_task`) and
    samples ``num_points`` by FPS. Exactly the transform chain's steps.

    Args:
        depth: (*B, V, H, W) float metres along the camera axis, 0 = miss.
        intrinsics: (*B, V, 3, 3) pinhole K in pixels (centres at +0.5).
        extrinsics: (*B, V, 4, 4) camera-to-world (MuJoCo camera frame).
        num_points: N, a positive int.
        rgb: optional (*B, V, H, W, 3) uint8: the cloud's colours.
        max_depth: optional far limit, metres.
        backend: FPS backend (``clar_rl.ops._fps``).
        cameras: view names, used in error messages only.

    Returns:
        :class:`Cloud`: points (*B, N, 3) world metres, colors (*B, N, 3) float32 in [0, 1] or
        None, num_valid (*B,) int64.
    """
    n = num_points
    if depth.dim() < 3:
        raise ValueError(f"depth must be (*B, V, H, W) (V views), got {tuple(depth.shape)}")
    check_camera_inputs(depth, intrinsics, extrinsics)
    views = depth.shape[-3]
    pts, valid, cols = [], [], []
    for v in range(views):
        p, ok, c = back_project(
            depth[..., v, :, :], intrinsics[..., v, :, :], extrinsics[..., v, :, :],
            rgb=None if rgb is None else rgb[..., v, :, :, :], max_depth=max_depth,
        )
        pts.append(p)
        valid.append(ok)
        cols.append(c)
    fused, ok = fuse(pts, valid, cols if rgb is not None else None)
    ok = crop(fused, ok, low=low, high=high, table_z=table_z, cameras=cameras if cameras is not None else f"{views} views")
    out, nvalid = sample(fused, ok, n, backend=backend)
    if rgb is None:
        return Cloud(out, None, nvalid)
    return Cloud(out[..., :3], out[..., 3:], nvalid)
