"""clar_rl.ops._fps against a brute-force pure-python FPS, plus the contract's edge cases."""

import math
import os
import random

import pytest
import torch

from clar_rl.ops import farthest_point_sample, fpsample_available, triton_available
from clar_rl.ops._fps import fps_torch

F64 = torch.float64
needs_fpsample = pytest.mark.skipif(not fpsample_available(), reason="fpsample not installed")


def brute_force_fps(points: list, n: int, valid: list | None = None) -> list:
    """Textbook FPS in pure python: start at the first valid point, then repeatedly the valid,
    unpicked point with the largest distance to the picked set (first index on ties); padded
    cyclically once every valid point is picked."""
    M = len(points)
    valid = valid if valid is not None else [True] * M
    candidates = [i for i in range(M) if valid[i]]
    picked = [candidates[0]]
    mind = {i: math.inf for i in candidates}
    while len(picked) < min(n, len(candidates)):
        last = points[picked[-1]]
        best, best_d = None, -1.0
        for i in candidates:
            p = points[i]
            d = (p[0] - last[0]) ** 2 + (p[1] - last[1]) ** 2 + (p[2] - last[2]) ** 2
            mind[i] = min(mind[i], d)
            if i not in picked and mind[i] > best_d:
                best, best_d = i, mind[i]
        picked.append(best)
    return [picked[k % len(picked)] for k in range(n)]


def covering_radius(points: torch.Tensor, idx: torch.Tensor) -> float:
    """max over points of the distance to the nearest selected point: (M, 3), (N,) -> float."""
    return torch.cdist(points, points[idx]).min(-1).values.max().item()


@pytest.mark.parametrize("B,M,N", [(1, 50, 10), (3, 200, 64), (2, 97, 97)])
def test_matches_brute_force_float64(B, M, N):
    gen = torch.Generator().manual_seed(B * 1000 + M)
    pts = torch.rand(B, M, 3, generator=gen, dtype=F64)
    idx = farthest_point_sample(pts, N, backend="torch")
    assert idx.shape == (B, N) and idx.dtype == torch.long
    for b in range(B):
        assert idx[b].tolist() == brute_force_fps(pts[b].tolist(), N)


def test_matches_brute_force_with_mask():
    gen = torch.Generator().manual_seed(7)
    pts = torch.rand(4, 150, 3, generator=gen, dtype=F64)
    valid = torch.rand(4, 150, generator=gen) > 0.4
    valid[2, :] = False
    valid[2, 149] = True  # one valid point, the last one
    valid[3, :10] = False  # start is not index 0
    idx = farthest_point_sample(pts, 40, valid=valid)
    for b in range(4):
        assert idx[b].tolist() == brute_force_fps(pts[b].tolist(), 40, valid[b].tolist())
    assert valid.gather(1, idx).all()
    assert (idx[2] == 149).all()
    assert idx[3, 0].item() == int(valid[3].nonzero()[0])


def test_starts_at_first_valid_point_and_ignores_extra_channels():
    gen = torch.Generator().manual_seed(8)
    pts = torch.rand(2, 300, 6, generator=gen)
    idx = farthest_point_sample(pts, 32)
    assert (idx[:, 0] == 0).all()
    pts2 = pts.clone()
    pts2[..., 3:] = torch.rand(2, 300, 3, generator=gen) * 100  # colours must not change distances
    assert torch.equal(farthest_point_sample(pts2, 32), idx)


def test_fps_covering_radius_beats_random_sampling():
    gen = torch.Generator().manual_seed(9)
    pts = torch.rand(8, 2000, 3, generator=gen, dtype=F64)
    idx = farthest_point_sample(pts, 64)
    for b in range(8):
        r_fps = covering_radius(pts[b], idx[b])
        r_rand = covering_radius(pts[b], torch.randperm(2000, generator=gen)[:64])
        assert r_fps <= r_rand
        # FPS invariant: the covering radius of N picks is at most their smallest pairwise distance
        # (the (N+1)-th pick would be at the covering radius and is no farther than earlier picks).
        centres = pts[b, idx[b]]
        dmin = torch.cdist(centres, centres).add(torch.eye(64, dtype=F64) * 1e9).min().item()
        assert r_fps <= dmin + 1e-12


