"""clar_rl.ops._augment against brute-force references: rigidity, membership, exact hole shapes."""

import math

import pytest
import torch

from clar_rl.ops._augment import CloudAugment, cutout, point_dropout, rigid_jitter


def _cloud(B=3, N=200, C=6, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(B, N, C, generator=g, dtype=torch.float64)


def _rows_are_input_points(out, points):
    """Every output point equals some point of its input row (all channels)."""
    d = (out[:, :, None, :] - points[:, None, :, :]).abs().amax(-1)  # (B, N, N)
    return bool((d.amin(-1) == 0).all())


def test_rigid_jitter_is_a_small_rigid_motion_and_keeps_features():
    pts = _cloud()
    out = rigid_jitter(pts, max_rotation_deg=5.0, max_translation=0.02, generator=torch.Generator().manual_seed(1))
    assert out.shape == pts.shape and out.dtype == pts.dtype
    assert torch.equal(out[..., 3:], pts[..., 3:])
    def dist(x):  # brute-force pairwise distances (cdist's matmul path rounds at 1e-8)
        return (x[:, :, None, :3] - x[:, None, :, :3]).norm(dim=-1)

    assert torch.allclose(dist(out), dist(pts), atol=1e-12)
    # recover each row's rotation by Procrustes (Kabsch) and check its angle and the centroid shift
    a = pts[..., :3] - pts[..., :3].mean(1, keepdim=True)
    b = out[..., :3] - out[..., :3].mean(1, keepdim=True)
    U, _, Vt = torch.linalg.svd(b.transpose(1, 2) @ a)
    R = U @ Vt
    assert torch.allclose(torch.linalg.det(R), torch.ones(3, dtype=torch.float64))
    angle = torch.arccos(((R.diagonal(dim1=1, dim2=2).sum(-1) - 1) / 2).clamp(-1, 1))
    assert bool((angle <= math.radians(5.0) + 1e-9).all()) and bool((angle > 0).any())
    shift = out[..., :3].mean(1) - pts[..., :3].mean(1)
    assert bool((shift.abs() <= 0.02 + 1e-12).all())
    assert torch.equal(rigid_jitter(pts, max_rotation_deg=0.0, max_translation=0.0)[..., 3:], pts[..., 3:])
    assert torch.allclose(rigid_jitter(pts, max_rotation_deg=0.0, max_translation=0.0), pts, atol=1e-12)


def test_augmentations_are_deterministic_given_a_generator():
    pts = _cloud()
    for f in (rigid_jitter, point_dropout, cutout):
        a = f(pts, generator=torch.Generator().manual_seed(7))
        b = f(pts, generator=torch.Generator().manual_seed(7))
        assert torch.equal(a, b)


def test_point_dropout_drops_exactly_the_ratio_and_refills_from_kept_points():
    pts = _cloud(N=50)
    out = point_dropout(pts, 0.2, generator=torch.Generator().manual_seed(3))
    assert out.shape == pts.shape and _rows_are_input_points(out, pts)
    # a point kept in place stays at its index; exactly 10 of 50 indices changed (the points are distinct)
    changed = (out != pts).any(-1)
    assert changed.sum(1).tolist() == [10, 10, 10]
    # refills come from points that were kept: no dropped point survives anywhere in its row
    for b in range(3):
        dropped = pts[b][changed[b]]
        assert not bool(((out[b][:, None] - dropped[None]).abs().amax(-1) == 0).any())
    assert torch.equal(point_dropout(pts, 0.0), pts)


def test_cutout_removes_exactly_a_ball_around_a_cloud_point():
    pts = _cloud(B=4, N=120, C=3)
    r = 0.3
    out = cutout(pts, num_regions=1, radius=r, min_keep=0.1, generator=torch.Generator().manual_seed(5))
    assert _rows_are_input_points(out, pts)
    for b in range(4):
        present = (out[b][:, None] - pts[b][None]).abs().amax(-1).eq(0).any(0)  # (N,) input points still there
        removed = ~present
        assert removed.any()
        # brute force: some input point c has removed == {p : |p - c| < r}
        balls = (pts[b][:, None] - pts[b][None]).norm(dim=-1) < r  # (centre, point)
        assert bool((balls == removed[None]).all(-1).any())


def test_cutout_leaves_a_row_whole_rather_than_erase_it():
    pts = _cloud(B=2, N=40, C=3)
    out = cutout(pts, num_regions=3, radius=10.0, min_keep=0.5)
    assert torch.equal(out, pts)


def test_cloud_augment_refuses_bad_clouds():
    with pytest.raises(ValueError, match=r"\(B, N, C >= 3\)"):
        CloudAugment(dropout=0.1)(torch.zeros(5, 3))
    with pytest.raises(TypeError, match="floating point"):
        CloudAugment(dropout=0.1)(torch.zeros(2, 5, 3, dtype=torch.int64))


def test_cloud_augment_is_the_three_functions_in_order_and_off_by_default():
    pts = _cloud(B=4, N=60, C=3)
    off = CloudAugment()
    assert not off.enabled and off(pts) is pts  # off: the clouds themselves, no draw
    aug = CloudAugment(jitter_rot_deg=4.0, jitter_trans_m=0.01, dropout=0.25, cutout_regions=1, cutout_radius_m=0.2)
    assert aug.enabled
    g = torch.Generator().manual_seed(11)
    ref = rigid_jitter(pts, max_rotation_deg=4.0, max_translation=0.01, generator=g)
    ref = point_dropout(ref, 0.25, generator=g)
    ref = cutout(ref, num_regions=1, radius=0.2, min_keep=0.5, generator=g)
    out = aug(pts, generator=torch.Generator().manual_seed(11))
    assert torch.equal(out, ref) and not torch.equal(out, pts)
    assert torch.equal(aug(pts, generator=torch.Generator().manual_seed(11)), out)  # deterministic under a seed
    assert not torch.equal(aug(pts, generator=torch.Generator().manual_seed(12)), out)
    # one setting alone: only that function (dropout alone moves no point: every output is an input point)
    assert _rows_are_input_points(CloudAugment(dropout=0.5)(pts, torch.Generator().manual_seed(0)), pts)
    assert CloudAugment.from_any(None) == off and CloudAugment.from_any({"dropout": 0.1}) == CloudAugment(dropout=0.1)


@pytest.mark.parametrize("kw, match", [
    (dict(dropout=1.0), r"augment.dropout must be in \[0, 1\)"),
    (dict(jitter_rot_deg=-1.0), "augment.jitter_rot_deg must be a finite number >= 0"),
    (dict(cutout_regions=1.5), "augment.cutout_regions must be an integer >= 0"),
    (dict(cutout_regions=2, cutout_radius_m=0.0), "augment.cutout_radius_m must be > 0 with cutout_regions=2"),
    (dict(cutout_min_keep=0.0), r"augment.cutout_min_keep must be in \(0, 1\]"),
])
def test_cloud_augment_refuses_bad_settings_naming_the_field(kw, match):
    with pytest.raises(ValueError, match=match):
        CloudAugment(**kw)


def test_cloud_augment_from_a_config_names_unknown_fields():
    with pytest.raises(ValueError, match=r"unknown augment config fields \['drop'\]; valid: .*'dropout'"):
        CloudAugment.from_any({"drop": 0.1})
