"""Base classes of the image teachers."""

from __future__ import annotations

from typing import Any, NamedTuple

import torch
from torch import nn


class ImageTeacherOutput(NamedTuple):
    global_feature: torch.Tensor  # (B, D)
    feature_map: torch.Tensor  # (B, C, h, w)
    uv_scale: torch.Tensor  # (2,) map pixels per image pixel, (u, v)


def to_float_images(images: torch.Tensor) -> torch.Tensor:
    """(B, H, W, 3) uint8 or (B, 3, H, W) float in [0, 1] -> (B, 3, H, W) float32 in [0, 1]."""
    if images.dim() == 4 and images.dtype == torch.uint8 and images.shape[-1] == 3:
        return images.permute(0, 3, 1, 2).float().div_(255.0)
    if images.dim() == 4 and images.is_floating_point() and images.shape[1] == 3:
        return images.float()
    raise ValueError(f"images must be (B, H, W, 3) uint8 or (B, 3, H, W) float, got shape {tuple(images.shape)} dtype {images.dtype}")


class ImageTeacher(nn.Module):
    """Base class. Subclasses set ``kind``, ``global_dim``, ``map_dim``, ``frozen`` and implement
    ``_encode(x (B, 3, H, W) float [0, 1]) -> (global (B, D), map (B, C, h, w))`` and
    ``_uv_scale(H, W, map)``."""

    kind = "image"
    global_dim: int
    map_dim: int
    frozen: bool = True
    path: str | None = None
    described: tuple[str, ...] = ()  # the attributes describe() adds

    def encode(self, images: torch.Tensor) -> ImageTeacherOutput:
        x = to_float_images(images)
        p = next(self.parameters(), None)
        if p is not None:
            x = x.to(p.device)
        with torch.set_grad_enabled(torch.is_grad_enabled() and not self.frozen):
            glob, fmap = self._encode(x)
        return ImageTeacherOutput(glob, fmap, self._uv_scale(x.shape[-2], x.shape[-1], fmap).to(fmap.device))

    def _uv_scale(self, H: int, W: int, fmap: torch.Tensor) -> torch.Tensor:
        # Default: the map tiles the whole image uniformly.
        return torch.tensor([fmap.shape[-1] / W, fmap.shape[-2] / H], dtype=torch.float32)

    def train(self, mode: bool = True) -> ImageTeacher:
        # A frozen teacher stays in eval mode (BatchNorm / dropout) whatever its parent does.
        return super().train(mode and not self.frozen)

    def describe(self) -> dict[str, Any]:
        return dict(kind=self.kind, path=self.path, global_dim=self.global_dim, map_dim=self.map_dim, frozen=self.frozen,
                    **{k: getattr(self, k) for k in self.described})