def test_padding_repeats_distinct_picks_cyclically():
    gen = torch.Generator().manual_seed(10)
    pts = torch.rand(3, 40, 3, generator=gen)
    valid = torch.zeros(3, 40, dtype=torch.bool)
    valid[0, [3, 7, 11, 20, 39]] = True  # 5 valid
    valid[1, :] = True  # 40 valid > 12
    valid[2, 5] = True  # 1 valid
    idx = farthest_point_sample(pts, 12, valid=valid)
    row = idx[0].tolist()
    assert sorted(row[:5]) == [3, 7, 11, 20, 39]
    assert row == [row[k % 5] for k in range(12)]
    assert len(set(idx[1].tolist())) == 12
    assert idx[2].tolist() == [5] * 12


def test_invalid_and_nonfinite_points_never_picked():
    gen = torch.Generator().manual_seed(11)
    pts = torch.rand(4, 500, 3, generator=gen)
    # invalid points far away would be picked first if the mask were ignored
    valid = torch.rand(4, 500, generator=gen) > 0.5
    pts[~valid] += 100.0
    pts[:, 0] = float("nan")  # non-finite without a mask flag: treated as invalid
    pts[:, 1, 2] = float("inf")
    idx = farthest_point_sample(pts, 128, valid=valid | (torch.arange(500) < 2))
    assert valid.gather(1, idx).all()
    assert len(set(idx[0].tolist())) == 128


def test_duplicates_still_give_distinct_picks():
    base = torch.rand(3, 3, generator=torch.Generator().manual_seed(12))
    pts = base.repeat(10, 1)[None]  # 30 points, 3 distinct positions
    idx = farthest_point_sample(pts, 30)
    assert sorted(idx[0].tolist()) == list(range(30))


def test_empty_rows_raise_naming_rows():
    pts = torch.rand(2, 3, 20, 3)
    valid = torch.ones(2, 3, 20, dtype=torch.bool)
    valid[0, 1] = False
    valid[1, 2] = False
    with pytest.raises(ValueError, match=r"\(0, 1\), \(1, 2\)"):
        farthest_point_sample(pts, 8, valid=valid)
    pts = torch.full((4, 10, 3), float("nan"))
    pts[0] = 0.0
    pts[2] = 0.0
    with pytest.raises(ValueError, match=r"\[1, 3\]"):
        farthest_point_sample(pts, 4)


def test_leading_dims_and_bad_arguments():
    gen = torch.Generator().manual_seed(13)
    pts = torch.rand(2, 3, 100, 3, generator=gen)
    idx = farthest_point_sample(pts, 16)
    assert idx.shape == (2, 3, 16)
    assert torch.equal(idx.reshape(6, 16), farthest_point_sample(pts.reshape(6, 100, 3), 16))
    with pytest.raises(ValueError, match="backend"):
        farthest_point_sample(pts, 16, backend="nope")
    with pytest.raises(ValueError):
        farthest_point_sample(pts, 0)
    with pytest.raises(ValueError):
        farthest_point_sample(pts[..., :2], 4)
    if os.environ.get("TRITON_INTERPRET", "0") != "1":  # the interpreter runs it on CPU
        with pytest.raises(ValueError, match="CUDA"):
            farthest_point_sample(pts, 4, backend="triton")


def test_torch_backend_has_no_python_loop_over_rows():
    """Rows are independent: the batched result equals the row-by-row result."""
    gen = torch.Generator().manual_seed(14)
    pts = torch.rand(5, 300, 3, generator=gen)
    valid = torch.rand(5, 300, generator=gen) > 0.2
    batched = fps_torch(pts, 50, valid)
    for b in range(5):
        assert torch.equal(batched[b], fps_torch(pts[b : b + 1], 50, valid[b : b + 1])[0])


@needs_fpsample
def test_fpsample_backend_equals_torch_float32():
    gen = torch.Generator().manual_seed(15)
    pts = torch.rand(6, 3000, 3, generator=gen)
    valid = torch.rand(6, 3000, generator=gen) > 0.3
    valid[1, :100] = False
    ref = farthest_point_sample(pts, 256, valid=valid, backend="torch")
    assert torch.equal(farthest_point_sample(pts, 256, valid=valid, backend="fpsample"), ref)


@needs_fpsample
def test_fpsample_backend_equals_torch_on_ties_and_duplicates():
    """Integer grid points: many exact distance ties and duplicates; fewer distinct positions
    than samples in some rows."""
    gen = torch.Generator().manual_seed(16)
    pts = torch.randint(0, 5, (8, 400, 3), generator=gen).float()
    valid = torch.rand(8, 400, generator=gen) > 0.5
    valid[3] = False
    valid[3, [5, 9]] = True
    ref = farthest_point_sample(pts, 150, valid=valid, backend="torch")
    for b in range(8):
        assert ref[b].tolist() == brute_force_fps(pts[b].tolist(), 150, valid[b].tolist())
    assert torch.equal(farthest_point_sample(pts, 150, valid=valid, backend="fpsample"), ref)


