"""CLAR losses and their building blocks, checked against numbers computed by hand."""

import math

import pytest
import torch
from tensordict import TensorDict

from clar_rl.models import (
    CLAREncoderConfig,
    CLARPretrainConfig,
    CLARPretrainer,
    DeformableSampler,
    LogitScale,
    info_nce,
    num_masked,
    patch_view_validity,
    random_mask,
)
from clar_rl.ops import camera_extrinsics, chamfer_l2, fovy_intrinsics, project_points

TINY = CLAREncoderConfig.preset("tiny")




# -- InfoNCE -------------------------------------------------------------------------------------


def _hand_info_nce(u, v, t, exclude):
    """Paper: S(U,V)_i = t u_i.v_i - log sum_{j != i} exp(t u_i.v_j); loss = -1/2 mean_i [S(U,V)_i + S(V,U)_i]."""
    M = len(u)
    dot = lambda a, b: sum(x * y for x, y in zip(a, b))
    s = [[t * dot(u[i], v[j]) for j in range(M)] for i in range(M)]
    total = 0.0
    for i in range(M):
        js = [j for j in range(M) if (j != i or not exclude)]
        s_uv = s[i][i] - math.log(sum(math.exp(s[i][j]) for j in js))
        s_vu = s[i][i] - math.log(sum(math.exp(s[j][i]) for j in js))
        total += -0.5 * (s_uv + s_vu)
    return total / M


def test_info_nce_2x2_by_hand():
    u = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
    v = torch.tensor([[0.6, 0.8], [0.0, 1.0]])
    t = 2.0
    # s = t * u v^T = [[1.2, 0.0], [1.6, 2.0]]
    # paper: S(U,V) = [1.2 - 0.0, 2.0 - 1.6] = [1.2, 0.4]; S(V,U) = [1.2 - 1.6, 2.0 - 0.0] = [-0.4, 2.0]
    paper = -0.5 * ((1.2 + -0.4) + (0.4 + 2.0)) / 2
    assert paper == pytest.approx(-0.8)
    assert info_nce(u, v, t).item() == pytest.approx(paper, abs=1e-6)
    assert info_nce(u, v, t, reduction="sum").item() == pytest.approx(2 * paper, abs=1e-6)
    # CLIP: the positive is in the denominator too.
    lse = lambda *x: math.log(sum(math.exp(a) for a in x))
    s_uv = [1.2 - lse(1.2, 0.0), 2.0 - lse(1.6, 2.0)]
    s_vu = [1.2 - lse(1.2, 1.6), 2.0 - lse(0.0, 2.0)]
    clip = -0.5 * (s_uv[0] + s_vu[0] + s_uv[1] + s_vu[1]) / 2
    got = info_nce(u, v, t, exclude_positive_from_denominator=False).item()
    assert got == pytest.approx(clip, abs=1e-6)
    # equals the usual symmetric cross-entropy
    logits = t * u @ v.T
    ce = 0.5 * (torch.nn.functional.cross_entropy(logits, torch.arange(2)) + torch.nn.functional.cross_entropy(logits.T, torch.arange(2)))
    assert got == pytest.approx(ce.item(), abs=1e-6)


def test_info_nce_3x3_by_hand_normalises():
    raw_u = [[1.0, 2.0, 0.5], [0.0, -1.0, 1.0], [2.0, 0.0, 0.0]]
    raw_v = [[0.5, 1.0, 1.0], [1.0, -1.0, 0.0], [1.0, 1.0, -1.0]]
    norm = lambda r: [x / math.sqrt(sum(y * y for y in r)) for x in r]
    u, v = [norm(r) for r in raw_u], [norm(r) for r in raw_v]
    t = 1 / 0.07
    for exclude in (True, False):
        want = _hand_info_nce(u, v, t, exclude)
        got = info_nce(torch.tensor(raw_u), torch.tensor(raw_v), t, exclude_positive_from_denominator=exclude)
        assert got.item() == pytest.approx(want, rel=1e-5, abs=1e-5)


