"""Farthest point sampling (FPS) with a masked, deterministic, padded contract.

Contract (``docs/CONTRACTS.md``):

* Distances are squared Euclidean over the first 3 channels.
* The start point of each row is its first valid point (deterministic, no RNG).
* Each next pick is the valid, not yet picked point farthest from the picked set; ties go to the
  lowest index (``torch.argmax`` semantics).
* A row with fewer valid points than requested gets its ``n_valid`` distinct picks, then repeats
  them cyclically: ``idx[k] = idx[k mod n_valid]``.
* Invalid points (``valid=False`` or a non-finite coordinate) are never picked.
* A row without any valid point raises ``ValueError`` naming the rows.

Backends:

* ``"torch"``: batched iterative FPS in pure torch (CPU and CUDA); the reference.
* ``"fpsample"``: the ``fpsample`` package (CPU, vanilla FPS in float32, one row at a time,
  single-threaded), made to return the reference's indices (see ``fps_fpsample``). Raw fpsample
  differs: its vanilla FPS breaks exact distance ties towards the highest index (about 1 row in 16
  of 16k-point float32 clouds has such a tie) and can re-pick a picked duplicate point. Its
  bucket/QuickFPS variants are not used: in fpsample 1.0.2 they build the KD-tree by reordering
  the points in place and then read ``start_idx`` in the reordered array, so they start from an
  unrelated point (the rest of their sequence is exact FPS from that point).
* ``"triton"``: one Triton program per cloud (CUDA only, optional; see ``fps_triton.py``).
* ``"auto"``: the fastest backend that gives the reference's indices: ``"triton"`` on CUDA when
  importable, else ``"torch"``; on CPU ``"fpsample"`` for float32 input when installed, else
  ``"torch"`` (see ``_auto_backend`` for the measurements behind this).
"""

from __future__ import annotations

import functools
import operator
from typing import Callable, Literal

import torch
from torch import Tensor

Backend = Literal["auto", "torch", "fpsample", "triton", "warp"]
BACKENDS = ("auto", "torch", "fpsample", "triton", "warp")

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
    """Indices of a farthest point sample of each cloud.

    Args:
        points: (..., M, C) with C >= 3; the first 3 channels are positions (metres).
        num_samples: N >= 1, number of indices per cloud.
        valid: optional (..., M) bool; False points are never picked. Points with a non-finite
            coordinate are treated as invalid too.
        backend: "auto", "torch", "fpsample" (CPU only) or "triton" (CUDA only).

    Returns:
        idx: (..., N) int64 on the device of ``points``.

    Raises:
        ValueError: a row has no valid point (the message names the rows), or bad shapes/backend.
    """
    xyz, valid, lead = _flatten_inputs(points, valid, num_samples)
    n_valid = valid.sum(-1)
    lo, hi = torch.stack((n_valid.min(), n_valid.max())).tolist()  # the one host sync
    if lo == 0:
        _raise_if_empty_rows(n_valid, lead)
    fn = _BACKEND_FNS[_resolve_backend(backend, xyz)]
    n_steps = min(num_samples, hi)
    picks = fn(xyz, n_steps, valid)
    idx = pad_cyclic(picks, n_valid, num_samples)
    return idx.reshape(*lead, num_samples)


def pad_cyclic(picks: Tensor, n_valid: Tensor, num_samples: int) -> Tensor:
    """Apply the padding rule ``idx[k] = picks[k mod n_valid]``.

    Args:
        picks: (B, S) int64, the first min(S, n_valid) columns of each row are its distinct picks.
        n_valid: (B,) int64 >= 1, valid points per row.
        num_samples: N, output length.

    Returns:
        (B, N) int64.
    """
    k = torch.arange(num_samples, device=picks.device)
    # For n_valid >= N this is k itself; S >= min(N, n_valid) keeps every gathered column in range.
    cols = k.unsqueeze(0) % n_valid.unsqueeze(1)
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
        # Half precision squared distances lose too much: compare in float32.
        xyz = xyz.float()
    finite = torch.isfinite(xyz).all(-1)
    if valid is None:
        valid = finite
    else:
        if valid.shape != points.shape[:-1]:
            raise ValueError(f"valid must be {tuple(points.shape[:-1])}, got {tuple(valid.shape)}")
        valid = valid.reshape(-1, M).to(torch.bool) & finite
    # Zero invalid coordinates: a NaN would survive torch.minimum against the -inf sentinel and
    # then win argmax.
    xyz = torch.where(valid.unsqueeze(-1), xyz, torch.zeros((), device=xyz.device, dtype=xyz.dtype))
    return xyz, valid, lead


def _raise_if_empty_rows(n_valid: Tensor, lead: torch.Size) -> None:
    """ValueError naming the batch rows (as index tuples of the leading shape) with no valid point."""
    empty = torch.nonzero(n_valid == 0).flatten().tolist()
    if not empty:
        return
    shape = tuple(lead) or (1,)
    rows = [tuple(torch.unravel_index(torch.tensor(r), shape)) for r in empty[:10]]
    names = [tuple(int(i) for i in r) if len(r) > 1 else int(r[0]) for r in rows]
    more = f" (and {len(empty) - 10} more)" if len(empty) > 10 else ""
    raise ValueError(f"farthest_point_sample: no valid point in batch rows {names}{more}")