def test_auto_equals_torch():
    gen = torch.Generator().manual_seed(17)
    pts = torch.rand(3, 1000, 3, generator=gen)
    assert torch.equal(farthest_point_sample(pts, 64), farthest_point_sample(pts, 64, backend="torch"))
    assert torch.equal(farthest_point_sample(pts[:1], 64), farthest_point_sample(pts[:1], 64, backend="torch"))


INTERPRET = os.environ.get("TRITON_INTERPRET", "0") == "1"
TRITON_DEVICE = "cuda" if torch.cuda.is_available() else "cpu"
needs_triton = pytest.mark.skipif(
    not (triton_available() and (torch.cuda.is_available() or INTERPRET)),
    reason="needs triton with CUDA (or TRITON_INTERPRET=1 on CPU)",
)


def triton_cases(M: int, n: int, seed: int):
    """Masked random clouds, a 2-valid-point row, an empty-prefix row, and a tie-heavy grid."""
    gen = torch.Generator().manual_seed(seed)
    pts = torch.rand(5, M, 3, generator=gen)
    valid = torch.rand(5, M, generator=gen) > 0.3
    valid[2, : M // 2] = False
    valid[4] = False
    valid[4, [7, M - 1]] = True
    grid = torch.randint(0, 6, (3, M, 3), generator=gen).float()
    return [(pts, valid, n), (pts.double(), valid, n), (grid, None, n)]


def assert_triton_equals_torch(M: int, n: int, seed: int):
    for pts, valid, n in triton_cases(M, n, seed):
        pts = pts.to(TRITON_DEVICE)
        valid = None if valid is None else valid.to(TRITON_DEVICE)
        ref = farthest_point_sample(pts, n, valid=valid, backend="torch")
        assert torch.equal(farthest_point_sample(pts, n, valid=valid, backend="triton"), ref)


@needs_triton
@pytest.mark.parametrize("M", [300, 1000] if INTERPRET else [1000, 4096, 16384])
def test_triton_register_kernel_equals_torch(M):
    assert_triton_equals_torch(M, 64 if INTERPRET else 512, seed=M)


@needs_triton
@pytest.mark.parametrize("M", [1500] if INTERPRET else [16385, 50000])
def test_triton_stream_kernel_equals_torch(M, monkeypatch):
    from clar_rl.ops import fps_triton

    if INTERPRET:  # exercise the chunked kernel on a small cloud
        monkeypatch.setattr(fps_triton, "MAX_REGISTER_BLOCK", 512)
        monkeypatch.setattr(fps_triton, "STREAM_BLOCK", 512)
    assert_triton_equals_torch(M, 64 if INTERPRET else 512, seed=M)


def test_auto_backend_choice():
    from clar_rl.ops import _fps as fps

    pts = torch.rand(8, 100, 3)
    assert fps._auto_backend(pts) == ("fpsample" if fpsample_available() else "warp")
    assert fps._auto_backend(pts.double()) == "torch"  # fpsample computes in float32


def test_random_python_reference_is_itself_sane():
    """The reference must fail on a wrong answer: swapping two picks breaks equality."""
    random.seed(0)
    pts = [[random.random() for _ in range(3)] for _ in range(30)]
    ref = brute_force_fps(pts, 10)
    assert len(set(ref)) == 10 and ref[0] == 0
    idx = farthest_point_sample(torch.tensor(pts, dtype=F64)[None], 10)[0].tolist()
    assert idx == ref and idx[:2][::-1] + idx[2:] != ref


def test_warp_backend_equals_torch_on_random_masked_and_tie_heavy_clouds():
    """The compiled Warp kernel (CPU fallback of "auto" without fpsample) gives the reference's
    indices, including exact ties and duplicates of an integer grid."""
    gen = torch.Generator().manual_seed(21)
    pts = torch.rand(4, 2000, 3, generator=gen)
    valid = torch.rand(4, 2000, generator=gen) > 0.4
    valid[2, :1500] = False
    ref = farthest_point_sample(pts, 300, valid=valid, backend="torch")
    assert torch.equal(farthest_point_sample(pts, 300, valid=valid, backend="warp"), ref)
    grid = torch.randint(0, 5, (3, 300, 3), generator=gen).float()
    ref = farthest_point_sample(grid, 130, backend="torch")
    for b in range(3):
        assert ref[b].tolist() == brute_force_fps(grid[b].tolist(), 130)
    assert torch.equal(farthest_point_sample(grid, 130, backend="warp"), ref)
