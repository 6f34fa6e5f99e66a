"""Optional Triton FPS kernel: one program per cloud, all iterations inside the kernel
(``AVAILABLE`` is False without ``triton``). The points stay in registers (M <=
``MAX_REGISTER_BLOCK``) or stream from a per-cloud scratch row.

Bitwise the torch backend's indices: distances ((dx*dx) + dy*dy) + dz*dz without FMA contraction,
ties to the lowest index, the same sentinels. ``TRITON_INTERPRET=1`` runs it on CPU tensors.
"""

from __future__ import annotations

import os

import torch
from torch import Tensor

try:
    import triton
    import triton.language as tl
except ImportError:  # triton ships with CUDA builds of torch only
    AVAILABLE = False
else:
    AVAILABLE = True

# Largest power-of-two block kept in registers (with 16 warps: 32 points per thread, 4 values each).
MAX_REGISTER_BLOCK = 16384
# Chunk length of the streaming kernel for larger clouds.
STREAM_BLOCK = 4096


def interpreting() -> bool:
    """True when Triton runs kernels in its CPU interpreter (TRITON_INTERPRET=1)."""
    return os.environ.get("TRITON_INTERPRET", "0") == "1"


if AVAILABLE:

    @triton.jit
    def _fps_register_kernel(
        x_ptr, y_ptr, z_ptr, valid_ptr, start_ptr, out_ptr,
        M, out_stride, n_steps,
        BLOCK: tl.constexpr,
    ):
        """One cloud per program; all M points in registers. Planes are (B, M) contiguous."""
        b = tl.program_id(0).to(tl.int64)
        offs = tl.arange(0, BLOCK)
        inside = offs < M
        base = b * M
        x = tl.load(x_ptr + base + offs, mask=inside, other=0.0)
        y = tl.load(y_ptr + base + offs, mask=inside, other=0.0)
        z = tl.load(z_ptr + base + offs, mask=inside, other=0.0)
        ok = tl.load(valid_ptr + base + offs, mask=inside, other=0) != 0
        dist = tl.where(ok, float("inf"), float("-inf")).to(x.dtype)
        sel = tl.load(start_ptr + b).to(tl.int32)
        for k in range(n_steps):
            tl.store(out_ptr + b * out_stride + k, sel.to(tl.int64))
            cx = tl.load(x_ptr + base + sel)
            cy = tl.load(y_ptr + base + sel)
            cz = tl.load(z_ptr + base + sel)
            dx = x - cx
            dy = y - cy
            dz = z - cz
            d = dx * dx
            d = d + dy * dy
            d = d + dz * dz
            dist = tl.minimum(dist, d)
            dist = tl.where(offs == sel, -1.0, dist).to(x.dtype)
            _, sel = tl.max(dist, axis=0, return_indices=True, return_indices_tie_break_left=True)
            sel = sel.to(tl.int32)

    @triton.jit
    def _fps_stream_kernel(
        x_ptr, y_ptr, z_ptr, valid_ptr, start_ptr, out_ptr, dist_ptr,
        M, out_stride, n_steps, num_chunks,
        BLOCK: tl.constexpr,
    ):
        """One cloud per program; points stream through in num_chunks chunks of BLOCK, the running
        min-distance lives in a (B, M) scratch row ``dist_ptr`` (initialised by the caller)."""
        b = tl.program_id(0).to(tl.int64)
        base = b * M
        offs0 = tl.arange(0, BLOCK)
        sel = tl.load(start_ptr + b).to(tl.int32)
        for k in range(n_steps):
            tl.store(out_ptr + b * out_stride + k, sel.to(tl.int64))
            cx = tl.load(x_ptr + base + sel)
            cy = tl.load(y_ptr + base + sel)
            cz = tl.load(z_ptr + base + sel)
            best_val = tl.full((), float("-inf"), x_ptr.dtype.element_ty)
            best_idx = tl.full((), 0, tl.int32)
            for c in range(num_chunks):
                offs = c * BLOCK + offs0
                inside = offs < M
                x = tl.load(x_ptr + base + offs, mask=inside, other=0.0)
                y = tl.load(y_ptr + base + offs, mask=inside, other=0.0)
                z = tl.load(z_ptr + base + offs, mask=inside, other=0.0)
                dist = tl.load(dist_ptr + base + offs, mask=inside, other=float("-inf"))
                dx = x - cx
                dy = y - cy
                dz = z - cz
                d = dx * dx
                d = d + dy * dy
                d = d + dz * dz
                dist = tl.minimum(dist, d)
                dist = tl.where(offs == sel, -1.0, dist).to(x.dtype)
                tl.store(dist_ptr + base + offs, dist, mask=inside)
                cmax, carg = tl.max(dist, axis=0, return_indices=True, return_indices_tie_break_left=True)
                # strictly greater: on a tie the earlier chunk (lower index) keeps the pick
                better = cmax > best_val
                best_idx = tl.where(better, (c * BLOCK + carg).to(tl.int32), best_idx)
                best_val = tl.where(better, cmax, best_val)
            # make this step's scratch writes visible to every thread of the program
            tl.debug_barrier()
            sel = best_idx.to(tl.int32)


def fps_triton(xyz: Tensor, n_steps: int, valid: Tensor) -> Tensor:
    """``clar_rl.ops._fps.fps_torch`` with the Triton kernels (xyz (B, M, 3) float32/float64, invalid
    points zeroed, on CUDA or under TRITON_INTERPRET=1)."""
    if not AVAILABLE:
        raise ImportError("FPS backend 'triton' needs the `triton` package (installed with CUDA torch)")
    B, M, _ = xyz.shape
    if M >= 2**31:
        raise ValueError("Triton FPS supports fewer than 2**31 points per cloud")
    x, y, z = (c.contiguous() for c in xyz.unbind(-1))
    valid_u8 = valid.to(torch.uint8).contiguous()
    start = valid_u8.argmax(1).to(torch.int64)  # first valid point
    out = torch.empty(B, n_steps, device=xyz.device, dtype=torch.long)
    block = triton.next_power_of_2(M)
    if block <= MAX_REGISTER_BLOCK:
        _fps_register_kernel[(B,)](
            x, y, z, valid_u8, start, out, M, n_steps, _loop_bound(n_steps), BLOCK=block, **_launch_options(block)
        )
    else:
        dist = torch.full((B, M), float("inf"), device=xyz.device, dtype=xyz.dtype)
        dist.masked_fill_(~valid, float("-inf"))
        chunks = triton.cdiv(M, STREAM_BLOCK)
        _fps_stream_kernel[(B,)](
            x, y, z, valid_u8, start, out, dist, M, n_steps, _loop_bound(n_steps), _loop_bound(chunks),
            BLOCK=STREAM_BLOCK, **_launch_options(STREAM_BLOCK),
        )
    return out


def _loop_bound(n: int):
    """A runtime loop bound: a numpy scalar under the interpreter, which wraps python ints into
    1-element arrays that ``range`` cannot take under numpy >= 2.4."""
    if interpreting():
        import numpy as np

        return np.int64(n)
    return n


def _launch_options(block: int) -> dict:
    """num_warps by block size; FMA contraction off so distances round as torch's do."""
    if interpreting():
        return {}
    num_warps = 4 if block <= 1024 else 8 if block <= 4096 else 16
    return {"num_warps": num_warps, "enable_fp_fusion": False}
