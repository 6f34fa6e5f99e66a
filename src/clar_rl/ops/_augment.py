"""Cloud augmentations for camera robustness (pure torch): small rigid jitter, point dropout, cut-outs.

Clouds are ``(B, N, C)`` (xyz world metres first, then features that move with their point).
Dropout and cut-outs keep ``N``: a removed point becomes a copy of a kept point of its row, as a
cloud with fewer distinct points than ``N`` repeats points. Deterministic given ``generator``.
Points and settings are checked once, by :class:`CloudAugment`.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from clar_rl.core import check_fields, check_int, check_number


def _rand(shape, points: Tensor, generator: torch.Generator | None) -> Tensor:
    return torch.rand(shape, generator=generator, device=points.device, dtype=points.dtype)


def refill(points: Tensor, keep: Tensor, generator: torch.Generator | None = None) -> Tensor:
    """Replace the points (B, N, C) where ``keep`` (B, N) is False by uniformly drawn kept points of
    the same row (at least one per row)."""
    count = keep.sum(dim=1)  # (B,)
    # kept positions first (stable), then pick among the first count[b] of them
    order = torch.argsort((~keep).to(torch.int8), dim=1, stable=True)  # (B, N)
    pick = (_rand(keep.shape, points, generator) * count[:, None]).long().clamp_max(count[:, None] - 1)
    source = torch.where(keep, torch.arange(keep.shape[1], device=keep.device).expand_as(keep),
                         torch.gather(order, 1, pick))
    return torch.gather(points, 1, source.unsqueeze(-1).expand_as(points))


def _axis_angle_matrix(axis: Tensor, angle: Tensor) -> Tensor:
    """Rodrigues: (B, 3) unit axes, (B,) radians -> (B, 3, 3) rotations."""
    x, y, z = axis.unbind(-1)
    zero = torch.zeros_like(x)
    k = torch.stack((zero, -z, y, z, zero, -x, -y, x, zero), dim=-1).reshape(-1, 3, 3)
    eye = torch.eye(3, dtype=axis.dtype, device=axis.device).expand_as(k)
    s, c = torch.sin(angle)[:, None, None], torch.cos(angle)[:, None, None]
    return eye + s * k + (1 - c) * (k @ k)


def rigid_jitter(
    points: Tensor,
    *,
    max_rotation_deg: float = 3.0,
    max_translation: float = 0.01,
    generator: torch.Generator | None = None,
) -> Tensor:
    """One small random rigid motion per cloud (B, N, C) about its centroid: a uniformly random axis,
    an angle uniform in ``[0, max_rotation_deg]``, a translation uniform in ``[-max_translation,
    max_translation]^3`` metres. Features after xyz are unchanged."""
    B = points.shape[0]
    u = _rand((B, 6), points, generator)
    axis = torch.randn(B, 3, generator=generator, device=points.device, dtype=points.dtype)
    axis = axis / axis.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    R = _axis_angle_matrix(axis, u[:, 0] * math.radians(max_rotation_deg))  # (B, 3, 3)
    t = (2 * u[:, 1:4] - 1) * max_translation  # (B, 3)
    xyz = points[..., :3]
    centre = xyz.mean(dim=1, keepdim=True)
    moved = (xyz - centre) @ R.transpose(-1, -2) + centre + t[:, None]
    return torch.cat((moved, points[..., 3:]), dim=-1)


def point_dropout(points: Tensor, ratio: float = 0.1, *, generator: torch.Generator | None = None) -> Tensor:
    """Drop ``round(ratio * N)`` random points of each cloud (at most ``N - 1``, ``ratio`` in [0, 1)),
    refilled by :func:`refill`."""
    B, N = points.shape[:2]
    drop = min(round(ratio * N), N - 1)
    if drop == 0:
        return points.clone()
    rank = torch.argsort(_rand((B, N), points, generator), dim=1)  # a random permutation per row
    return refill(points, rank >= drop, generator)


def cutout(
    points: Tensor,
    *,
    num_regions: int = 1,
    radius: float = 0.05,
    min_keep: float = 0.5,
    generator: torch.Generator | None = None,
) -> Tensor:
    """Occlusion-like holes: remove every point within ``radius`` metres of ``num_regions`` centres
    per cloud, drawn among its points, refilled by :func:`refill`. A row that would keep fewer than
    ``ceil(min_keep * N)`` points is left whole."""
    B, N = points.shape[:2]
    xyz = points[..., :3]
    idx = (_rand((B, num_regions), points, generator) * N).long().clamp_max(N - 1)
    centres = torch.gather(xyz, 1, idx.unsqueeze(-1).expand(B, num_regions, 3))  # (B, R, 3)
    # exact differences, not cdist (its matmul path rounds at ~1e-8 and would blur the ball's edge)
    inside = ((xyz[:, :, None, :] - centres[:, None, :, :]).norm(dim=-1) < radius).any(dim=-1)  # (B, N)
    keep = ~inside
    keep |= (keep.sum(dim=1) < math.ceil(min_keep * N))[:, None]  # too few kept: the row stays whole
    return refill(points, keep, generator)


@dataclass(frozen=True)
class CloudAugment:
    """:func:`rigid_jitter` (``jitter_rot_deg`` degrees, ``jitter_trans_m`` metres), then
    :func:`point_dropout` (``dropout``), then :func:`cutout` (``cutout_regions``, ``cutout_radius_m``
    metres, ``cutout_min_keep``), each skipped when zero. All zero (the default): the clouds
    themselves are returned (no copy, no random draw)."""

    jitter_rot_deg: float = 0.0
    jitter_trans_m: float = 0.0
    dropout: float = 0.0
    cutout_regions: int = 0
    cutout_radius_m: float = 0.05
    cutout_min_keep: float = 0.5

    def __post_init__(self) -> None:
        for name in ("jitter_rot_deg", "jitter_trans_m", "dropout", "cutout_radius_m", "cutout_min_keep"):
            check_number(f"augment.{name}", getattr(self, name), low=0)
        if not self.dropout < 1.0:
            raise ValueError(f"augment.dropout must be in [0, 1) (the fraction of points dropped), got {self.dropout!r}")
        r = check_int("augment.cutout_regions", self.cutout_regions, low=0)
        if not 0.0 < self.cutout_min_keep <= 1.0:
            raise ValueError(f"augment.cutout_min_keep must be in (0, 1], got {self.cutout_min_keep!r}")
        if r > 0 and self.cutout_radius_m <= 0:
            raise ValueError(f"augment.cutout_radius_m must be > 0 with cutout_regions={r}, got {self.cutout_radius_m!r}")

    @classmethod
    def from_any(cls, value: "CloudAugment | dict[str, Any] | None") -> "CloudAugment":
        """``None`` (off), a mapping of the fields (a config file's), or an instance."""
        if value is None or isinstance(value, cls):
            return cls() if value is None else value
        return cls(**check_fields("", value, [f.name for f in dataclasses.fields(cls)], "augment"))

    @property
    def enabled(self) -> bool:
        """Whether any augmentation changes the clouds."""
        return (self.jitter_rot_deg > 0 or self.jitter_trans_m > 0 or self.dropout > 0 or self.cutout_regions > 0)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def __call__(self, points: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """(B, N, C) clouds -> (B, N, C) augmented clouds (independent draws per cloud)."""
        if not self.enabled:
            return points
        if points.dim() != 3 or points.shape[-1] < 3:
            raise ValueError(f"points must be (B, N, C >= 3) with xyz first, got shape {tuple(points.shape)}")
        if not torch.is_floating_point(points):
            raise TypeError(f"points must be floating point, got {points.dtype}")
        if self.jitter_rot_deg > 0 or self.jitter_trans_m > 0:
            points = rigid_jitter(points, max_rotation_deg=self.jitter_rot_deg, max_translation=self.jitter_trans_m,
                                  generator=generator)
        if self.dropout > 0:
            points = point_dropout(points, self.dropout, generator=generator)
        if self.cutout_regions > 0:
            points = cutout(points, num_regions=self.cutout_regions, radius=self.cutout_radius_m,
                            min_keep=self.cutout_min_keep, generator=generator)
        return points
