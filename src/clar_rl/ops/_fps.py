"""Farthest point sampling (FPS), ``docs/CONTRACTS.md``: squared distances over xyz, start at the
first valid point, ties to the lowest index, invalid (or non-finite) points never picked, a row
with fewer valid points than requested repeats its picks cyclically (``idx[k] = idx[k mod n_valid]``).

Backends, all returning the reference's indices: ``"torch"`` (the reference, CPU and CUDA),
``"fpsample"`` (the ``fpsample`` package, CPU; its bucket/QuickFPS variants start from the wrong
point in 1.0.2 and are not used), ``"triton"`` (CUDA, ``fps_triton.py``), ``"warp"`` (CPU,
``fps_warp.py``) and ``"auto"`` (:func:`_auto_backend`).
"""

from __future__ import annotations

import functools
import importlib
import operator
from typing import Callable

import torch
from torch import Tensor

FPS_BACKENDS = ("auto", "torch", "fpsample", "triton", "warp")

# Sentinels of the running min-distance: any real squared distance is >= 0, so a picked point
# (-1) or an invalid point (-inf) can only win argmax once no valid unpicked point is left.
_PICKED = -1.0
_INVALID = float("-inf")


def check_num_points(num_points, name: str = "num_points") -> int:
    """``num_points`` as an int, or ``ValueError`` if it is not a positive integer (2.5, "1024", True)."""
    try:
        if isinstance(num_points, bool):
            raise TypeError
        n = operator.index(num_points)  # ints and integer tensors/numpy scalars; never rounds a float
    except TypeError:
        raise ValueError(f"{name} must be a positive integer (points per cloud), got {num_points!r} "
                         f"({type(num_points).__name__}); pass an int such as 1024") from None
    if n < 1:
        raise ValueError(f"{name} must be a positive integer (points per cloud), got {n}")
    return int(n)


def farthest_point_sample(
    points: Tensor,
    num_samples: int,
    *,
    valid: Tensor | None = None,
    backend: str = "auto",
) -> Tensor:
    """Indices (..., N) int64 of a farthest point sample of each cloud ``points`` (..., M, C >= 3,
    xyz metres first); ``valid`` (..., M) bool: False (or non-finite) points are never picked.

    Raises ValueError where a row has no valid point (naming the rows), or on bad shapes / backend.
    """
    num_samples = check_num_points(num_samples, "num_samples")
    xyz, valid, lead = _flatten_inputs(points, valid)
    n_valid = valid.sum(-1)
    lo, hi = torch.stack((n_valid.min(), n_valid.max())).tolist()  # the one host sync
    if lo == 0:
        _raise_if_empty_rows(n_valid, lead)
    picks = _backend_fn(backend, xyz)(xyz, min(num_samples, hi), valid)
    cols = torch.arange(num_samples, device=picks.device).unsqueeze(0) % n_valid.unsqueeze(1)
    return picks.gather(1, cols).reshape(*lead, num_samples)


def _flatten_inputs(points: Tensor, valid: Tensor | None) -> tuple[Tensor, Tensor, torch.Size]:
    """Check shapes; return xyz (B, M, 3), valid (B, M) bool and the leading shape."""
    if points.dim() < 2 or points.shape[-1] < 3:
        raise ValueError(f"points must be (..., M, C>=3), got {tuple(points.shape)}")
    lead, M = points.shape[:-2], points.shape[-2]
    xyz = points[..., :3].reshape(-1, M, 3)
    if xyz.dtype in (torch.float16, torch.bfloat16):
        xyz = xyz.float()
    if valid is not None and valid.shape != points.shape[:-1]:
        raise ValueError(f"valid must be {tuple(points.shape[:-1])}, got {tuple(valid.shape)}")
    finite = torch.isfinite(xyz).all(-1)
    valid = finite if valid is None else valid.reshape(-1, M).to(torch.bool) & finite
    # zero invalid coordinates: a NaN would survive torch.minimum against -inf and win argmax
    xyz = torch.where(valid.unsqueeze(-1), xyz, torch.zeros((), device=xyz.device, dtype=xyz.dtype))
    return xyz, valid, lead


def _raise_if_empty_rows(n_valid: Tensor, lead: torch.Size) -> None:
    """ValueError naming the batch rows (as index tuples of the leading shape) with no valid point."""
    empty = torch.nonzero(n_valid == 0).flatten().tolist()
    shape = tuple(lead) or (1,)
    rows = [tuple(torch.unravel_index(torch.tensor(r), shape)) for r in empty[:10]]
    names = [tuple(int(i) for i in r) if len(r) > 1 else int(r[0]) for r in rows]
    more = f" (and {len(empty) - 10} more)" if len(empty) > 10 else ""
    raise ValueError(f"farthest_point_sample: no valid point in batch rows {names}{more}")