def test_info_nce_rejects_single_pair_in_paper_form():
    x = torch.randn(1, 4)
    with pytest.raises(ValueError, match="at least 2"):
        info_nce(x, x, 10.0)
    assert torch.isfinite(info_nce(x, x, 10.0, exclude_positive_from_denominator=False))
    with pytest.raises(ValueError, match="same shape"):
        info_nce(torch.randn(3, 4), torch.randn(2, 4), 1.0)


def test_info_nce_valid_mask_equals_subset_and_handles_too_few():
    torch.manual_seed(0)
    u = torch.randn(9, 5, requires_grad=True)
    v = torch.randn(9, 5)
    valid = torch.tensor([1, 0, 1, 1, 0, 0, 1, 1, 0], dtype=torch.bool)
    for exclude in (True, False):
        for red in ("mean", "sum"):
            got = info_nce(u, v, 14.0, exclude, valid=valid, reduction=red)
            torch.testing.assert_close(got, info_nce(u[valid], v[valid], 14.0, exclude, reduction=red))
    one = torch.zeros(9, dtype=torch.bool)
    one[3] = True
    for mask in (one, torch.zeros(9, dtype=torch.bool)):
        loss = info_nce(u, v, 14.0, valid=mask)
        assert loss.item() == 0.0
        loss.backward()
        assert torch.isfinite(u.grad).all() and (u.grad == 0).all()
        u.grad = None


def test_grouped_info_nce_contrasts_each_group_alone():
    """u, v (B, M, D): each group's pairs only against each other; the mean over every usable pair
    equals the per-group losses (boolean subsets, summed) over the pair count; a group with one
    valid pair adds nothing."""
    torch.manual_seed(1)
    B, M, D = 4, 6, 5
    u, v = torch.randn(B, M, D, requires_grad=True), torch.randn(B, M, D)
    valid = torch.rand(B, M) > 0.3
    valid[2] = False
    valid[2, 4] = True  # one valid pair: no negative, no contribution
    for exclude in (True, False):
        got_sum = info_nce(u, v, 9.0, exclude, valid=valid, reduction="sum")
        got_mean = info_nce(u, v, 9.0, exclude, valid=valid)
        need = 2 if exclude else 1
        groups = [b for b in range(B) if int(valid[b].sum()) >= need]
        ref_sum = sum(info_nce(u[b][valid[b]], v[b][valid[b]], 9.0, exclude, reduction="sum") for b in groups)
        torch.testing.assert_close(got_sum, ref_sum)
        torch.testing.assert_close(got_mean, ref_sum / sum(int(valid[b].sum()) for b in groups))
    # without a mask: the mean of the per-group means (equal group sizes)
    ref = torch.stack([info_nce(u[b], v[b], 9.0) for b in range(B)]).mean()
    torch.testing.assert_close(info_nce(u, v, 9.0), ref)
    # grouping changes the negatives: not the loss over all B*M pairs at once
    assert not torch.allclose(info_nce(u, v, 9.0), info_nce(u.reshape(-1, D), v.reshape(-1, D), 9.0))
    with pytest.raises(ValueError, match=r"valid must have shape \(4, 6\)"):
        info_nce(u, v, 9.0, valid=valid.reshape(-1))


def test_logit_scale_init_and_clamp():
    s = LogitScale()
    assert s().item() == pytest.approx(1 / 0.07, rel=1e-6)
    with torch.no_grad():
        s.log_scale.fill_(10.0)
    assert s().item() == pytest.approx(100.0, rel=1e-6)
    s.clamp_()
    assert s.log_scale.item() == pytest.approx(math.log(100), rel=1e-6)
    with torch.no_grad():
        s.log_scale.fill_(-3.0)
    assert s().item() == pytest.approx(1.0)
    s.clamp_()
    assert s.log_scale.item() == 0.0
    pre = CLARPretrainer(CLARPretrainConfig(use_local=False), TINY, image_dim=8, image_map_dim=8)
    with torch.no_grad():
        pre.logit_scales[0].log_scale.fill_(7.0)
    pre.clamp_parameters_()
    assert pre.logit_scale().item() == pytest.approx(100.0, rel=1e-6)


