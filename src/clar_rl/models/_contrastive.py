"""CLAR's contrastive alignment loss: :func:`info_nce` and the learnable :class:`LogitScale`."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from clar_rl.models._encoder import _no_autocast

LOGIT_SCALE_INIT = math.log(1.0 / 0.07)
LOGIT_SCALE_MAX = math.log(100.0)


def info_nce(u: torch.Tensor, v: torch.Tensor, logit_scale: torch.Tensor | float, exclude_positive_from_denominator: bool = True,
             *, valid: torch.Tensor | None = None, reduction: str = "mean") -> torch.Tensor:
    """Symmetric InfoNCE between paired rows of u (..., M, D) and v (..., M, D).

    ``logit_scale`` is the multiplier 1/tau (already exponentiated). With s_ij = scale <u_i, v_j>:

        S(U, V)_i = s_ii - log sum_{j in J(i)} exp(s_ij)
        S(V, U)_i = s_ii - log sum_{j in J(i)} exp(s_ji)
        loss      = -1/2 * reduce_i [S(U, V)_i + S(V, U)_i]

    ``exclude_positive_from_denominator=True``: the paper's J(i) = {j != i} (needs M >= 2; the loss
    can go below 0); False: CLIP's, J(i) = all j. ``reduction="mean"`` averages over i (a sum makes
    the loss scale with the batch; the paper writes a sum: "sum"). Rows are L2-normalised first.
    ``valid`` (..., M) bool keeps only those pairs, with static shapes (no host sync);
    too few valid pairs give 0. Leading dimensions are independent groups, contrasted only within.
    """
    if u.dim() < 2 or u.shape != v.shape:
        raise ValueError(f"info_nce needs u, v of the same shape (..., M, D), got {tuple(u.shape)} and {tuple(v.shape)}")
    if reduction not in ("mean", "sum"):
        raise ValueError(f"reduction must be 'mean' or 'sum', got {reduction!r}")
    M = u.shape[-2]
    if valid is None and exclude_positive_from_denominator and M < 2:
        raise ValueError(f"the paper's InfoNCE (denominator over j != i) needs at least 2 pairs, got {M}")
    if valid is not None and tuple(valid.shape) != tuple(u.shape[:-1]):
        raise ValueError(f"valid must have shape {tuple(u.shape[:-1])} (one flag per pair), got {tuple(valid.shape)}")
    with _no_autocast(u.device):
        u, v = F.normalize(u.float(), dim=-1), F.normalize(v.float(), dim=-1)
        logits = logit_scale * (u @ v.transpose(-1, -2))
        pos = logits.diagonal(dim1=-2, dim2=-1)
        drop = torch.eye(M, dtype=torch.bool, device=logits.device) if exclude_positive_from_denominator else None
        if valid is not None:
            invalid = ~valid.to(device=logits.device, dtype=torch.bool)
            pair_drop = invalid[..., :, None] | invalid[..., None, :]
            drop = pair_drop if drop is None else drop | pair_drop
        if drop is not None:
            # a finite fill: an all-dropped row stays finite, its zero gradient never NaN as through -inf
            logits = logits.masked_fill(drop, -1e9)
        s_uv = pos - torch.logsumexp(logits, dim=-1)
        s_vu = pos - torch.logsumexp(logits, dim=-2)
        per_pair = -0.5 * (s_uv + s_vu)
        if valid is None:
            return per_pair.mean() if reduction == "mean" else per_pair.sum()
        n = valid.sum(-1, keepdim=True)
        use = valid.to(torch.bool) & (n >= (2 if exclude_positive_from_denominator else 1))
        total = torch.where(use, per_pair, torch.zeros_like(per_pair)).sum()
        return total / use.sum().clamp_min(1) if reduction == "mean" else total


class LogitScale(nn.Module):
    """Learnable log(1/tau), init log(1/0.07); ``forward()`` returns exp(clamp(param, 0, ln 100)).
    ``clamp_()`` (after each optimiser step, as OpenCLIP) keeps the parameter itself in range."""

    def __init__(self, init: float = LOGIT_SCALE_INIT):
        super().__init__()
        self.log_scale = nn.Parameter(torch.tensor(float(init)))

    def forward(self) -> torch.Tensor:
        return self.log_scale.clamp(0.0, LOGIT_SCALE_MAX).exp()

    @torch.no_grad()
    def clamp_(self) -> None:
        self.log_scale.clamp_(0.0, LOGIT_SCALE_MAX)
