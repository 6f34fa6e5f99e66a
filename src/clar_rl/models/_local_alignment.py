"""CLAR's local (patch-to-pixel) alignment (the paper's "Adaptive Fine-Grained Cross-Modal
Alignment"): which patches a view sees, and deformable attention over its feature map."""

from __future__ import annotations

import math

import torch
from torch import nn

from clar_rl.models._encoder import _no_autocast
from clar_rl.ops import bilinear_sample, project_points


def patch_view_validity(centers: torch.Tensor, intrinsics: torch.Tensor, extrinsics: torch.Tensor, depth: torch.Tensor | None,
                        *, image_size: tuple[int, int], occlusion_tolerance: float = 0.02,
                        miss_is_visible: bool = True) -> dict[str, torch.Tensor]:
    """Project patch centres into one view per sample and decide which may be aligned.

    Args:
        centers: (B, G, 3) world metres.
        intrinsics (B, 3, 3), extrinsics (B, 4, 4) camera-to-world of the chosen view.
        depth: (B, H, W) metres along the camera axis, 0 = miss; None skips the occlusion test.
        image_size: (H, W) of the view.
    Returns dict of (B, G) tensors: ``uv`` (B, G, 2) image pixels, ``cam_depth``, and bool masks
    ``valid``, ``out_of_image`` (behind the camera or outside [0, W) x [0, H)), ``occluded``
    (cam_depth > view depth at the centre's pixel + tolerance), ``miss`` (no view depth there;
    valid iff ``miss_is_visible``).
    """
    H, W = image_size
    with _no_autocast(centers.device):
        uv, cam_depth = project_points(centers.float(), intrinsics.float(), extrinsics.float())
    u, v = uv[..., 0], uv[..., 1]
    inside = (cam_depth > 0) & (u >= 0) & (u < W) & (v >= 0) & (v < H) & torch.isfinite(uv).all(-1)
    occluded = miss = torch.zeros_like(inside)
    if depth is not None:
        # depth of the pixel that contains the centre (pixel (i, j) spans u in [j, j+1))
        j = u.floor().clamp(0, W - 1).long()
        i = v.floor().clamp(0, H - 1).long()
        b = torch.arange(centers.shape[0], device=centers.device)[:, None].expand_as(i)
        scene = depth[b, i, j]
        no_depth = ~(torch.isfinite(scene) & (scene > 0))
        miss = inside & no_depth
        occluded = inside & ~no_depth & (cam_depth > scene + occlusion_tolerance)
    valid = inside & ~occluded & (torch.ones_like(miss) if miss_is_visible else ~miss)
    return dict(uv=uv, cam_depth=cam_depth, valid=valid, out_of_image=~inside, occluded=occluded, miss=miss)


class DeformableSampler(nn.Module):
    """Single-scale deformable attention (Deformable DETR) with 3D patch queries on a 2D map.

    Per head h, offsets dp_hk (feature-map pixels) and softmax weights A_hk are predicted from query
    q; the head's channel slice of the map is sampled bilinearly at p_q + dp_hk and summed with
    A_hk, heads are concatenated and ``output_proj`` maps them to ``out_dim``.
    ``value_proj=False`` samples the teacher map itself (``value_dim % num_heads == 0``), as in the
    paper; True: through a 1x1 conv first. ``offset_init``: "grid" (Deformable DETR's ring, point k at ``offset_init_radius * (k + 1)
    / num_points`` pixels) or "zero" (every point on the reference point).
    """

    def __init__(self, query_dim: int, value_dim: int, *, num_heads: int = 8, num_points: int = 4, out_dim: int | None = None,
                 value_proj: bool = False, offset_init: str = "grid", offset_init_radius: float = 1.0):
        super().__init__()
        if value_dim % num_heads:
            raise ValueError(f"value channels {value_dim} not divisible by num_heads={num_heads}")
        self.num_heads, self.num_points, self.embed_dim = num_heads, num_points, value_dim
        self.value_proj = nn.Conv2d(value_dim, value_dim, 1) if value_proj else nn.Identity()
        self.sampling_offsets = nn.Linear(query_dim, num_heads * num_points * 2)
        self.attention_weights = nn.Linear(query_dim, num_heads * num_points)
        self.output_proj = nn.Linear(value_dim, out_dim or value_dim)
        nn.init.zeros_(self.sampling_offsets.weight)  # offsets independent of the query at init
        if offset_init == "zero":
            nn.init.zeros_(self.sampling_offsets.bias)
        elif offset_init == "grid":
            theta = torch.arange(num_heads, dtype=torch.float32) * (2 * math.pi / num_heads)
            ring = torch.stack([theta.cos(), theta.sin()], -1)
            ring = ring / ring.abs().max(-1, keepdim=True).values  # Deformable DETR's square ring
            scale = torch.arange(1, num_points + 1, dtype=torch.float32) * (offset_init_radius / num_points)
            with torch.no_grad():
                self.sampling_offsets.bias.copy_((ring[:, None, :] * scale[None, :, None]).flatten())
        else:
            raise ValueError(f"offset_init must be 'grid' or 'zero', got {offset_init!r}")
        nn.init.zeros_(self.attention_weights.weight)
        nn.init.zeros_(self.attention_weights.bias)  # uniform weights over the points at init
        nn.init.xavier_uniform_(self.output_proj.weight)
        nn.init.zeros_(self.output_proj.bias)

    def sample_points(self, query: torch.Tensor, ref_uv: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """query (B, Q, Dq), ref_uv (B, Q, 2) map pixels -> sampling points (B, Q, heads, P, 2) map
        pixels and their weights (B, Q, heads, P) (a softmax over P)."""
        B, Q, _ = query.shape
        offsets = self.sampling_offsets(query).view(B, Q, self.num_heads, self.num_points, 2)
        weights = self.attention_weights(query).view(B, Q, self.num_heads, self.num_points).softmax(-1)
        return ref_uv[:, :, None, None, :] + offsets, weights

    def sample(self, query: torch.Tensor, ref_uv: torch.Tensor, value: torch.Tensor) -> torch.Tensor:
        """query (B, Q, Dq), ref_uv (B, Q, 2) map pixels, value (B, C, h, w) -> (B, Q, E) before
        ``output_proj`` (E = embed_dim)."""
        B, Q, _ = query.shape
        Hh, P, E = self.num_heads, self.num_points, self.embed_dim
        loc, weights = self.sample_points(query, ref_uv)
        value = self.value_proj(value)
        h, w = value.shape[-2:]
        value = value.reshape(B * Hh, E // Hh, h, w)  # head-major channel split
        loc = loc.permute(0, 2, 1, 3, 4).reshape(B * Hh, Q, P, 2)
        sampled = bilinear_sample(value, loc)  # (B * Hh, Q, P, E / Hh)
        sampled = sampled.view(B, Hh, Q, P, E // Hh).permute(0, 2, 1, 3, 4)  # (B, Q, Hh, P, c)
        return (weights[..., None] * sampled).sum(3).reshape(B, Q, E)

    def forward(self, query: torch.Tensor, ref_uv: torch.Tensor, value: torch.Tensor) -> torch.Tensor:
        """(B, Q, Dq), (B, Q, 2), (B, C, h, w) -> (B, Q, out_dim)."""
        return self.output_proj(self.sample(query, ref_uv, value))
