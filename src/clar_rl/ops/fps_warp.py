"""Farthest point sampling as one compiled Warp kernel, one thread per cloud: the contract and the
float32 arithmetic of ``fps_torch``, without its per-pick launches."""

from __future__ import annotations

import functools

import torch
from torch import Tensor


@functools.lru_cache(maxsize=None)
def _kernel():
    import warp as wp

    wp.config.quiet = True

    @wp.kernel(enable_backward=False)
    def fps_rows(
        x: wp.array2d(dtype=wp.float32),
        y: wp.array2d(dtype=wp.float32),
        z: wp.array2d(dtype=wp.float32),
        start: wp.array(dtype=wp.int64),
        n_steps: int,
        dist: wp.array2d(dtype=wp.float32),
        out: wp.array2d(dtype=wp.int64),
    ):
        b = wp.tid()
        m_count = x.shape[1]
        sel = int(start[b])
        for k in range(n_steps):
            out[b, k] = wp.int64(sel)
            if k + 1 < n_steps:
                sx = x[b, sel]
                sy = y[b, sel]
                sz = z[b, sel]
                best = float(-3.0e38)
                best_i = int(0)
                for m in range(m_count):
                    dx = x[b, m] - sx
                    dy = y[b, m] - sy
                    dz = z[b, m] - sz
                    d = (dx * dx + dy * dy) + dz * dz
                    cur = wp.min(dist[b, m], d)
                    if m == sel:
                        cur = -1.0
                    dist[b, m] = cur
                    if cur > best:
                        best = cur
                        best_i = m
                sel = best_i

    return fps_rows


def fps_warp(xyz: Tensor, n_steps: int, valid: Tensor) -> Tensor:
    """``fps_torch`` (xyz (B, M, 3), valid (B, M) -> (B, n_steps) int64) on CPU tensors."""
    import warp as wp

    wp.init()
    B = xyz.shape[0]
    x, y, z = (c.contiguous() for c in xyz.to(torch.float32).unbind(-1))
    start = valid.to(torch.uint8).argmax(1).to(torch.int64)  # first valid point
    # the running min-distance: 1e38 unpicked, -1e38 invalid (no pick while a valid point is left)
    dist = torch.full(valid.shape, 1.0e38, dtype=torch.float32).masked_fill_(~valid, -1.0e38)
    out = torch.empty(B, n_steps, dtype=torch.int64, device=xyz.device)
    wp.launch(
        _kernel(),
        dim=B,
        inputs=[wp.from_torch(x), wp.from_torch(y), wp.from_torch(z), wp.from_torch(start), int(n_steps), wp.from_torch(dist)],
        outputs=[wp.from_torch(out)],
        device="cpu",
    )
    return out
