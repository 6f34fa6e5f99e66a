"""knn_indices, chamfer_l2 and group_patches against brute-force double loops."""

import numpy as np
import pytest
import torch

from clar_rl.ops import chamfer_l2, farthest_point_sample, group_patches, knn_indices

F64 = torch.float64


def brute_knn(query: np.ndarray, points: np.ndarray, k: int, valid=None) -> list:
    """(G, 3), (M, 3) -> list of G lists of k indices, nearest first, by explicit loops."""
    out = []
    for q in query:
        dists = []
        for j, p in enumerate(points):
            if valid is not None and not valid[j]:
                continue
            dists.append((float(((q - p) ** 2).sum()), j))
        dists.sort()
        out.append([j for _, j in dists[:k]])
    return out


def brute_chamfer(a: np.ndarray, b: np.ndarray) -> float:
    """Double loop: mean_a min_b |a-b|^2 + mean_b min_a |a-b|^2."""

    def one_way(x, y):
        total = 0.0
        for p in x:
            total += min(float(((p - q) ** 2).sum()) for q in y)
        return total / len(x)

    return one_way(a, b) + one_way(b, a)


@pytest.mark.parametrize("B,G,M,k", [(1, 5, 30, 1), (2, 8, 100, 7), (3, 4, 64, 64)])
def test_knn_matches_brute_force(B, G, M, k):
    gen = torch.Generator().manual_seed(B + G + M + k)
    q = torch.rand(B, G, 3, generator=gen, dtype=F64)
    p = torch.rand(B, M, 3, generator=gen, dtype=F64)
    idx = knn_indices(q, p, k)
    assert idx.shape == (B, G, k) and idx.dtype == torch.long
    for b in range(B):
        assert idx[b].tolist() == brute_knn(q[b].numpy(), p[b].numpy(), k)


def test_knn_with_mask_never_picks_invalid():
    gen = torch.Generator().manual_seed(1)
    q = torch.rand(3, 6, 3, generator=gen, dtype=F64)
    p = torch.rand(3, 80, 3, generator=gen, dtype=F64)
    valid = torch.rand(3, 80, generator=gen) > 0.5
    p[0, 5] = float("nan")
    valid[0, 5] = True  # non-finite: unusable even when flagged valid
    idx = knn_indices(q, p, 10, valid=valid)
    for b in range(3):
        v = valid[b].clone()
        v[5] = v[5] and b != 0
        assert idx[b].tolist() == brute_knn(q[b].numpy(), p[b].numpy(), 10, v.tolist())
    with pytest.raises(ValueError, match="valid"):
        knn_indices(q, p, 79, valid=valid)
    with pytest.raises(ValueError):
        knn_indices(q, p, 81)


def test_knn_chunked_equals_unchunked(monkeypatch):
    from clar_rl.ops import _knn as knn

    gen = torch.Generator().manual_seed(2)
    q = torch.rand(2, 37, 3, generator=gen)
    p = torch.rand(2, 500, 3, generator=gen)
    full = knn_indices(q, p, 9)
    monkeypatch.setattr(knn, "_MAX_CHUNK_ELEMENTS", 2 * 500 * 3 * 4)  # 4 queries per chunk
    assert torch.equal(knn_indices(q, p, 9), full)


@pytest.mark.parametrize("N,M", [(1, 1), (7, 13), (32, 32)])
def test_chamfer_matches_brute_force(N, M):
    gen = torch.Generator().manual_seed(N * 100 + M)
    a = torch.rand(3, N, 3, generator=gen, dtype=F64)
    b = torch.rand(3, M, 3, generator=gen, dtype=F64)
    cd = chamfer_l2(a, b)
    assert cd.shape == (3,)
    for i in range(3):
        assert cd[i].item() == pytest.approx(brute_chamfer(a[i].numpy(), b[i].numpy()), rel=1e-12, abs=1e-15)


def test_chamfer_closed_forms_and_gradient():
    gen = torch.Generator().manual_seed(3)
    a = torch.rand(2, 20, 3, generator=gen, dtype=F64)
    assert torch.allclose(chamfer_l2(a, a[:, torch.randperm(20, generator=gen)]), torch.zeros(2, dtype=F64))
    t = torch.tensor([0.3, -0.4, 1.2], dtype=F64)
    one = torch.zeros(1, 1, 3, dtype=F64)
    assert chamfer_l2(one, one + t).item() == pytest.approx(2 * float((t**2).sum()), rel=1e-12)
    x = torch.rand(1, 6, 3, generator=gen, dtype=F64, requires_grad=True)
    y = torch.rand(1, 9, 3, generator=gen, dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x, y: chamfer_l2(x, y), (x, y))


def test_group_patches_consistent_with_fps_and_knn():
    gen = torch.Generator().manual_seed(4)
    pts = torch.rand(2, 3, 256, 3, generator=gen, dtype=F64)  # leading dims (2, 3)
    centers, patches, idx = group_patches(pts, 16, 8)
    assert centers.shape == (2, 3, 16, 3) and patches.shape == (2, 3, 16, 8, 3) and idx.shape == (2, 3, 16, 8)
    flat = pts.reshape(6, 256, 3)
    cidx = farthest_point_sample(flat, 16)
    torch.testing.assert_close(centers.reshape(6, 16, 3), flat[torch.arange(6)[:, None], cidx])
    # each patch is the centre's own KNN, the centre itself first, made centre-relative
    assert torch.equal(idx.reshape(6, 16, 8)[..., 0], cidx)
    for b in range(6):
        assert idx.reshape(6, 16, 8)[b].tolist() == brute_knn(
            centers.reshape(6, 16, 3)[b].numpy(), flat[b].numpy(), 8
        )
    absolute = flat[torch.arange(6)[:, None, None], idx.reshape(6, 16, 8)]
    torch.testing.assert_close(patches.reshape(6, 16, 8, 3) + centers.reshape(6, 16, 1, 3), absolute)
    torch.testing.assert_close(patches[..., 0, :], torch.zeros(2, 3, 16, 3, dtype=F64))


def test_group_patches_mask_and_extra_channels():
    gen = torch.Generator().manual_seed(5)
    pts = torch.rand(2, 200, 6, generator=gen)
    valid = torch.rand(2, 200, generator=gen) > 0.5
    centers, patches, idx = group_patches(pts, 10, 12, valid=valid)
    assert patches.shape == (2, 10, 12, 6)
    assert valid.gather(1, idx.reshape(2, -1)).all()
    colours = pts[torch.arange(2)[:, None, None], idx][..., 3:]
    torch.testing.assert_close(patches[..., 3:], colours)  # non-xyz channels are not shifted