def _resolve_backend(backend: str, xyz: Tensor) -> str:
    """Concrete backend for ``backend`` and the flattened (B, M, 3) input."""
    if backend not in BACKENDS:
        raise ValueError(f"unknown FPS backend {backend!r}; choose one of {BACKENDS}")
    device = xyz.device
    if backend == "auto":
        return _auto_backend(xyz)
    if backend == "fpsample" and device.type != "cpu":
        raise ValueError("FPS backend 'fpsample' runs on CPU tensors only")
    if backend == "triton" and device.type != "cuda" and not _triton_interpreting():
        raise ValueError("FPS backend 'triton' runs on CUDA tensors only (or CPU under TRITON_INTERPRET=1)")
    return backend


def _auto_backend(xyz: Tensor) -> str:
    """The fastest backend that returns the reference's indices for this input.

    CUDA: "triton" when importable (one kernel launch per batch instead of one launch per pick:
    many times the torch backend), else "torch".
    CPU: "fpsample" for float32 input when installed, else "warp" (the same arithmetic, compiled).
    fpsample runs on one core and is faster per core than batched torch at every shape; torch's
    dozen parallel ops per pick slow down sharply whenever another process holds a core, which
    fpsample does not (bench/fps.py; figures in bench/results/code_comment_figures.md). fpsample
    computes in float32, so float64 input always uses "torch".
    """
    if xyz.device.type == "cuda":
        return "triton" if triton_available() else "torch"
    if xyz.device.type == "cpu" and xyz.dtype == torch.float32:
        # fpsample when installed (extra clar_rl[fps]); else the Warp kernel (same arithmetic,
        # compiled, always installed with clar_rl): both exact, far from launch-bound for one cloud.
        return "fpsample" if fpsample_available() else "warp"
    return "torch"


def _triton_interpreting() -> bool:
    import os

    return os.environ.get("TRITON_INTERPRET", "0") == "1"


@functools.lru_cache(maxsize=None)
def triton_available() -> bool:
    """True when the optional Triton FPS kernel can be imported."""
    try:
        from clar_rl.ops import fps_triton
    except ImportError:
        return False
    return fps_triton.AVAILABLE


# ---------------------------------------------------------------------------------------------
# torch backend (reference)


def fps_torch(xyz: Tensor, n_steps: int, valid: Tensor) -> Tensor:
    """Batched iterative FPS: the first ``n_steps`` picks of each row.

    Args:
        xyz: (B, M, 3) float positions.
        n_steps: S >= 1 picks to make.
        valid: (B, M) bool, every row with at least one True.

    Returns:
        (B, S) int64. Columns past a row's n_valid are arbitrary (picked points again).
    """
    B, M, _ = xyz.shape
    # Separate contiguous coordinate planes make every per-step op a dense (B, M) kernel instead
    # of a strided reduction over a size-3 axis.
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
        # The picked point's own distance is 0; mark it so duplicates of it still win ties.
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


# ---------------------------------------------------------------------------------------------
# fpsample backend (CPU)


def fps_fpsample(xyz: Tensor, n_steps: int, valid: Tensor) -> Tensor:
    """FPS of each row with ``fpsample.fps_sampling`` (vanilla, exact, float32), one row at a time.

    Made to return the reference's indices for float32 input:

    * only the row's valid points are passed, so invalid points cannot be picked;
    * they are passed in REVERSED order with ``start_idx`` = last: fpsample breaks distance ties
      towards the highest index, which after the reversal is the lowest original index, as
      ``torch.argmax`` does; its per-point squared distances ((dx^2 + dy^2) + dz^2 in float32) are
      bitwise those of ``fps_torch``;
    * fpsample may re-pick an already picked point once only exact duplicates are left; such a row
      (repeated indices among its distinct picks) is recomputed with ``fps_torch``.

    Args / Returns: as ``fps_torch``.
    """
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

    if not fps_triton.AVAILABLE:
        raise ImportError("FPS backend 'triton' needs the `triton` package (installed with CUDA torch)")
    return fps_triton.fps_triton(xyz, n_steps, valid)


def _fps_warp(xyz: Tensor, n_steps: int, valid: Tensor) -> Tensor:
    from clar_rl.ops.fps_warp import fps_warp

    if xyz.device.type != "cpu":
        # one thread per cloud: right for a CPU, far too serial for a GPU (use "triton" there)
        raise ValueError("FPS backend 'warp' runs on CPU tensors only; use 'triton' or 'torch' on CUDA")
    return fps_warp(xyz, n_steps, valid)


_BACKEND_FNS: dict[str, Callable[[Tensor, int, Tensor], Tensor]] = {
    "torch": fps_torch,
    "fpsample": fps_fpsample,
    "triton": _fps_triton,
    "warp": _fps_warp,
}
