"""The CLAR point-cloud encoder, what an agent loads: Point-MAE's encoder (``Pang-Yatian/Point-MAE``).

FPS + KNN patches (``clar_rl.ops.group_patches``) -> a shared mini-PointNet per patch
(:class:`PatchEmbed`) -> pre-LN transformer blocks with the centres' position embedding added before
*every* block -> final LayerNorm. Global feature = ``Linear(2D, F)(concat(max_g, mean_g))`` of the
tokens. :meth:`CLAREncoder.from_checkpoint` rebuilds it from a pre-training checkpoint, whose manifest
records its config (``manifest["encoder"]``).

Shapes: B batch, N points, G groups (patches), K points per group, D width; world metres.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from clar_rl.ops import patch_indices, patches_from_indices
from clar_rl.storage.checkpoint import latest_checkpoint, load_encoder_weights
from clar_rl.storage.store import OlderArtifact

#: Version of the ``manifest["encoder"]`` record written with every pre-training checkpoint.
ENCODER_RECORD_VERSION = 1
#: Model-state prefix of the encoder inside a ``CLARPretrainer`` checkpoint.
ENCODER_PREFIX = "encoder."


def _no_autocast(device: torch.device) -> torch.autocast:
    """Geometry (FPS / KNN, projection) and the losses run in float32 even inside a bf16 autocast
    region (bf16's ~3 digits: ~0.5 px of projection error, a wrong KNN neighbour order)."""
    return torch.autocast(device_type=device.type, enabled=False)


def check_points(points: torch.Tensor) -> None:
    """Raise ValueError unless ``points`` is a floating (B, N, 3) tensor."""
    if not isinstance(points, torch.Tensor):
        raise ValueError(f"points must be a torch.Tensor of shape (B, N, 3), got {type(points).__name__}")
    if points.dim() != 3 or points.shape[-1] != 3:
        raise ValueError(f"points must have shape (B, N, 3) (xyz only), got shape {tuple(points.shape)}")
    if not points.is_floating_point():
        raise ValueError(f"points must be a floating tensor, got dtype {points.dtype}")


@dataclass
class CLAREncoderConfig:
    """Encoder + MAE decoder sizes. ``CLAREncoderConfig.preset("base")`` = Point-MAE's defaults.

    Fields:
        num_groups (G), group_size (K): FPS centres and KNN neighbours per patch.
        trans_dim (D), depth, num_heads: transformer width / blocks / heads (D % num_heads == 0).
        patch_embed_dims: mini-PointNet widths (c1, c2, c3): 3-c1-c2, concat -> 2*c2, 2*c2-c3-D.
        pos_embed_hidden: hidden width of the centre MLP.
        feature_dim: size of the global feature (None -> D).
        decoder_depth, decoder_num_heads, decoder_drop_path_rate: MAE decoder.
        input_center, input_scale: the network sees ``(p - input_center) * input_scale``; centres
            returned to the caller stay in world metres. MAE targets are in network units.
    """

    num_groups: int = 64
    group_size: int = 32
    trans_dim: int = 384
    depth: int = 12
    num_heads: int = 6
    mlp_ratio: float = 4.0
    qkv_bias: bool = False
    drop_path_rate: float = 0.1
    patch_embed_dims: tuple[int, int, int] = (128, 256, 512)
    pos_embed_hidden: int = 128
    feature_dim: int | None = None
    decoder_depth: int = 4
    decoder_num_heads: int = 6
    decoder_drop_path_rate: float = 0.1
    input_center: tuple[float, float, float] | None = None
    input_scale: float = 1.0

    PRESETS = {
        # Point-MAE: 1024 points -> 64 x 32, width 384, depth 12, 6 heads, decoder depth 4.
        "base": {},
        # CPU-sized: a quarter of base's width, half its depth.
        "small": dict(trans_dim=192, depth=6, num_heads=3, patch_embed_dims=(64, 128, 256), pos_embed_hidden=64,
                      decoder_depth=2, decoder_num_heads=3),
        # Tests / smoke runs: 16 patches of 16 points, width 64.
        "tiny": dict(num_groups=16, group_size=16, trans_dim=64, depth=2, num_heads=2, patch_embed_dims=(32, 64, 128),
                     pos_embed_hidden=32, decoder_depth=1, decoder_num_heads=2, drop_path_rate=0.0,
                     decoder_drop_path_rate=0.0),
    }

    def __post_init__(self) -> None:
        self.patch_embed_dims = tuple(int(x) for x in self.patch_embed_dims)
        if self.input_center is not None:
            self.input_center = tuple(float(x) for x in self.input_center)
        if self.trans_dim % self.num_heads or self.trans_dim % self.decoder_num_heads:
            raise ValueError(f"trans_dim={self.trans_dim} must be divisible by num_heads={self.num_heads} "
                             f"and decoder_num_heads={self.decoder_num_heads}")
        if len(self.patch_embed_dims) != 3:
            raise ValueError(f"patch_embed_dims needs 3 widths, got {self.patch_embed_dims}")

    @property
    def out_dim(self) -> int:
        return self.feature_dim or self.trans_dim

    @classmethod
    def preset(cls, name: str, **overrides: Any) -> CLAREncoderConfig:
        if name not in cls.PRESETS:
            raise ValueError(f"unknown encoder preset {name!r}; choices: {sorted(cls.PRESETS)}")
        return cls(**{**cls.PRESETS[name], **overrides})

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


class DropPath(nn.Module):
    """Stochastic depth: drop the whole residual branch of a sample with probability ``p``."""

    def __init__(self, p: float = 0.0):
        super().__init__()
        self.p = float(p)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.p == 0.0 or not self.training:
            return x
        keep = 1.0 - self.p
        return x * x.new_empty((x.shape[0],) + (1,) * (x.dim() - 1)).bernoulli_(keep) / keep

    def extra_repr(self) -> str:
        return f"p={self.p}"


class Attention(nn.Module):
    """Multi-head self-attention on (B, L, D).

    ``fused=True``: ``scaled_dot_product_attention``. ``fused=False``: the same maths as matmuls and a
    softmax, for ``vmap`` (``StackedEncoder``): the fused CUDA kernels fail in its backward and CPU
    attention has no batching rule.
    """

    def __init__(self, dim: int, num_heads: int, qkv_bias: bool = False):
        super().__init__()
        self.num_heads = num_heads
        self.fused = True
        self.qkv = nn.Linear(dim, dim * 3, bias=qkv_bias)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, L, D = x.shape
        q, k, v = self.qkv(x).view(B, L, 3, self.num_heads, D // self.num_heads).permute(2, 0, 3, 1, 4)
        if self.fused:
            x = F.scaled_dot_product_attention(q, k, v)  # (B, heads, L, D/heads)
        else:
            # L is the patch count: the (B, heads, L, L) weights are small
            weights = (q @ k.transpose(-2, -1)) * (q.shape[-1] ** -0.5)
            x = weights.softmax(dim=-1) @ v
        return self.proj(x.transpose(1, 2).reshape(B, L, D))

    def extra_repr(self) -> str:
        return "" if self.fused else "fused=False"


class Block(nn.Module):
    """Pre-LN transformer block: x + DropPath(Attn(LN x)), then x + DropPath(MLP(LN x))."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float = 4.0, qkv_bias: bool = False, drop_path: float = 0.0):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.attn = Attention(dim, num_heads, qkv_bias)
        self.norm2 = nn.LayerNorm(dim)
        hidden = int(dim * mlp_ratio)
        self.mlp = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, dim))
        self.drop_path = DropPath(drop_path)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.drop_path(self.attn(self.norm1(x)))
        return x + self.drop_path(self.mlp(self.norm2(x)))


class TransformerStack(nn.Module):
    """Point-MAE's encoder/decoder body: the position embedding is added before *every* block."""

    def __init__(self, dim: int, depth: int, num_heads: int, mlp_ratio: float, qkv_bias: bool, drop_path_rate: float):
        super().__init__()
        rates = torch.linspace(0, drop_path_rate, depth).tolist() if depth > 0 else []
        self.blocks = nn.ModuleList([Block(dim, num_heads, mlp_ratio, qkv_bias, r) for r in rates])
        self.norm = nn.LayerNorm(dim)

    def forward(self, x: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
        """x, pos: (B, L, D) -> (B, L, D) after the final LayerNorm."""
        for block in self.blocks:
            x = block(x + pos)
        return self.norm(x)


class _PointBatchNorm(nn.BatchNorm1d):
    """BatchNorm1d over the channels of a channel-last (..., C) tensor (as Point-MAE's on (BG, C, K))."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return super().forward(x.reshape(-1, x.shape[-1])).view(x.shape)


class PatchEmbed(nn.Module):
    """Point-MAE's shared mini-PointNet: (B, G, K, 3) centre-relative patches -> (B, G, D) tokens.

    Point-MAE's Conv1d(kernel 1) layers as Linear layers on channel-last points: the same maths, but
    plain matmuls (faster weight gradients on CUDA). No bias before BatchNorm (it would subtract it).
    """

    def __init__(self, out_dim: int, dims: tuple[int, int, int] = (128, 256, 512)):
        super().__init__()
        c1, c2, c3 = dims
        self.first_conv = nn.Sequential(nn.Linear(3, c1, bias=False), _PointBatchNorm(c1), nn.ReLU(inplace=True),
                                        nn.Linear(c1, c2))
        self.second_conv = nn.Sequential(nn.Linear(2 * c2, c3, bias=False), _PointBatchNorm(c3), nn.ReLU(inplace=True),
                                         nn.Linear(c3, out_dim))

    def forward(self, patches: torch.Tensor) -> torch.Tensor:
        B, G, K, _ = patches.shape
        x = self.first_conv(patches.reshape(B * G, K, 3))  # (BG, K, c2)
        glob = x.max(dim=1, keepdim=True).values  # (BG, 1, c2)
        x = torch.cat([glob.expand(-1, K, -1), x], dim=-1)  # (BG, K, 2 c2): each point sees its patch
        x = self.second_conv(x)  # (BG, K, D)
        return x.max(dim=1).values.view(B, G, -1)


def _init_weights(m: nn.Module) -> None:
    # Point-MAE's init: truncated normal for linear layers, unit LayerNorm.
    if isinstance(m, nn.Linear):
        nn.init.trunc_normal_(m.weight, std=0.02)
        if m.bias is not None:
            nn.init.zeros_(m.bias)
    elif isinstance(m, nn.LayerNorm):
        nn.init.ones_(m.weight)
        nn.init.zeros_(m.bias)


def mask_indices(mask: torch.Tensor, num_mask: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, G) bool mask (True = masked, ``num_mask`` per row) -> (visible (B, G - M), masked (B, M))
    long indices in ascending patch order; a stable sort keeps shapes static (no host sync unless
    ``num_mask`` is None: then read from row 0)."""
    M = int(mask[0].sum()) if num_mask is None else int(num_mask)
    order = torch.sort(mask.to(torch.uint8), dim=1, stable=True).indices  # visible first, then masked
    return order[:, : mask.shape[1] - M], order[:, mask.shape[1] - M :]


def _gather(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """x (B, G, ...) , idx (B, L) -> (B, L, ...)."""
    return x.gather(1, idx.view(*idx.shape, *([1] * (x.dim() - 2))).expand(*idx.shape, *x.shape[2:]))


class CLAREncoder(nn.Module):
    """Point-MAE encoder: ``forward(points (B, N, 3)) -> (feature (B, F), patch_tokens (B, G, D),
    centers (B, G, 3))`` with F = ``config.out_dim``; centres are in the input (world) frame.

    The steps (``group``, ``embed``, ``encode``, ``pool``) are public so the pre-trainer can group
    once and run both the full and the masked pass.
    """

    def __init__(self, config: CLAREncoderConfig | None = None):
        super().__init__()
        self.config = config = config or CLAREncoderConfig()
        D = config.trans_dim
        self.patch_embed = PatchEmbed(D, config.patch_embed_dims)
        self.pos_embed = nn.Sequential(nn.Linear(3, config.pos_embed_hidden), nn.GELU(), nn.Linear(config.pos_embed_hidden, D))
        self.blocks = TransformerStack(D, config.depth, config.num_heads, config.mlp_ratio, config.qkv_bias, config.drop_path_rate)
        self.head = nn.Linear(2 * D, config.out_dim)
        center = torch.zeros(3) if config.input_center is None else torch.tensor(config.input_center, dtype=torch.float32)
        self.register_buffer("input_center", center, persistent=False)
        self.apply(_init_weights)

    @property
    def out_dim(self) -> int:
        return self.config.out_dim

    @classmethod
    def from_checkpoint(cls, path: str | os.PathLike) -> CLAREncoder:
        """The encoder of a ``recipes/pretrain.py`` checkpoint (a step dir, a checkpoint root or a run
        dir: its latest checkpoint). Only the encoder's shards are read."""
        step_dir = _step_dir(path)
        manifest_path = step_dir / "manifest.json"
        if not manifest_path.is_file():
            raise FileNotFoundError(f"checkpoint {step_dir} has no manifest.json, the file that records the encoder's "
                                    "config and the checksums of the weights (an incomplete copy?). Copy the whole "
                                    "step_* directory as the pre-training recipe wrote it.")
        record = json.loads(manifest_path.read_text()).get("encoder")
        if not (isinstance(record, Mapping) and isinstance(record.get("config"), Mapping)):
            raise OlderArtifact(manifest_path, "it records no 'encoder' record", "python recipes/pretrain.py (a new run)")
        version = int(record.get("version", 1))
        if version > ENCODER_RECORD_VERSION:
            raise ValueError(f"{manifest_path}: encoder record version {version} is newer than this code ({ENCODER_RECORD_VERSION})")
        encoder = cls(CLAREncoderConfig(**dict(record["config"])))
        load_encoder_weights(step_dir, encoder, prefix=ENCODER_PREFIX)
        return encoder

    def group_indices(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The weight-free part of :meth:`group`: points (B, N, 3) -> FPS centre indices (B, G) and
        KNN patch indices (B, G, K) into N, to compute once for a cloud seen many times."""
        check_points(points)
        c = self.config
        if points.shape[1] < max(c.num_groups, c.group_size):
            raise ValueError(f"points has shape {tuple(points.shape)}: need N >= max(num_groups={c.num_groups}, "
                             f"group_size={c.group_size})")
        with _no_autocast(points.device):
            return patch_indices(points.float(), c.num_groups, c.group_size)

    def group(self, points: torch.Tensor, indices: tuple[torch.Tensor, torch.Tensor] | None = None
              ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """points (B, N, 3) world -> centers (B, G, 3) world, patches (B, G, K, 3) and centres
        (B, G, 3) in network units. ``indices``: the cloud's :meth:`group_indices` (same output)."""
        c = self.config
        if indices is None:
            indices = self.group_indices(points)
        else:
            check_points(points)
        with _no_autocast(points.device):
            # at least float32 (a bf16 cloud is upcast; a float64 one stays float64)
            centers, patches = patches_from_indices(points.to(torch.promote_types(points.dtype, torch.float32)), *indices)
        net_centers = (centers - self.input_center.to(centers)) * c.input_scale
        return centers, patches * c.input_scale, net_centers

    def embed(self, patches: torch.Tensor) -> torch.Tensor:
        """(B, G, K, 3) -> (B, G, D) patch tokens (before the transformer)."""
        return self.patch_embed(patches)

    def encode(self, tokens: torch.Tensor, net_centers: torch.Tensor, mask: torch.Tensor | None = None,
               num_mask: int | None = None) -> torch.Tensor:
        """Transformer over the tokens; with ``mask`` (B, G) (True = masked, ``num_mask`` per row)
        only the visible ones: (B, G - num_mask, D) in their original order."""
        if mask is not None:
            visible, _ = mask_indices(mask, num_mask)
            tokens, net_centers = _gather(tokens, visible), _gather(net_centers, visible)
        return self.blocks(tokens, self.pos_embed(net_centers))

    def pool(self, tokens: torch.Tensor) -> torch.Tensor:
        """(B, G, D) encoded tokens -> (B, F) global feature (max + mean, then one linear layer)."""
        return self.head(torch.cat([tokens.max(dim=1).values, tokens.mean(dim=1)], dim=-1))

    def forward(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        centers, patches, net_centers = self.group(points)
        tokens = self.encode(self.embed(patches), net_centers)
        return self.pool(tokens), tokens, centers


def encoder_record(config: CLAREncoderConfig) -> dict[str, Any]:
    """A checkpoint manifest's ``"encoder"`` record: ``{"version", "class", "config", "state_prefix"}``."""
    return {"version": ENCODER_RECORD_VERSION, "class": "clar_rl.models.CLAREncoder", "config": config.to_dict(),
            "state_prefix": ENCODER_PREFIX}


def _step_dir(path: str | os.PathLike) -> Path:
    """A step dir (holds index.json), or the latest complete checkpoint of a root / run dir."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no CLAR checkpoint at {path}")
    if (path / "index.json").exists():
        return path
    step_dir = latest_checkpoint(path)
    if step_dir is None:
        raise FileNotFoundError(f"no CLAR checkpoint under {path} (expected step_*/index.json + manifest.json, as "
                                "written by recipes/pretrain.py into <run_dir>/checkpoints/)")
    return step_dir