# -- masking -------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "G, ratio, expected",
    [(64, 0.6, 38), (64, 0.75, 48), (64, 0.8, 51), (16, 0.7, 11), (10, 0.7, 7), (10, 0.3, 3), (100, 0.29, 29), (64, 0.0, 0), (64, 1.0, 64)],
)
def test_mask_count_is_floor_of_ratio_times_groups(G, ratio, expected):
    assert num_masked(G, ratio) == expected == math.floor(ratio * G + 1e-6)
    g = torch.Generator().manual_seed(0)
    mask = random_mask(7, G, ratio, generator=g)
    assert mask.shape == (7, G) and mask.dtype == torch.bool
    assert (mask.sum(1) == expected).all()


def test_mask_is_random_per_row_and_seeded():
    a = random_mask(8, 64, 0.6, generator=torch.Generator().manual_seed(1))
    b = random_mask(8, 64, 0.6, generator=torch.Generator().manual_seed(1))
    assert torch.equal(a, b)
    assert len({tuple(r.tolist()) for r in a}) == 8
    with pytest.raises(ValueError):
        random_mask(2, 8, 1.5)


# -- deformable sampling and validity ------------------------------------------------------------


def _linear_map(C, h, w, coef):
    """Feature map whose channel c at pixel centre (u, v) = (j + .5, i + .5) is a_c u + b_c v + d_c."""
    v, u = torch.meshgrid(torch.arange(h) + 0.5, torch.arange(w) + 0.5, indexing="ij")
    a, b, d = coef
    return (a[:, None, None] * u + b[:, None, None] * v + d[:, None, None])[None]


def test_zero_offset_sampler_returns_bilinear_value_at_reference():
    torch.manual_seed(0)
    C, h, w = 8, 12, 16
    coef = (torch.randn(C), torch.randn(C), torch.randn(C))
    fmap = _linear_map(C, h, w, coef)
    sampler = DeformableSampler(query_dim=5, value_dim=C, num_heads=4, num_points=3, offset_init="zero")
    torch.nn.init.normal_(sampler.attention_weights.weight)  # weights must not matter when offsets are 0
    torch.nn.init.normal_(sampler.attention_weights.bias)
    ref = torch.stack([torch.rand(1, 20) * (w - 1) + 0.5, torch.rand(1, 20) * (h - 1) + 0.5], -1)  # interior
    out = sampler.sample(torch.randn(1, 20, 5), ref, fmap)
    want = coef[0] * ref[..., :1] + coef[1] * ref[..., 1:] + coef[2]
    torch.testing.assert_close(out, want, atol=1e-4, rtol=1e-5)
    # the default ring init does move the points off the reference
    ring = DeformableSampler(query_dim=5, value_dim=C, num_heads=4, num_points=3)
    assert ring.sampling_offsets.bias.abs().max() > 0
    assert (ring.sampling_offsets.weight == 0).all()


def _top_camera(B, H, W, height=2.0, fovy=60.0):
    K = fovy_intrinsics(fovy, H, W).expand(B, 3, 3)
    E = camera_extrinsics(torch.tensor([0.0, 0.0, height]), torch.eye(3)).expand(B, 4, 4)  # looks down -z
    return K, E