def _backend_fn(backend: str, xyz: Tensor) -> Callable[[Tensor, int, Tensor], Tensor]:
    """The FPS function of ``backend`` for the flattened (B, M, 3) input."""
    if backend not in FPS_BACKENDS:
        raise ValueError(f"unknown FPS backend {backend!r}; choose one of {FPS_BACKENDS}")
    if backend == "auto":
        backend = _auto_backend(xyz)
    device = xyz.device.type
    if backend == "fpsample" and device != "cpu":
        raise ValueError("FPS backend 'fpsample' runs on CPU tensors only")
    if backend == "warp" and device != "cpu":  # one thread per cloud: far too serial for a GPU
        raise ValueError("FPS backend 'warp' runs on CPU tensors only; use 'triton' or 'torch' on CUDA")
    if backend == "triton":
        from clar_rl.ops.fps_triton import fps_triton, interpreting

        if device != "cuda" and not interpreting():
            raise ValueError("FPS backend 'triton' runs on CUDA tensors only (or CPU under TRITON_INTERPRET=1)")
        return fps_triton
    if backend == "warp":
        from clar_rl.ops.fps_warp import fps_warp

        return fps_warp
    return fps_fpsample if backend == "fpsample" else fps_torch


def _auto_backend(xyz: Tensor) -> str:
    """The fastest backend that returns the reference's indices: on CUDA "triton" when importable
    (one launch per batch, not per pick), else "torch"; on CPU for float32 "fpsample" when installed
    (faster per core than batched torch, bench/fps.py), else "warp"; "torch" otherwise."""
    if xyz.device.type == "cuda":
        return "triton" if triton_available() else "torch"
    if xyz.device.type == "cpu" and xyz.dtype == torch.float32:
        return "fpsample" if fpsample_available() else "warp"
    return "torch"


@functools.lru_cache(maxsize=None)
def triton_available() -> bool:
    """True when the optional Triton FPS kernel can be imported."""
    from clar_rl.ops.fps_triton import AVAILABLE

    return AVAILABLE


def fps_torch(xyz: Tensor, n_steps: int, valid: Tensor) -> Tensor:
    """Batched iterative FPS: xyz (B, M, 3), valid (B, M) (a True per row) -> the first ``n_steps``
    picks (B, S) int64 (columns past a row's n_valid are arbitrary)."""
    B, M, _ = xyz.shape
    # contiguous coordinate planes: every per-step op is a dense (B, M) kernel
    x, y, z = (c.contiguous() for c in xyz.unbind(-1))
    dist = torch.full((B, M), float("inf"), device=xyz.device, dtype=xyz.dtype)
    dist.masked_fill_(~valid, _INVALID)
    d = torch.empty_like(dist)
    tmp = torch.empty_like(dist)
    out = torch.empty(B, n_steps, device=xyz.device, dtype=torch.long)
    sel = valid.to(torch.uint8).argmax(1, keepdim=True)  # first valid point
    for k in range(n_steps):
        out[:, k : k + 1] = sel
        if k + 1 == n_steps:
            break
        # d = |p - p[sel]|^2 per row, summed as (dx^2 + dy^2) + dz^2 (the other backends' order)
        torch.sub(x, x.gather(1, sel), out=d)
        d.mul_(d)
        for c in (y, z):
            torch.sub(c, c.gather(1, sel), out=tmp)
            d.add_(tmp.mul_(tmp))
        torch.minimum(dist, d, out=dist)
        # mark the pick (its distance is 0) so that duplicates of it still win ties
        dist.scatter_(1, sel, _PICKED)
        sel = dist.argmax(1, keepdim=True)
    return out


def fps_fpsample(xyz: Tensor, n_steps: int, valid: Tensor) -> Tensor:
    """``fps_torch`` by ``fpsample.fps_sampling`` (float32, one row at a time): only the valid
    points are passed, REVERSED with ``start_idx`` = last, since fpsample breaks ties towards the
    highest index; a row where it re-picked a duplicate point is recomputed with ``fps_torch``."""
    if not fpsample_available():
        raise ImportError("FPS backend 'fpsample' needs `pip install fpsample` (extra: clar_rl[fps])")
    import fpsample
    import numpy as np

    B = xyz.shape[0]
    out = torch.zeros(B, n_steps, dtype=torch.long)
    xyz_np = xyz.detach().cpu().to(torch.float32).numpy()
    valid_np = valid.cpu().numpy()
    for b in range(B):
        keep = np.flatnonzero(valid_np[b])[::-1]
        n_b = min(n_steps, keep.size)
        if keep.size == 1:
            picks = np.zeros(1, dtype=np.int64)
        else:
            pts = np.ascontiguousarray(xyz_np[b, keep])
            picks = fpsample.fps_sampling(pts, n_b, start_idx=keep.size - 1).astype(np.int64)
        if np.unique(picks).size < n_b:
            row = fps_torch(xyz[b : b + 1].cpu(), n_b, valid[b : b + 1].cpu())[0]
        else:
            row = torch.from_numpy(keep[picks].copy())
        out[b, :n_b] = row
    return out.to(xyz.device)


@functools.lru_cache(maxsize=None)
def fpsample_available() -> bool:
    """True when the optional ``fpsample`` package can be imported."""
    try:
        importlib.import_module("fpsample")
    except ImportError:
        return False
    return True
