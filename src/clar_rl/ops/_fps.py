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
import operator
import os
from typing import Callable, Literal

import torch
from torch import Tensor

Backend = Literal["auto", "torch", "fpsample", "triton", "warp"]
FPS_BACKENDS = ("auto", "torch", "fpsample", "triton", "warp")

# Sentinels of the running min-distance: any real squared distance is >= 0, so a picked point
# (-1) or an invalid point (-inf) can only win argmax once no valid unpicked point is left.
_PICKED = -1.0
_INVALID = float("-inf")


def farthest_point_sample(
    points: Tensor,
    num_samples: int,
    *,
    valid: Tensor | None = None,
    backend: Backend = "auto",
) -> Tensor:
    """Indices (..., N) int64 of a farthest point sample of each cloud ``points`` (..., M, C >= 3,
    xyz metres first); ``valid`` (..., M) bool: False (or non-finite) points are never picked.

    Raises ValueError where a row has no valid point (naming the rows), or on bad shapes / backend.
    """
    xyz, valid, lead = _flatten_inputs(points, valid, num_samples)
    n_valid = valid.sum(-1)
    lo, hi = torch.stack((n_valid.min(), n_valid.max())).tolist()  # the one host sync
    if lo == 0:
        _raise_if_empty_rows(n_valid, lead)
    picks = _BACKEND_FNS[_resolve_backend(backend, xyz)](xyz, min(num_samples, hi), valid)
    return pad_cyclic(picks, n_valid, num_samples).reshape(*lead, num_samples)


def pad_cyclic(picks: Tensor, n_valid: Tensor, num_samples: int) -> Tensor:
    """The padding rule ``idx[k] = picks[k mod n_valid]``: picks (B, S), n_valid (B,) -> (B, N) int64."""
    cols = torch.arange(num_samples, device=picks.device).unsqueeze(0) % n_valid.unsqueeze(1)
    return picks.gather(1, cols)


def _flatten_inputs(points: Tensor, valid: Tensor | None, num_samples: int) -> tuple[Tensor, Tensor, torch.Size]:
    """Check shapes; return xyz (B, M, 3), valid (B, M) bool and the leading shape."""
    if points.dim() < 2 or points.shape[-1] < 3:
        raise ValueError(f"points must be (..., M, C>=3), got {tuple(points.shape)}")
    try:
        if isinstance(num_samples, bool):
            raise TypeError
        operator.index(num_samples)  # a float such as 2.5 is refused, never rounded
    except TypeError:
        raise ValueError(f"num_samples must be a positive integer, got {num_samples!r} ({type(num_samples).__name__})") from None
    if num_samples < 1:
        raise ValueError(f"num_samples must be >= 1, got {num_samples}")
    lead, M = points.shape[:-2], points.shape[-2]
    xyz = points[..., :3].reshape(-1, M, 3)
    if xyz.dtype in (torch.float16, torch.bfloat16):
        xyz = xyz.float()
    finite = torch.isfinite(xyz).all(-1)
    if valid is None:
        valid = finite
    else:
        if valid.shape != points.shape[:-1]:
            raise ValueError(f"valid must be {tuple(points.shape[:-1])}, got {tuple(valid.shape)}")
        valid = valid.reshape(-1, M).to(torch.bool) & finite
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


def _resolve_backend(backend: str, xyz: Tensor) -> str:
    """Concrete backend for ``backend`` and the flattened (B, M, 3) input."""
    if backend not in FPS_BACKENDS:
        raise ValueError(f"unknown FPS backend {backend!r}; choose one of {FPS_BACKENDS}")
    device = xyz.device
    if backend == "auto":
        return _auto_backend(xyz)
    if backend == "fpsample" and device.type != "cpu":
        raise ValueError("FPS backend 'fpsample' runs on CPU tensors only")
    if backend == "triton" and device.type != "cuda" and os.environ.get("TRITON_INTERPRET", "0") != "1":
        raise ValueError("FPS backend 'triton' runs on CUDA tensors only (or CPU under TRITON_INTERPRET=1)")
    return backend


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
    try:
        from clar_rl.ops import fps_triton
    except ImportError:
        return False
    return fps_triton.AVAILABLE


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
        _sq_dist_to(x, y, z, sel, d, tmp)
        torch.minimum(dist, d, out=dist)
        # mark the pick (its distance is 0) so that duplicates of it still win ties
        dist.scatter_(1, sel, _PICKED)
        sel = dist.argmax(1, keepdim=True)
    return out


def _sq_dist_to(x: Tensor, y: Tensor, z: Tensor, sel: Tensor, d: Tensor, tmp: Tensor) -> None:
    """d = |p - p[sel]|^2 per row, summed as (dx^2 + dy^2) + dz^2 into preallocated buffers."""
    torch.sub(x, x.gather(1, sel), out=d)
    d.mul_(d)
    torch.sub(y, y.gather(1, sel), out=tmp)
    tmp.mul_(tmp)
    d.add_(tmp)
    torch.sub(z, z.gather(1, sel), out=tmp)
    tmp.mul_(tmp)
    d.add_(tmp)


def fps_fpsample(xyz: Tensor, n_steps: int, valid: Tensor) -> Tensor:
    """``fps_torch`` by ``fpsample.fps_sampling`` (float32, one row at a time): only the valid
    points are passed, REVERSED with ``start_idx`` = last, since fpsample breaks ties towards the
    highest index; a row where it re-picked a duplicate point is recomputed with ``fps_torch``."""
    fpsample = _import_fpsample()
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
        _import_fpsample()
    except ImportError:
        return False
    return True


def _import_fpsample():
    try:
        import fpsample
    except ImportError as e:  # depends on the environment
        raise ImportError("FPS backend 'fpsample' needs `pip install fpsample` (extra: clar_rl[fps])") from e
    return fpsample


def _fps_triton(xyz: Tensor, n_steps: int, valid: Tensor) -> Tensor:
    from clar_rl.ops import fps_triton

    return fps_triton.fps_triton(xyz, n_steps, valid)


def _fps_warp(xyz: Tensor, n_steps: int, valid: Tensor) -> Tensor:
    from clar_rl.ops.fps_warp import fps_warp

    if xyz.device.type != "cpu":
        # one thread per cloud: far too serial for a GPU
        raise ValueError("FPS backend 'warp' runs on CPU tensors only; use 'triton' or 'torch' on CUDA")
    return fps_warp(xyz, n_steps, valid)


_BACKEND_FNS: dict[str, Callable[[Tensor, int, Tensor], Tensor]] = {
    "torch": fps_torch,
    "fpsample": fps_fpsample,
    "triton": _fps_triton,
    "warp": _fps_warp,
}