def test_local_path_samples_teacher_map_at_projected_centre():
    """Full local path: project centres by hand with the pinhole formula, scale to the map, compare."""
    torch.manual_seed(1)
    H = W = 64
    h = w = 16  # uv_scale 1/4
    B, G, C = 2, 6, 8
    cfg = CLARPretrainConfig(offset_init="zero", local_heads=2, local_points=2)
    pre = CLARPretrainer(cfg, TINY, image_dim=8, image_map_dim=C)
    K, E = _top_camera(B, H, W)
    centers = torch.cat([torch.rand(B, G, 2) * 0.8 - 0.4, torch.rand(B, G, 1) * 0.2], -1)
    coef = (torch.randn(C), torch.randn(C), torch.randn(C))
    fmap = _linear_map(C, h, w, coef).expand(B, -1, -1, -1)
    depth = torch.full((B, H, W), 2.0)
    loc = pre.local_features(torch.randn(B, G, TINY.trans_dim), centers, fmap, torch.full((B, 2), 0.25), K, E, depth, (H, W))
    assert loc["valid"].all()
    f = (H / 2) / math.tan(math.radians(30.0))
    d = 2.0 - centers[..., 2]
    u = (f * centers[..., 0] / d + W / 2) / 4
    v = (-f * centers[..., 1] / d + H / 2) / 4
    torch.testing.assert_close(loc["ref_uv"], torch.stack([u, v], -1), atol=1e-4, rtol=1e-5)
    want = coef[0] * u[..., None] + coef[1] * v[..., None] + coef[2]
    torch.testing.assert_close(loc["sampled"], want, atol=1e-3, rtol=1e-4)
    assert loc["point"].shape == loc["image"].shape == (B, G, C)


def test_out_of_image_and_occluded_patches_are_excluded_and_counted():
    H = W = 32
    K, E = _top_camera(1, H, W)
    centers = torch.tensor(
        [[
            [0.0, 0.0, 0.0],  # visible, depth 2.0 on a 2.0 table
            [5.0, 0.0, 0.0],  # outside the image
            [0.0, 0.0, 3.0],  # behind the camera
            [0.3, 0.3, 0.0],  # occluded: something at depth 1.5 in front of it
            [-0.3, 0.3, 0.0],  # no depth at its pixel (miss)
            [-0.3, -0.3, -0.015],  # 1.5 cm behind the surface: inside the 2 cm tolerance
            [0.3, -0.3, -0.05],  # 5 cm behind the surface: occluded
        ]]
    )
    depth = torch.full((1, H, W), 2.0)
    uv = project_points(centers, K, E)[0][0]
    i3, j3 = int(uv[3, 1]), int(uv[3, 0])
    i4, j4 = int(uv[4, 1]), int(uv[4, 0])
    depth[0, i3, j3] = 1.5
    depth[0, i4, j4] = 0.0
    vis = patch_view_validity(centers, K, E, depth, image_size=(H, W), occlusion_tolerance=0.02)
    assert vis["valid"][0].tolist() == [True, False, False, False, True, True, False]
    assert vis["out_of_image"][0].tolist() == [False, True, True, False, False, False, False]
    assert vis["occluded"][0].tolist() == [False, False, False, True, False, False, True]
    assert vis["miss"][0].tolist() == [False, False, False, False, True, False, False]
    strict = patch_view_validity(centers, K, E, depth, image_size=(H, W), miss_is_visible=False)
    assert strict["valid"][0].tolist() == [True, False, False, False, False, True, False]
    # the pre-trainer drops them from the local InfoNCE
    pre = CLARPretrainer(CLARPretrainConfig(local_heads=2, local_points=2), TINY, image_dim=8, image_map_dim=8)
    loc = pre.local_features(torch.randn(1, 7, TINY.trans_dim), centers, torch.randn(1, 8, 8, 8), torch.full((1, 2), 0.25), K, E, depth, (H, W))
    assert loc["point"].shape == loc["image"].shape == (1, 7, 8)
    assert torch.isfinite(loc["image"]).all()
    v = loc["valid"].reshape(-1)
    assert int(v.sum()) == 3
    P, I = loc["point"].reshape(7, 8), loc["image"].reshape(7, 8)
    torch.testing.assert_close(info_nce(P, I, 10.0, valid=v), info_nce(P[v], I[v], 10.0))


