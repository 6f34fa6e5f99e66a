"""``PatchGroup`` and ``CLAREncode``: point-cloud patches and CLAR features as TorchRL transforms."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.data import Composite, Unbounded

from clar_rl.core import keys
from clar_rl.ops import group_patches
from clar_rl.transforms._base import TensorDictTransform


class PatchGroup(TensorDictTransform):
    """Point-MAE patches of ``point_cloud`` ``(*B, N, 3|6)``: ``patches`` ``(*B, G, K, C)`` (xyz
    relative to the patch centre, metres) and ``patch_centers`` ``(*B, G, 3)`` world metres."""

    def __init__(self, num_groups: int = 64, group_size: int = 32):
        super().__init__(in_keys=[keys.POINT_CLOUD], out_keys=[keys.PATCHES, keys.PATCH_CENTERS])
        if num_groups <= 0 or group_size <= 0:
            raise ValueError(f"num_groups and group_size must be positive, got {num_groups}, {group_size}")
        self.num_groups, self.group_size = int(num_groups), int(group_size)

    def _transform(self, tensordict: TensorDictBase) -> TensorDictBase:
        pts = tensordict.get(self.in_keys[0])
        if pts.ndim < 2 or pts.shape[-1] < 3:
            raise ValueError(f"{self.in_keys[0]!r} must be (*B, N, C>=3), got {tuple(pts.shape)}")
        if pts.shape[-2] < self.group_size:
            raise ValueError(f"{self.in_keys[0]!r} has {pts.shape[-2]} points, fewer than group_size={self.group_size}")
        centers, patches, _ = group_patches(pts, self.num_groups, self.group_size)
        tensordict.set(self.out_keys[0], patches)
        tensordict.set(self.out_keys[1], centers)
        return tensordict

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        batch = tuple(observation_spec.shape)
        src = observation_spec[self.in_keys[0]]
        c = src.shape[-1]
        observation_spec[self.out_keys[0]] = Unbounded(
            shape=(*batch, self.num_groups, self.group_size, c), dtype=src.dtype, device=src.device
        )
        observation_spec[self.out_keys[1]] = Unbounded(shape=(*batch, self.num_groups, 3), dtype=src.dtype, device=src.device)
        return observation_spec


class CLAREncode(TensorDictTransform):
    """Encode ``in_key`` ``(*B, N, 3|6)`` world-frame clouds (xyz only) into ``out_key`` ``(*B, D)``,
    like ``torchrl``'s ``R3MTransform``.

    Args:
        encoder: a ``CLAREncoder`` (or a module ``(B, N, 3) -> (feature (B, D), tokens (B, G, D'),
            centers (B, G, 3))``); default: a new one of ``preset``.
        frozen: eval mode and no gradients; ``False``: it trains with the loss that consumes it.
        patch_tokens_key: also write the patch tokens ``(*B, G, D')`` (and the centres); the
            encoder runs on the input's device.
    """

    def __init__(
        self,
        encoder: torch.nn.Module | None = None,
        *,
        preset: str = "small",
        in_key: str = keys.POINT_CLOUD,
        out_key: str = keys.FEATURE,
        patch_tokens_key: str | None = None,
        frozen: bool = True,
    ):
        out_keys = [out_key] + ([patch_tokens_key, keys.PATCH_CENTERS] if patch_tokens_key else [])
        super().__init__(in_keys=[in_key], out_keys=out_keys)
        if encoder is None:
            from clar_rl.models import CLAREncoder, CLAREncoderConfig

            encoder = CLAREncoder(CLAREncoderConfig.preset(preset))
        self.encoder = encoder
        self.frozen = frozen

    @property
    def frozen(self) -> bool:
        return self._frozen

    @frozen.setter
    def frozen(self, value: bool) -> None:
        """Frozen: eval mode and no gradients, whatever a parent's ``.train()`` does; unfrozen, the
        encoder gets gradients and follows its parent's mode."""
        self._frozen = bool(value)
        self.encoder.requires_grad_(not self._frozen)
        if self._frozen:
            self.encoder.eval()

    def train(self, mode: bool = True) -> "CLAREncode":
        # trainers call .train() on the whole chain: a frozen encoder stays in eval mode
        super().train(mode)
        if self._frozen:
            self.encoder.eval()
        return self

    @classmethod
    def from_checkpoint(cls, path: str | Path, **kwargs: Any) -> "CLAREncode":
        """A ``CLAREncode(**kwargs)`` of a pre-training checkpoint's ``CLAREncoder.from_checkpoint``."""
        from clar_rl.models import CLAREncoder

        return cls(CLAREncoder.from_checkpoint(path), **kwargs)

    @property
    def feature_dim(self) -> int:
        return int(self.encoder.out_dim)

    def _transform(self, tensordict: TensorDictBase) -> TensorDictBase:
        key = self.in_keys[0]
        pts = self._need(tensordict, key, "the world-frame cloud (*B, N, 3|6) of the point-cloud chain, "
                         "clar_rl.transforms.point_cloud_transforms: put CLAREncode after it, or pass in_key= "
                         "the key that holds your cloud")
        if self._frozen and self.encoder.training:
            self.encoder.eval()  # someone called .train() on the encoder itself
        if pts.ndim < 2 or pts.shape[-1] < 3:
            raise ValueError(f"{key!r} must be (*B, N, 3|6), got {tuple(pts.shape)}")
        batch, n = pts.shape[:-2], pts.shape[-2]
        flat = pts[..., :3].reshape(-1, n, 3)
        if next(self.encoder.parameters()).device != flat.device:
            self.encoder.to(flat.device)
        with torch.set_grad_enabled(not self._frozen and torch.is_grad_enabled()):
            feature, tokens, centers = self.encoder(flat)
        tensordict.set(self.out_keys[0], feature.reshape(*batch, -1))
        if len(self.out_keys) > 1:
            tensordict.set(self.out_keys[1], tokens.reshape(*batch, *tokens.shape[1:]))
            tensordict.set(self.out_keys[2], centers.reshape(*batch, *centers.shape[1:]))
        return tensordict

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        batch = tuple(observation_spec.shape)
        src = observation_spec[self.in_keys[0]]
        observation_spec[self.out_keys[0]] = Unbounded(shape=(*batch, self.feature_dim), dtype=torch.float32, device=src.device)
        if len(self.out_keys) > 1:
            cfg = self.encoder.config
            observation_spec[self.out_keys[1]] = Unbounded(
                shape=(*batch, cfg.num_groups, cfg.trans_dim), dtype=torch.float32, device=src.device
            )
            observation_spec[self.out_keys[2]] = Unbounded(shape=(*batch, cfg.num_groups, 3), dtype=torch.float32, device=src.device)
        return observation_spec
