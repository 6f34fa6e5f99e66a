"""Encoders for behaviour cloning: CLAR (pre-trained or not), PointNet, DP3's encoder, the state.

Every point encoder maps ``points (B, N, 3)`` world-frame metres to ``feature (B, out_dim)``, by
default without per-cloud normalisation (``normalize="lift3d"``: Lift3D's, which discards where the
cloud is). Its forward is ``forward_prepared(*prepare(points))``: ``prepare`` is the weight-free work
(CLAR's FPS + KNN grouping), run outside ``vmap`` and cached per demo frame.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from clar_rl.core import keys
from clar_rl.models import CLAREncoder, CLAREncoderConfig
from clar_rl.policies._state import StateEncoder

ENCODER_KINDS = ("clar", "clar_scratch", "pointnet", "dp3", "state")
NORMALIZE_MODES = ("none", "lift3d")
#: what a downstream policy reads from CLAR's final tokens (:func:`clar_readout`)
CLAR_READOUTS = ("head", "maxmean", "max", "mean", "moments", "keypoints")


def check_readout(readout: str) -> str:
    if readout not in CLAR_READOUTS:
        raise ValueError(f"unknown CLAR readout {readout!r}; choices: {', '.join(CLAR_READOUTS)}")
    return readout


def clar_readout(encoder: nn.Module, tokens: torch.Tensor, net_centers: torch.Tensor, readout: str) -> torch.Tensor:
    """The feature a policy reads from a CLAR encoder's final tokens ``(B, G, D)`` (patch centres
    ``net_centers (B, G, 3)`` in network units):

    - ``head``: ``encoder.pool``, the vector pre-training aligns (F);
    - ``maxmean``: ``concat(max_g, mean_g)`` (2D); ``max`` / ``mean``: one of the two (D);
    - ``moments``: ``concat(mean_g t_g, mean_g t_g c_g^T)``, per channel the token-weighted mean
      position of the patches (4D);
    - ``keypoints``: ``concat(mean_g t_g, sum_g softmax_g(t_g) c_g^T)``, a spatial soft-argmax over
      the patches (Levine et al. 2016) (4D).
    """
    if check_readout(readout) == "head":
        return encoder.pool(tokens)
    B, G, D = tokens.shape
    if readout == "moments":
        points = torch.einsum("bgd,bgk->bdk", tokens, net_centers.to(tokens.dtype)) / G
    elif readout == "keypoints":
        weight = torch.softmax(tokens.float(), dim=1)  # (B, G, D): over the patches, per channel
        points = torch.einsum("bgd,bgk->bdk", weight, net_centers.float()).to(tokens.dtype)
    else:
        top, mean = tokens.max(dim=1).values, tokens.mean(dim=1)
        return {"maxmean": torch.cat([top, mean], dim=-1), "max": top, "mean": mean}[readout]
    return torch.cat([tokens.mean(dim=1), points.reshape(B, 3 * D)], dim=-1)


def readout_dim(encoder: nn.Module, readout: str) -> int:
    D = encoder.config.trans_dim
    return {"head": int(encoder.out_dim), "maxmean": 2 * D, "max": D, "mean": D, "moments": 4 * D, "keypoints": 4 * D}[readout]


def normalize_cloud(points: torch.Tensor, mode: str = "none") -> torch.Tensor:
    """``(..., N, 3)`` -> the same shape. ``"none"``: unchanged; ``"lift3d"``: centred on the mean
    point and scaled to unit largest radius (PointNet's ``pc_normalize``)."""
    if mode == "none":
        return points
    if mode != "lift3d":
        raise ValueError(f"unknown cloud normalisation {mode!r}; choices: {', '.join(NORMALIZE_MODES)}")
    centred = points - points.mean(dim=-2, keepdim=True)
    radius = centred.norm(dim=-1).amax(dim=-1).clamp_min(1e-12)  # a one-point cloud stays at the origin
    return centred / radius[..., None, None]


class PointEncoder(nn.Module):
    """Base of the point-cloud encoders: ``forward(points) = forward_prepared(*prepare(points))``;
    ``normalize`` (:func:`normalize_cloud`) is applied in ``prepare``."""

    in_key = keys.POINT_CLOUD
    out_dim: int

    def __init__(self, normalize: str = "none") -> None:
        super().__init__()
        if normalize not in NORMALIZE_MODES:
            raise ValueError(f"unknown cloud normalisation {normalize!r}; choices: {', '.join(NORMALIZE_MODES)}")
        self.normalize = normalize

    def grouping_key(self) -> dict[str, Any] | None:
        """What :meth:`group_index` depends on besides the cloud (a cache key); ``None``: this
        encoder has no per-frame work worth caching."""
        return None

    def group_index(self, points: torch.Tensor) -> dict[str, torch.Tensor] | None:
        """The weight-free per-cloud work worth caching for ``points (B, N, 3)``, as index tensors for
        :meth:`prepare` (``None``: nothing to cache)."""
        return None

    def prepare(self, points: torch.Tensor, index: dict[str, torch.Tensor] | None = None) -> tuple[torch.Tensor, ...]:
        """Weight-free: ``points (*B, N, 3|6)`` -> the inputs of :meth:`forward_prepared`."""
        return (normalize_cloud(points[..., :3], self.normalize),)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        return self.forward_prepared(*self.prepare(points))

    def extra_repr(self) -> str:
        return f"normalize={self.normalize!r}" if self.normalize != "none" else ""


class CLARFeature(PointEncoder):
    """A ``CLAREncoder`` as ``(B, N, 3) -> (B, F)``: the ``readout`` of its final tokens
    (:func:`clar_readout`). ``prepare`` is the grouping; with :meth:`group_index`'s indices it gives
    the same tensors, bit for bit, without FPS or KNN.
    """

    def __init__(self, encoder: nn.Module, normalize: str = "none", readout: str = "head") -> None:
        super().__init__(normalize)
        self.encoder = encoder
        self.readout = check_readout(readout)
        self.out_dim = readout_dim(encoder, readout)

    def _cloud(self, points: torch.Tensor) -> torch.Tensor:
        return normalize_cloud(points[..., :3].contiguous(), self.normalize)

    def grouping_key(self) -> dict[str, Any]:
        c = self.encoder.config
        return {"num_groups": c.num_groups, "group_size": c.group_size, "normalize": self.normalize}

    def group_index(self, points: torch.Tensor) -> dict[str, torch.Tensor]:
        center_idx, idx = self.encoder.group_indices(self._cloud(points))
        return {keys.PATCH_CENTER_INDEX: center_idx, keys.PATCH_INDEX: idx}

    def prepare(self, points: torch.Tensor, index: dict[str, torch.Tensor] | None = None) -> tuple[torch.Tensor, ...]:
        indices = None if index is None else (index[keys.PATCH_CENTER_INDEX], index[keys.PATCH_INDEX])
        _, patches, net_centers = self.encoder.group(self._cloud(points), indices)
        return patches, net_centers

    def forward_prepared(self, patches: torch.Tensor, net_centers: torch.Tensor) -> torch.Tensor:
        enc = self.encoder
        return clar_readout(enc, enc.encode(enc.embed(patches), net_centers), net_centers, self.readout)

    def extra_repr(self) -> str:
        return ", ".join(x for x in (super().extra_repr(), f"readout={self.readout!r}" if self.readout != "head" else "") if x)


class PointNetEncoder(PointEncoder):
    """PointNet (no transform nets): shared per-point MLP 3-64-128-256 ReLU, max-pool, Linear 256->256."""

    dims, out_dim = (64, 128, 256), 256
    layer_norm = False  # DP3's: a LayerNorm after every linear layer

    def __init__(self, normalize: str = "none") -> None:
        super().__init__(normalize)
        layers: list[nn.Module] = []
        a = 3
        for b in self.dims:
            layers += [nn.Linear(a, b), *([nn.LayerNorm(b)] if self.layer_norm else []), nn.ReLU()]
            a = b
        self.mlp = nn.Sequential(*layers)
        self.proj = (nn.Sequential(nn.Linear(a, self.out_dim), nn.LayerNorm(self.out_dim)) if self.layer_norm
                     else nn.Linear(a, self.out_dim))

    def forward_prepared(self, points: torch.Tensor) -> torch.Tensor:
        return self.proj(self.mlp(points).amax(dim=-2))


class DP3Encoder(PointNetEncoder):
    """DP3's point encoder: per-point MLP 3-64-128-256 with LayerNorm + ReLU, max-pool,
    Linear 256->64 + LayerNorm."""

    out_dim, layer_norm = 64, True


def build_encoder(kind: str, *, checkpoint: str | None = None, preset: str = "small", normalize: str = "none",
                  state_goal: bool = True, readout: str = "head") -> nn.Module:
    """An encoder by name: ``clar`` (from ``checkpoint``, a pre-training step dir / run dir),
    ``clar_scratch`` (of ``preset``, randomly initialised), ``pointnet``, ``dp3``, ``state``
    (:class:`StateEncoder`; ``state_goal``: with the goal xyz). ``readout``: CLAR kinds only."""
    if kind not in ENCODER_KINDS:
        raise ValueError(f"unknown encoder kind {kind!r}; choices: {', '.join(ENCODER_KINDS)}")
    if readout != "head" and kind not in ("clar", "clar_scratch"):
        raise ValueError(f"readout {readout!r} is a CLAR option; encoder kind {kind!r} takes only 'head'")
    if kind == "state":
        if normalize != "none":
            raise ValueError(f"encoder kind 'state' reads no cloud: normalize must be 'none', got {normalize!r}")
        return StateEncoder(goal=state_goal)
    if kind == "clar" and not checkpoint:
        raise ValueError("encoder kind 'clar' needs encoder.checkpoint (a pre-training checkpoint dir)")
    if kind in ("clar", "clar_scratch"):  # frozen (eval, no gradients) until the caller trains it
        enc = CLAREncoder.from_checkpoint(checkpoint) if kind == "clar" else CLAREncoder(CLAREncoderConfig.preset(preset))
        return CLARFeature(enc.requires_grad_(False).eval(), normalize, readout)
    return PointNetEncoder(normalize=normalize) if kind == "pointnet" else DP3Encoder(normalize=normalize)
