"""The CLAR pre-training objective: what only pre-training needs (the encoder is in ``_encoder``).

``CLARPretrainer``: ``L = alpha L_mae + beta L_PI + gamma L_PT + theta L_local`` (paper: alpha=1.5,
beta=gamma=theta=0.5), with ablation switches, optionally ``+ layout_weight L_layout`` (not in the
paper, off by default). MAE reconstructs the masked patches (``MAEDecoder``, Chamfer L2); L_PI / L_PT
align the global feature to frozen 2D image / text teachers (``info_nce``); L_local aligns patches to
pixels through deformable attention (``_local_alignment``).

Shapes: B batch, N points, G groups (patches), K points per group, D width, V views; world metres.

Choices the paper leaves open: ``num_mask = floor(mask_ratio * G)`` for every row; a depth miss at a
patch centre's pixel counts as visible (``miss_is_visible``: nothing was measured in front of it);
the deformable offsets start on Deformable DETR's ring (``offset_init="grid"``): with ``"zero"`` all
points of a head coincide, get identical gradients and never separate.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn

from clar_rl.core import Config, check_int, check_number, keys
from clar_rl.models._contrastive import LOGIT_SCALE_INIT, LogitScale, info_nce
from clar_rl.models._encoder import (
    CLAREncoder, CLAREncoderConfig, TransformerStack, _gather, _init_weights, _no_autocast, mask_indices,
)
from clar_rl.models._local_alignment import DeformableSampler, patch_view_validity
import clar_rl.models.teachers as teachers
from clar_rl.ops import chamfer_l2


def num_masked(num_groups: int, ratio: float) -> int:
    """floor(ratio * G), with a 1e-6 slack so float noise does not drop a patch (0.29 * 100 -> 29)."""
    return int(math.floor(ratio * num_groups + 1e-6))


def random_mask(batch_size: int, num_groups: int, ratio: float, generator: torch.Generator | None = None,
                device: torch.device | str | None = None) -> torch.Tensor:
    """Random patch mask (Point-MAE's ``_mask_center_rand``): (B, G) bool, True = masked, exactly
    :func:`num_masked` per row (so visible tokens reshape to a dense (B, G - num_mask, D))."""
    if not 0.0 <= ratio <= 1.0:
        raise ValueError(f"mask ratio must be in [0, 1], got {ratio}")
    num_mask = num_masked(num_groups, ratio)
    # draw on the generator's device (a CPU generator can seed a CUDA run)
    noise = torch.rand(batch_size, num_groups, generator=generator, device=generator.device if generator is not None else device)
    rank = noise.argsort(dim=1).argsort(dim=1)  # rank of each patch in its row's random order
    return (rank < num_mask).to(device if device is not None else noise.device)


class MAEDecoder(nn.Module):
    """Point-MAE decoder: visible tokens + learned mask tokens, full position embeddings before
    every block; predicts only the masked patches: ``Linear(D, 3 K)``."""

    def __init__(self, config: CLAREncoderConfig):
        super().__init__()
        D, K = config.trans_dim, config.group_size
        self.group_size = K
        self.mask_token = nn.Parameter(torch.zeros(1, 1, D))
        self.pos_embed = nn.Sequential(nn.Linear(3, config.pos_embed_hidden), nn.GELU(), nn.Linear(config.pos_embed_hidden, D))
        self.blocks = TransformerStack(D, config.decoder_depth, config.decoder_num_heads, config.mlp_ratio, config.qkv_bias,
                                       config.decoder_drop_path_rate)
        self.head = nn.Linear(D, 3 * K)
        self.apply(_init_weights)
        nn.init.trunc_normal_(self.mask_token, std=0.02)

    def forward(self, visible: torch.Tensor, net_centers: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """visible (B, Gv, D), net_centers (B, G, 3), mask (B, G) -> (B * M, K, 3), M = masked per
        row, rows in the order of ``patches[mask]``."""
        B, Gv, D = visible.shape
        M = net_centers.shape[1] - Gv
        vis_idx, mask_idx = mask_indices(mask, M)
        pos = self.pos_embed(torch.cat([_gather(net_centers, vis_idx), _gather(net_centers, mask_idx)], 1))
        x = torch.cat([visible, self.mask_token.expand(B, M, D)], dim=1)
        x = self.blocks(x, pos)[:, Gv:]  # only the mask tokens are predicted
        return self.head(x).reshape(B * M, self.group_size, 3)


class LayoutHead(nn.Module):
    """Global feature (B, F) -> (B, P, 3) points: Linear-GELU-Linear (the coarse layout of the cloud)."""

    def __init__(self, in_dim: int, num_points: int, hidden: int = 512):
        super().__init__()
        self.num_points = num_points
        self.mlp = nn.Sequential(nn.Linear(in_dim, hidden), nn.GELU(), nn.Linear(hidden, 3 * num_points))

    def forward(self, feature: torch.Tensor) -> torch.Tensor:
        return self.mlp(feature).view(feature.shape[0], self.num_points, 3)


@dataclass
class CLARPretrainConfig(Config):
    """Loss weights (alpha, beta, gamma, theta: L_mae, L_PI, L_PT, L_local), ablations (use_global:
    L_PI and L_PT) and local-alignment settings (``DeformableSampler``'s, ``patch_view_validity``'s,
    ``info_nce``'s). ``view``: "random" (one per sample per step) or an index. ``local_negatives``:
    "batch" (every valid patch of the batch) or "sample" (its own sample's patches). ``layout_weight``
    > 0: an MLP from the global feature predicts ``layout_points`` points (None: ``num_groups``),
    scored by the Chamfer L2 distance to the patch centres (network units).
    """

    mask_ratio: float = 0.6
    alpha: float = 1.5
    beta: float = 0.5
    gamma: float = 0.5
    theta: float = 0.5
    use_mae: bool = True
    use_global: bool = True
    use_local: bool = True
    view: int | str = "random"
    local_heads: int = 8
    local_points: int = 4
    local_dim: int | None = None
    local_value_proj: bool = False
    offset_init: str = "grid"
    offset_init_radius: float = 1.0
    occlusion_tolerance: float = 0.02
    miss_is_visible: bool = True
    exclude_positive_from_denominator: bool = True
    reduction: str = "mean"
    local_negatives: str = "batch"
    logit_scale_init: float = LOGIT_SCALE_INIT
    shared_logit_scale: bool = True
    layout_weight: float = 0.0
    layout_points: int | None = None
    layout_hidden: int = 512

    NAME = "pre-training options"

    def __post_init__(self) -> None:
        if self.local_negatives not in LOCAL_NEGATIVES:
            raise ValueError(f"local_negatives must be one of {list(LOCAL_NEGATIVES)}, got {self.local_negatives!r}")
        self.layout_weight = check_number("layout_weight", self.layout_weight, low=0.0)
        self.layout_points = check_int("layout_points", self.layout_points, low=1, none="the encoder's num_groups")
        self.layout_hidden = check_int("layout_hidden", self.layout_hidden, low=1)


LOCAL_NEGATIVES = ("batch", "sample")
LOCAL_COUNTS = ("valid", "out_of_image", "occluded", "miss")  # the patches counted as local_num_*


def _pick_view(x: torch.Tensor, view: torch.Tensor) -> torch.Tensor:
    """x (B, V, ...), view (B,) long -> (B, ...)."""
    return x[torch.arange(x.shape[0], device=x.device), view.to(x.device)]


def _view_camera(batch: TensorDictBase, view: torch.Tensor, like: torch.Tensor) -> tuple:
    """The chosen view's (intrinsics (B, 3, 3), extrinsics (B, 4, 4), depth (B, H, W) or None, (H, W))."""
    depth = batch.get((keys.VIEWS, keys.DEPTH), None)
    depth = None if depth is None else _pick_view(depth, view)
    size = tuple(depth.shape[-2:]) if depth is not None else tuple(batch.get((keys.VIEWS, keys.RGB)).shape[-3:-1])
    K, E = (_pick_view(batch.get((keys.VIEWS, k)), view).to(like) for k in (keys.INTRINSICS, keys.EXTRINSICS))
    return K, E, depth, size


class CLARPretrainer(nn.Module):
    """Encoder + MAE decoder + contrastive heads + local aligner; ``forward(batch) -> losses``.

    ``image_teacher``: trainable, a submodule trained with the encoder; frozen, kept outside the
    module tree and used only without cached teacher outputs. ``text_dim`` None: no L_PT.

    Batch (``docs/CONTRACTS.md`` "Pre-training samples"): ``point_cloud`` (B, N, 3); ``views/``
    ``intrinsics`` (B, V, 3, 3), ``extrinsics`` (B, V, 4, 4), ``depth`` (B, V, H, W) and ``rgb``
    (B, V, H, W, 3) uint8 or the cached ``image_feature`` (B, V, Di), ``image_feature_map`` (B, V,
    C, h, w), ``image_uv_scale`` (B, V, 2); ``text_feature`` (B, Dt) or ``task_id`` (B,).

    Returns a ``TensorDict`` [] of scalars: ``loss``, ``loss_mae``, ``loss_pi``, ``loss_pt``,
    ``loss_local`` (0 when disabled), ``local_valid_fraction`` (NaN when L_local is off), the
    ``local_num_*`` counts and ``logit_scale`` (1/tau in use).
    """

    def __init__(self, config: CLARPretrainConfig | None = None, encoder_config: CLAREncoderConfig | None = None, *,
                 image_teacher: nn.Module | None = None, image_dim: int | None = None, image_map_dim: int | None = None,
                 text_dim: int | None = None):
        super().__init__()
        self.config = config = config or CLARPretrainConfig()
        self.encoder = CLAREncoder(encoder_config)
        ecfg = self.encoder.config
        self.decoder = MAEDecoder(ecfg)
        self.image_tower: nn.Module | None = None
        self._frozen_teacher: list[nn.Module] = []  # a list so nn.Module does not register it
        if image_teacher is not None:
            image_dim = image_dim or image_teacher.global_dim
            image_map_dim = image_map_dim or image_teacher.map_dim
            if getattr(image_teacher, "frozen", True):
                image_teacher.eval()
                self._frozen_teacher.append(image_teacher)
            else:
                self.image_tower = image_teacher
        if (config.use_global or config.use_local) and image_dim is None:
            raise ValueError("CLARPretrainer needs image_teacher or image_dim / image_map_dim when use_global or use_local")
        self.image_dim, self.image_map_dim, self.text_dim = image_dim, image_map_dim, text_dim
        F_ = ecfg.out_dim
        # Single linear projections of the point feature into each teacher space (ULIP).
        self.image_head = nn.Linear(F_, image_dim) if image_dim else None
        self.text_head = nn.Linear(F_, text_dim) if text_dim else None
        if image_map_dim:
            self.local_sampler = DeformableSampler(
                ecfg.trans_dim, image_map_dim, num_heads=config.local_heads, num_points=config.local_points,
                out_dim=config.local_dim, value_proj=config.local_value_proj, offset_init=config.offset_init,
                offset_init_radius=config.offset_init_radius)
            self.local_head = nn.Linear(ecfg.trans_dim, config.local_dim or self.local_sampler.embed_dim)
        else:
            self.local_sampler = self.local_head = None
        self.layout_head = (LayoutHead(F_, config.layout_points or ecfg.num_groups, config.layout_hidden)
                            if config.layout_weight > 0 else None)
        for m in (self.image_head, self.text_head, self.local_head, self.layout_head):
            if m is not None:
                m.apply(_init_weights)
        n_scales = 1 if config.shared_logit_scale else 3
        self.logit_scales = nn.ModuleList([LogitScale(config.logit_scale_init) for _ in range(n_scales)])
        self.register_buffer("task_text_features", None)

    @property
    def frozen_image_teacher(self) -> nn.Module | None:
        return self._frozen_teacher[0] if self._frozen_teacher else None

    def set_task_text_features(self, table: torch.Tensor) -> None:
        """(T, Dt) teacher text feature per task id (e.g. ``teachers.encode_task_descriptions``)."""
        if table.dim() != 2 or (self.text_dim and table.shape[1] != self.text_dim):
            raise ValueError(f"task text table must be (T, {self.text_dim}), got {tuple(table.shape)}")
        p = next(self.parameters())
        self.task_text_features = table.detach().to(device=p.device, dtype=p.dtype)

    def logit_scale(self, which: int = 0) -> torch.Tensor:
        return self.logit_scales[which if len(self.logit_scales) > 1 else 0]()

    def clamp_parameters_(self) -> None:
        """Call after each optimiser step: keeps the log logit scales in [0, ln 100]."""
        for s in self.logit_scales:
            s.clamp_()

    def _nce(self, u: torch.Tensor, v: torch.Tensor, which: int, valid: torch.Tensor | None = None) -> torch.Tensor:
        c = self.config
        return info_nce(u, v, self.logit_scale(which), c.exclude_positive_from_denominator, valid=valid, reduction=c.reduction)

    def mae_loss(self, visible: torch.Tensor, patches: torch.Tensor, net_centers: torch.Tensor, mask: torch.Tensor) -> dict[str, torch.Tensor]:
        """Decode the masked patches; ``loss`` = mean over masked patches of ``ops.chamfer_l2``."""
        pred = self.decoder(visible, net_centers, mask)
        _, mask_idx = mask_indices(mask, net_centers.shape[1] - visible.shape[1])
        target = _gather(patches, mask_idx).reshape(pred.shape)  # = patches[mask], without a sync
        with _no_autocast(pred.device):
            loss = chamfer_l2(pred.float(), target.float()).mean()
        return dict(pred=pred, target=target, loss=loss)

    def choose_views(self, batch_size: int, num_views: int, device: torch.device, generator: torch.Generator | None = None) -> torch.Tensor:
        view = self.config.view
        if view == "random":  # drawn on the generator's device (a CPU generator can seed a CUDA run)
            draw_on = generator.device if generator is not None else device
            return torch.randint(num_views, (batch_size,), generator=generator, device=draw_on).to(device)
        view = int(view)
        if not 0 <= view < num_views:
            raise ValueError(f"view index {view} out of range for {num_views} views")
        return torch.full((batch_size,), view, dtype=torch.long, device=device)

    def image_outputs(self, batch: TensorDictBase, view: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Teacher (global (B, Di), map (B, C, h, w), uv_scale (B, 2)) of the chosen view: from the
        trainable tower, else the batch's cache, else the frozen teacher."""
        cached = (keys.VIEWS, keys.IMAGE_FEATURE_MAP) in batch.keys(include_nested=True)
        teacher = self.image_tower
        if teacher is None and not cached:
            teacher = self.frozen_image_teacher
            if teacher is None:
                raise KeyError(f"batch has no cached ('views', '{keys.IMAGE_FEATURE_MAP}') and the pre-trainer has no image teacher")
        if teacher is None:
            glob, fmap, scale = (_pick_view(batch.get((keys.VIEWS, k)), view)
                                 for k in (keys.IMAGE_FEATURE, keys.IMAGE_FEATURE_MAP, keys.IMAGE_UV_SCALE))
        else:
            rgb = _pick_view(batch.get((keys.VIEWS, keys.RGB)), view)
            p = next(teacher.parameters(), None)
            if p is not None and p.device != rgb.device:
                teacher.to(rgb.device)
            with torch.set_grad_enabled(torch.is_grad_enabled() and teacher is self.image_tower):
                glob, fmap, scale = teacher.encode(rgb)
            scale = torch.as_tensor(scale, dtype=fmap.dtype, device=fmap.device).expand(rgb.shape[0], 2)
        p = next(self.parameters())
        return glob.to(p.dtype), fmap.to(p.dtype), scale.to(device=p.device, dtype=p.dtype)

    def text_outputs(self, batch: TensorDictBase) -> torch.Tensor:
        if keys.TEXT_FEATURE in batch.keys():
            return batch.get(keys.TEXT_FEATURE)
        if self.task_text_features is not None and keys.TASK_ID in batch.keys():
            return self.task_text_features[batch.get(keys.TASK_ID).long().reshape(-1)]
        raise KeyError(f"L_PT needs '{keys.TEXT_FEATURE}' in the batch or '{keys.TASK_ID}' + set_task_text_features()")

    def local_features(self, patch_tokens: torch.Tensor, centers: torch.Tensor, feature_map: torch.Tensor, uv_scale: torch.Tensor,
                       intrinsics: torch.Tensor, extrinsics: torch.Tensor, depth: torch.Tensor | None,
                       image_size: tuple[int, int]) -> dict[str, torch.Tensor]:
        """Per-patch features for L_local: patch_tokens (B, G, D), centers (B, G, 3) world, feature_map
        (B, C, h, w), uv_scale (B, 2) map px per image px, the chosen view's camera. Returns ``point``
        / ``image`` (B, G, E), ``ref_uv`` (B, G, 2) map pixels, ``sampled`` (B, G, E) before
        ``output_proj`` and the masks of ``patch_view_validity``."""
        c = self.config
        vis = patch_view_validity(centers, intrinsics, extrinsics, depth, image_size=image_size,
                                  occlusion_tolerance=c.occlusion_tolerance, miss_is_visible=c.miss_is_visible)
        ref_uv = vis["uv"] * uv_scale[:, None, :]
        # park invalid patches (dropped from the loss) on the map's first pixel: the sampler stays finite
        ref_uv = torch.where(vis["valid"][..., None], ref_uv, torch.full_like(ref_uv, 0.5))
        sampled = self.local_sampler.sample(patch_tokens, ref_uv, feature_map)
        image = self.local_sampler.output_proj(sampled)
        point = self.local_head(patch_tokens)
        return dict(vis, point=point, image=image, ref_uv=ref_uv, sampled=sampled)

    @torch.no_grad()
    def add_group_indices(self, batch: TensorDictBase) -> TensorDictBase:
        """Write the cloud's grouping into ``batch`` (in place; also returned): ``patch_center_index``
        (B, G) and ``patch_index`` (B, G, K), int64 into N. Run eagerly, outside a compiled
        ``forward`` (FPS + KNN sync with the host); ``forward`` then gives the same losses, bit for bit."""
        points = batch.get(keys.POINT_CLOUD)
        center_idx, idx = self.encoder.group_indices(points)
        batch.set(keys.PATCH_CENTER_INDEX, center_idx)
        batch.set(keys.PATCH_INDEX, idx)
        return batch

    def batch_group_indices(self, batch: TensorDictBase, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor] | None:
        """The batch's precomputed grouping (:meth:`add_group_indices`) after a shape check (values
        are not checked: that would sync with the host), or None."""
        names = (keys.PATCH_CENTER_INDEX, keys.PATCH_INDEX)
        present = [k in batch.keys() for k in names]
        if not any(present):
            return None
        if not all(present):
            has, lacks = names if present[0] else names[::-1]
            raise ValueError(f"batch has '{has}' but not '{lacks}': precomputed grouping needs both "
                             "(CLARPretrainer.add_group_indices writes them)")
        c = self.encoder.config
        indices = batch.get(keys.PATCH_CENTER_INDEX), batch.get(keys.PATCH_INDEX)
        for key, t, shape in zip(names, indices, ((points.shape[0], c.num_groups), (points.shape[0], c.num_groups, c.group_size))):
            if tuple(t.shape) != shape or t.is_floating_point() or t.dtype == torch.bool:
                raise ValueError(f"'{key}' must be an integer tensor of shape {shape} (B, num_groups, group_size of "
                                 f"this encoder), got {t.dtype} {tuple(t.shape)}; CLARPretrainer.add_group_indices writes it")
        return indices

    @torch.no_grad()
    def attention_maps(self, batch: TensorDictBase, view: int = 0) -> dict[str, torch.Tensor]:
        """What the model looks at, for logging (rerun); batch as in ``forward``.

        Returns ``centers`` (B, G, 3) world; ``patch_attention`` (B, G): attention each patch
        receives in the encoder's last block (mean over heads and queries); with local alignment
        also ``valid`` (B, G) in ``view``, ``ref_uv`` (B, G, 2) and ``sample_uv`` (B, G, H, P, 2)
        (the projected centres and sampling points in IMAGE pixels), ``sample_weight`` (B, G, H, P).
        """
        enc = self.encoder
        points = batch.get(keys.POINT_CLOUD)
        centers, patches, net_centers = enc.group(points, self.batch_group_indices(batch, points))
        x, pos = enc.embed(patches), enc.pos_embed(net_centers)
        *body, last = enc.blocks.blocks
        for blk in body:
            x = blk(x + pos)
        h = last.norm1(x + pos)
        B, G, D = h.shape
        nh = last.attn.num_heads
        q, k, _ = last.attn.qkv(h).view(B, G, 3, nh, D // nh).permute(2, 0, 3, 1, 4)
        attn = (q @ k.transpose(-1, -2) / math.sqrt(D // nh)).softmax(-1)  # (B, heads, G, G)
        out = {"centers": centers, "patch_attention": attn.mean(dim=(1, 2))}
        if not self.config.use_local or self.local_sampler is None:
            return out
        full = enc.blocks.norm(last(x + pos))  # = enc.encode(enc.embed(patches), net_centers)
        V = batch.get((keys.VIEWS, keys.INTRINSICS)).shape[1]
        vidx = torch.full((B,), int(view) % V, dtype=torch.long, device=points.device)
        _, fmap, uv_scale = self.image_outputs(batch, vidx)
        loc = self.local_features(full, centers, fmap, uv_scale, *_view_camera(batch, vidx, points))
        sample_uv, weights = self.local_sampler.sample_points(full, loc["ref_uv"])
        return dict(out, valid=loc["valid"], ref_uv=loc["ref_uv"] / uv_scale[:, None, :],
                    sample_uv=sample_uv / uv_scale[:, None, None, None, :], sample_weight=weights, view=vidx)

    def forward(self, batch: TensorDictBase, generator: torch.Generator | None = None) -> TensorDict:
        c = self.config
        points = batch.get(keys.POINT_CLOUD)
        B = points.shape[0]
        zero = points.new_zeros(())
        out: dict[str, torch.Tensor] = dict(loss_mae=zero, loss_pi=zero, loss_pt=zero, loss_local=zero,
                                            local_valid_fraction=points.new_full((), float("nan")),
                                            **{f"local_num_{k}": zero.long() for k in LOCAL_COUNTS})
        enc = self.encoder
        # FPS + KNN once for both passes (or the batch's precomputed indices: add_group_indices)
        centers, patches, net_centers = enc.group(points, self.batch_group_indices(batch, points))
        # Embedded once for both passes (Point-MAE embeds the visible patches only: here the
        # PatchEmbed BatchNorm statistics also see the masked ones, no per-patch information)
        tokens = enc.embed(patches)

        if c.use_mae:
            mask = random_mask(B, enc.config.num_groups, c.mask_ratio, generator=generator, device=points.device)
            M = num_masked(enc.config.num_groups, c.mask_ratio)
            if M == 0 or M == enc.config.num_groups:
                raise ValueError(f"mask_ratio={c.mask_ratio} masks {M} of {enc.config.num_groups} patches: need 0 < M < G")
            visible = enc.encode(tokens, net_centers, mask, M)
            out["loss_mae"] = self.mae_loss(visible, patches, net_centers, mask)["loss"]

        if self.layout_head is not None or c.use_global or c.use_local:
            full = enc.encode(tokens, net_centers)  # every patch: the global and local losses' tokens
        if self.layout_head is not None:
            pred = self.layout_head(enc.pool(full))
            with _no_autocast(pred.device):
                out["loss_layout"] = chamfer_l2(pred.float(), net_centers.float()).mean()
        if c.use_global or c.use_local:
            V = batch.get((keys.VIEWS, keys.INTRINSICS)).shape[1]
            view = self.choose_views(B, V, points.device, generator)
            glob_i, fmap, uv_scale = self.image_outputs(batch, view)
            if c.use_global:
                feature = enc.pool(full)
                out["loss_pi"] = self._nce(self.image_head(feature), glob_i, 0)
                if self.text_head is not None:
                    out["loss_pt"] = self._nce(self.text_head(feature), self.text_outputs(batch).to(feature), 1)
            if c.use_local:
                loc = self.local_features(full, centers, fmap, uv_scale, *_view_camera(batch, view, points))
                # the mask (not boolean indexing) keeps shapes static: no host sync
                point, image, valid = loc["point"], loc["image"], loc["valid"]
                if c.local_negatives == "batch":  # every valid patch of the batch; "sample": its own sample's
                    point, image, valid = point.flatten(0, 1), image.flatten(0, 1), valid.flatten()
                out["loss_local"] = self._nce(point, image, 2, valid)
                out["local_valid_fraction"] = loc["valid"].sum().to(points.dtype) / valid.numel()
                for k in LOCAL_COUNTS:
                    out[f"local_num_{k}"] = loc[k].sum()

        # a disabled loss is 0 here, its weighted term too
        layout = c.layout_weight * out["loss_layout"] if self.layout_head is not None else zero
        out["loss"] = (c.alpha * out["loss_mae"] + c.beta * out["loss_pi"] + c.gamma * out["loss_pt"]
                       + c.theta * out["loss_local"] + layout)
        out["logit_scale"] = self.logit_scale(0).detach()
        return TensorDict(out, batch_size=[])


def build_pretrainer(cfg: Mapping[str, Any], task_descriptions: Sequence[Sequence[str]] | None = None) -> CLARPretrainer:
    """Build the pre-trainer from a plain / OmegaConf mapping::

        encoder: {preset: small, drop_path_rate: 0.1}        # CLAREncoderConfig.preset (default base)
        pretrain: {mask_ratio: 0.6, use_local: true, ...}   # CLARPretrainConfig.from_dict
        image_teacher: {kind: scratch, global_dim: 256}     # teachers.build_image_teacher
        text_teacher: {kind: minilm}                        # teachers.build_text_teacher ("none": no L_PT)

    ``task_descriptions`` (one list of strings per task id): encoded once into the task table.
    """
    cfg = dict(cfg or {})
    encoder = dict(cfg.get("encoder") or {})
    image_teacher = teachers.build_image_teacher(cfg.get("image_teacher") or {"kind": "scratch"})
    text_teacher = teachers.build_text_teacher(cfg.get("text_teacher") or {"kind": "none"})
    model = CLARPretrainer(CLARPretrainConfig.from_dict(cfg.get("pretrain") or {}),
                           CLAREncoderConfig.preset(encoder.pop("preset", "base"), **encoder), image_teacher=image_teacher,
                           text_dim=text_teacher.dim if text_teacher is not None else None)
    if text_teacher is not None and task_descriptions is not None:
        model.set_task_text_features(teachers.encode_task_descriptions(text_teacher, task_descriptions))
    return model