def test_forward_counts_local_patches():
    torch.manual_seed(0)
    B, N, H, W = 3, 128, 32, 32
    K, E = _top_camera(B, H, W)
    pts = torch.cat([torch.rand(B, N, 2) * 3.0 - 1.5, torch.rand(B, N, 1) * 0.1], -1)  # some outside the view
    batch = TensorDict(
        {
            "point_cloud": pts,
            "views": {
                "intrinsics": K[:, None],
                "extrinsics": E[:, None],
                "depth": torch.full((B, 1, H, W), 2.0),
                "image_feature": torch.randn(B, 1, 8),
                "image_feature_map": torch.randn(B, 1, 8, 8, 8),
                "image_uv_scale": torch.full((B, 1, 2), 0.25),
            },
        },
        batch_size=[B],
    )
    pre = CLARPretrainer(CLARPretrainConfig(local_heads=2, local_points=2), TINY, image_dim=8, image_map_dim=8)
    out = pre(batch)
    total = B * TINY.num_groups
    n_valid, n_out = out["local_num_valid"].item(), out["local_num_out_of_image"].item()
    assert 0 < n_valid < total and n_out > 0
    assert n_valid + n_out + out["local_num_occluded"].item() == total
    assert out["local_valid_fraction"].item() == pytest.approx(n_valid / total)
    # the same patches with each sample's own patches as the only negatives: a loss of its own
    torch.manual_seed(0)
    per_sample = CLARPretrainer(CLARPretrainConfig(local_heads=2, local_points=2, local_negatives="sample"), TINY,
                                image_dim=8, image_map_dim=8)
    per_sample.load_state_dict(pre.state_dict())
    torch.manual_seed(0)
    loss_batch = pre(batch)["loss_local"]
    torch.manual_seed(0)
    got = per_sample(batch)
    assert torch.isfinite(got["loss_local"]) and got["local_num_valid"].item() == n_valid
    assert not torch.allclose(got["loss_local"], loss_batch)
    with pytest.raises(ValueError, match=r"local_negatives must be one of \['batch', 'sample'\], got 'all'"):
        CLARPretrainConfig(local_negatives="all")


# -- MAE -----------------------------------------------------------------------------------------


def test_mae_loss_is_ops_chamfer_of_masked_patches():
    torch.manual_seed(0)
    cfg = CLARPretrainConfig(use_global=False, use_local=False, mask_ratio=0.6)
    pre = CLARPretrainer(cfg, TINY)
    pts = torch.rand(2, 128, 3)
    out = pre(TensorDict({"point_cloud": pts}, [2]), generator=torch.Generator().manual_seed(5))
    enc = pre.encoder
    centers, patches, net_centers = enc.group(pts)
    mask = random_mask(2, TINY.num_groups, 0.6, generator=torch.Generator().manual_seed(5))
    res = pre.mae_loss(enc.encode(enc.embed(patches), net_centers, mask), patches, net_centers, mask)
    M = num_masked(TINY.num_groups, 0.6)
    assert res["pred"].shape == res["target"].shape == (2 * M, TINY.group_size, 3)
    torch.testing.assert_close(res["target"], patches[mask])
    torch.testing.assert_close(res["loss"], chamfer_l2(res["pred"], res["target"]).mean())
    torch.testing.assert_close(out["loss_mae"], res["loss"])
    torch.testing.assert_close(out["loss"], 1.5 * res["loss"])


def test_geometry_and_losses_stay_float32_under_bf16_autocast():
    torch.manual_seed(0)
    H = W = 64
    K, E = _top_camera(2, H, W)
    centers = torch.cat([torch.rand(2, 6, 2) * 0.8 - 0.4, torch.rand(2, 6, 1) * 0.2], -1)
    ref = patch_view_validity(centers, K, E, None, image_size=(H, W))["uv"]
    u, v = torch.randn(5, 8), torch.randn(5, 8)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        vis = patch_view_validity(centers, K, E, None, image_size=(H, W))
        loss = info_nce(u, v, 50.0)
    assert vis["uv"].dtype == torch.float32 and loss.dtype == torch.float32
    torch.testing.assert_close(vis["uv"], ref)
    torch.testing.assert_close(loss, info_nce(u, v, 50.0))
