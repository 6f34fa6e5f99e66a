"""Point-cloud encoders for behaviour cloning: CLAR (pre-trained or not), PointNet, DP3's encoder.

Every encoder maps ``points (B, N, 3)`` world-frame metres to ``feature (B, out_dim)`` and has an
``out_dim`` attribute. Clouds are NOT re-normalised per sample: the encoders see world-frame metres
as CLAR saw them in pre-training (Lift3D normalises each cloud to a unit sphere inside its actor;
that discards where the cloud is, which a policy needs, and our workspace crop already bounds
coordinates to about a metre).
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

__all__ = ["ENCODER_KINDS", "CLARFeature", "PointNetEncoder", "DP3Encoder", "build_encoder"]

ENCODER_KINDS = ("clar", "clar_scratch", "pointnet", "dp3")


class CLARFeature(nn.Module):
    """A ``clar_rl.models.CLAREncoder`` as ``(B, N, 3) -> (B, D)`` (its pooled global feature)."""

    def __init__(self, encoder: nn.Module) -> None:
        super().__init__()
        self.encoder = encoder
        self.out_dim = int(encoder.out_dim)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        out = self.encoder(points[..., :3].contiguous())
        return out[0] if isinstance(out, (tuple, list)) else out


class PointNetEncoder(nn.Module):
    """PointNet (no transform nets): shared per-point MLP 3-64-128-256 ReLU, max-pool, Linear 256->256."""

    def __init__(self, dims: tuple[int, ...] = (64, 128, 256), out_dim: int = 256) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        a = 3
        for b in dims:
            layers += [nn.Linear(a, b), nn.ReLU()]
            a = b
        self.mlp = nn.Sequential(*layers)
        self.proj = nn.Linear(a, out_dim)
        self.out_dim = out_dim

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        return self.proj(self.mlp(points[..., :3]).amax(dim=-2))


class DP3Encoder(nn.Module):
    """DP3's point encoder: per-point MLP 3-64-128-256 with LayerNorm + ReLU, max-pool,
    Linear 256->64 + LayerNorm."""

    def __init__(self, dims: tuple[int, ...] = (64, 128, 256), out_dim: int = 64) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        a = 3
        for b in dims:
            layers += [nn.Linear(a, b), nn.LayerNorm(b), nn.ReLU()]
            a = b
        self.mlp = nn.Sequential(*layers)
        self.proj = nn.Sequential(nn.Linear(a, out_dim), nn.LayerNorm(out_dim))
        self.out_dim = out_dim

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        return self.proj(self.mlp(points[..., :3]).amax(dim=-2))


def build_encoder(kind: str, *, checkpoint: str | None = None, preset: str = "small") -> nn.Module:
    """An encoder by name.

    ``clar``: CLAR from ``checkpoint`` (a ``recipes/pretrain.py`` step dir / run dir);
    ``clar_scratch``: CLAR of ``preset`` randomly initialised (the no-pre-training row);
    ``pointnet``, ``dp3``: trained from scratch.
    """
    from clar_rl.transforms import CLAREncode

    if kind == "clar":
        if not checkpoint:
            raise ValueError("encoder kind 'clar' needs encoder.checkpoint (a pre-training checkpoint dir)")
        if not Path(checkpoint).exists():
            raise FileNotFoundError(f"no CLAR checkpoint at {checkpoint}")
        return CLARFeature(CLAREncode.from_checkpoint(checkpoint).encoder)
    if kind == "clar_scratch":
        return CLARFeature(CLAREncode(preset=preset).encoder)
    if kind == "pointnet":
        return PointNetEncoder()
    if kind == "dp3":
        return DP3Encoder()
    raise ValueError(f"unknown encoder kind {kind!r}; choices: {', '.join(ENCODER_KINDS)}")
