"""The optimizer and learning-rate schedule of the training loop: AdamW without weight decay on
biases, norms, positional embeddings, tokens and ``logit_scale``; linear warm-up then cosine decay
per optimizer step (Point-MAE's recipe, per step instead of per epoch).
"""

from __future__ import annotations

import math
from typing import Sequence

import torch
from torch import nn


#: A parameter whose dotted name has a component containing one of these is not weight-decayed.
#: Positional embeddings include the weights of Point-MAE's pos-embedding MLP (a module called
#: ``pos_embed``): decaying them pulls the centre encoding towards zero, which only hurts.
NO_DECAY_PATTERNS: tuple[str, ...] = ("pos_embed", "pos_emb", "positional_embedding", "cls_pos", "cls_token",
                                      "mask_token", "logit_scale")

_NORM_TYPES: tuple[type, ...] = (nn.modules.batchnorm._NormBase, nn.LayerNorm, nn.GroupNorm, nn.LocalResponseNorm,
                                 nn.RMSNorm)


def split_weight_decay_params(
    model: nn.Module,
) -> tuple[list[tuple[str, nn.Parameter]], list[tuple[str, nn.Parameter]]]:
    """(decay, no_decay) lists of ``(name, parameter)`` over the trainable parameters.

    No decay: parameters of normalisation modules, biases, anything with fewer than 2 dimensions
    (norm gains, scalars such as ``logit_scale``), and names matching :data:`NO_DECAY_PATTERNS`.
    Frozen parameters (``requires_grad=False``, e.g. a frozen teacher) are left out entirely."""
    norm_params = {id(p) for m in model.modules() if isinstance(m, _NORM_TYPES) for p in m.parameters(recurse=False)}
    decay: list[tuple[str, nn.Parameter]] = []
    no_decay: list[tuple[str, nn.Parameter]] = []
    for name, p in model.named_parameters():
        if not p.requires_grad:
            continue
        parts = name.split(".")
        skip = (id(p) in norm_params or parts[-1] == "bias" or p.ndim < 2
                or any(pat in part for part in parts for pat in NO_DECAY_PATTERNS))
        (no_decay if skip else decay).append((name, p))
    return decay, no_decay


def build_optimizer(model: nn.Module, lr: float, weight_decay: float, betas: Sequence[float] = (0.9, 0.999), *,
                    fused: bool | None = None) -> torch.optim.AdamW:
    """AdamW with param groups ``"decay"`` (``weight_decay``) and ``"no_decay"`` (0) of
    :func:`split_weight_decay_params`, carrying ``group_name`` and ``param_names``. ``fused=None``: the
    fused kernel when every parameter is on CUDA (the step is launch bound there, ``bench/pretrain.py``)."""
    decay, no_decay = split_weight_decay_params(model)
    groups = []
    for group_name, items, wd in (("decay", decay, weight_decay), ("no_decay", no_decay, 0.0)):
        if items:
            groups.append({"params": [p for _, p in items], "param_names": [n for n, _ in items], "weight_decay": wd,
                           "group_name": group_name})
    if not groups:
        raise ValueError("model has no trainable parameters")
    if fused is None and all(p.is_cuda for _, p in decay + no_decay):
        fused = True
    return torch.optim.AdamW(groups, lr=lr, betas=tuple(betas), fused=fused)


def cosine_warmup_factor(step: int, warmup_steps: int, total_steps: int, min_lr_ratio: float = 0.0) -> float:
    """LR multiplier of 0-based optimizer step ``step``: ``(step + 1) / warmup_steps`` during the warm-up,
    then a cosine from 1 to ``min_lr_ratio`` at ``total_steps``, ``min_lr_ratio`` after."""
    if step < warmup_steps:
        return (step + 1) / warmup_steps
    progress = min(1.0, (step - warmup_steps) / max(1, total_steps - warmup_steps))
    return min_lr_ratio + (1.0 - min_lr_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))


def cosine_with_warmup(
    optimizer: torch.optim.Optimizer, warmup_steps: int, total_steps: int, min_lr_ratio: float = 0.0
) -> torch.optim.lr_scheduler.LambdaLR:
    """``LambdaLR`` over :func:`cosine_warmup_factor`. A plain lambda on purpose: ``LambdaLR.state_dict``
    does not store it, so a resumed run keeps its own config's schedule (only ``last_epoch`` is restored)."""
    return torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda step: cosine_warmup_factor(step, warmup_steps, total_steps, min_lr_ratio))
