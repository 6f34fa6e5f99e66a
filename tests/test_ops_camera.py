"""clar_rl.ops._camera against closed forms and round trips (float64 where exactness matters)."""

import math

import pytest
import torch

from clar_rl.ops import (
    camera_extrinsics,
    depth_to_points,
    fovy_intrinsics,
    project_points,
    world_to_camera,
)

F64 = torch.float64


def random_rotation(gen: torch.Generator, *batch: int) -> torch.Tensor:
    """Uniform-ish random proper rotations (..., 3, 3) float64 via QR."""
    q, r = torch.linalg.qr(torch.randn(*batch, 3, 3, generator=gen, dtype=F64))
    q = q * torch.sign(torch.diagonal(r, dim1=-2, dim2=-1)).unsqueeze(-2)
    det = torch.linalg.det(q)
    q[..., :, 0] *= det.sign().unsqueeze(-1)  # make det +1
    return q


def random_camera(gen, *batch, H=6, W=8):
    K = fovy_intrinsics(torch.rand(*batch, generator=gen, dtype=F64) * 60 + 30, H, W, dtype=F64)
    E = camera_extrinsics(torch.randn(*batch, 3, generator=gen, dtype=F64), random_rotation(gen, *batch))
    return K, E


def test_fovy_intrinsics_known_values():
    K = fovy_intrinsics(90.0, 100, 200)
    expected = torch.tensor([[50.0, 0, 100], [0, 50, 50], [0, 0, 1]])
    torch.testing.assert_close(K, expected)
    assert K.dtype == torch.float32

    fovy = torch.tensor([[60.0], [90.0]], dtype=F64)
    K = fovy_intrinsics(fovy, 128, 128, dtype=F64)
    assert K.shape == (2, 1, 3, 3) and K.dtype == F64
    assert K[0, 0, 0, 0].item() == pytest.approx(64 / math.tan(math.radians(30)), rel=1e-12)
    assert K[1, 0, 1, 1].item() == pytest.approx(64.0, rel=1e-12)


def test_extrinsics_from_known_rotation():
    # 90 degrees about world z: camera +x -> world +y, camera +y -> world -x.
    R = torch.tensor([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]], dtype=F64)
    pos = torch.tensor([1.0, 2, 3], dtype=F64)
    T = camera_extrinsics(pos, R)
    assert T.shape == (4, 4)
    torch.testing.assert_close(T[:3, :3], R)
    torch.testing.assert_close(T[:3, 3], pos)
    torch.testing.assert_close(T[3], torch.tensor([0.0, 0, 0, 1], dtype=F64))
    cam_x = torch.tensor([1.0, 0, 0, 1], dtype=F64)
    torch.testing.assert_close(T @ cam_x, torch.tensor([1.0, 3, 3, 1], dtype=F64))
    # MuJoCo's flat row-major xmat gives the same transform
    torch.testing.assert_close(camera_extrinsics(pos, R.reshape(9)), T)
    # batch of cameras, flat xmat
    Tb = camera_extrinsics(pos.expand(5, 3), R.reshape(9).expand(5, 9))
    assert Tb.shape == (5, 4, 4)
    torch.testing.assert_close(Tb[3], T)


def test_identity_camera_plane_closed_form():
    """Camera at p0 with identity xmat looks along world -z: constant depth d -> z = p0z - d."""
    H, W, d = 4, 6, 2.0
    K = fovy_intrinsics(90.0, H, W, dtype=F64)  # f = H/2 = 2
    p0 = torch.tensor([0.5, -1.0, 3.0], dtype=F64)
    E = camera_extrinsics(p0, torch.eye(3, dtype=F64))
    pts, valid = depth_to_points(torch.full((1, H, W), d, dtype=F64), K[None], E[None])
    assert pts.shape == (1, H * W, 3) and valid.all()
    f, cx, cy = 2.0, W / 2, H / 2
    for i in range(H):
        for j in range(W):
            x = (j + 0.5 - cx) * d / f
            y = -(i + 0.5 - cy) * d / f
            expected = torch.tensor([p0[0] + x, p0[1] + y, p0[2] - d], dtype=F64)
            torch.testing.assert_close(pts[0, i * W + j], expected, rtol=0, atol=1e-12)
    # pixel (0, 0) is top-left: left (x < 0) and up (y > 0) of the optical axis
    assert pts[0, 0, 0] < p0[0] and pts[0, 0, 1] > p0[1]


def test_constant_depth_lies_on_plane_for_rotated_camera():
    gen = torch.Generator().manual_seed(0)
    K, E = random_camera(gen, 3)
    d = torch.tensor([0.7, 1.5, 4.0], dtype=F64)
    depth = d[:, None, None].expand(3, 6, 8)
    pts, valid = depth_to_points(depth, K, E)
    forward = -E[:, :3, 2]  # camera -z axis in world
    dist_along_axis = ((pts - E[:, None, :3, 3]) * forward[:, None]).sum(-1)
    torch.testing.assert_close(dist_along_axis, d[:, None].expand(3, 48), rtol=0, atol=1e-12)


def test_depth_to_points_project_round_trip():
    gen = torch.Generator().manual_seed(1)
    H, W = 5, 7
    K, E = random_camera(gen, 2, 3, H=H, W=W)
    depth = torch.rand(2, 3, H, W, generator=gen, dtype=F64) * 3 + 0.1
    pts, valid = depth_to_points(depth, K, E)
    assert pts.shape == (2, 3, H * W, 3) and valid.all()
    uv, z = project_points(pts, K, E)
    v, u = torch.meshgrid(torch.arange(H, dtype=F64) + 0.5, torch.arange(W, dtype=F64) + 0.5, indexing="ij")
    expected_uv = torch.stack((u.reshape(-1), v.reshape(-1)), -1).expand(2, 3, H * W, 2)
    torch.testing.assert_close(uv, expected_uv, rtol=0, atol=1e-9)
    torch.testing.assert_close(z, depth.reshape(2, 3, H * W), rtol=0, atol=1e-12)


def test_world_to_camera_inverts_extrinsics():
    gen = torch.Generator().manual_seed(2)
    _, E = random_camera(gen, 4)
    p = torch.randn(4, 10, 3, generator=gen, dtype=F64)
    cam = world_to_camera(p, E)
    homog = torch.cat((cam, torch.ones(4, 10, 1, dtype=F64)), -1)
    back = (E @ homog.transpose(-1, -2)).transpose(-1, -2)[..., :3]
    torch.testing.assert_close(back, p, rtol=0, atol=1e-12)
    p_h = torch.cat((p, torch.ones(4, 10, 1, dtype=F64)), -1)
    via_inverse = (torch.linalg.inv(E) @ p_h.transpose(-1, -2)).transpose(-1, -2)[..., :3]
    torch.testing.assert_close(cam, via_inverse, rtol=0, atol=1e-12)


def test_invalid_depths_become_zero_points():
    gen = torch.Generator().manual_seed(3)
    K, E = random_camera(gen, 1, H=2, W=4)
    depth = torch.tensor([[[0.0, float("nan"), float("inf"), -1.0], [1.0, 2.0, 5.0, float("-inf")]]], dtype=F64)
    depth.requires_grad_(True)
    pts, valid = depth_to_points(depth, K, E, max_depth=3.0)
    assert valid.tolist() == [[False, False, False, False, True, True, False, False]]
    assert torch.isfinite(pts).all()
    assert (pts[~valid] == 0).all()
    assert (pts[valid].abs().sum(-1) > 0).all()
    pts.sum().backward()
    assert torch.isfinite(depth.grad).all()


def test_batch_broadcast_matches_per_camera_loop():
    gen = torch.Generator().manual_seed(4)
    K = fovy_intrinsics(45.0, 3, 4, dtype=F64)  # shared intrinsics broadcast over the batch
    _, E = random_camera(gen, 2, 3, H=3, W=4)
    depth = torch.rand(2, 3, 3, 4, generator=gen, dtype=F64) + 0.5
    pts, valid = depth_to_points(depth, K, E)
    assert pts.shape == (2, 3, 12, 3) and valid.shape == (2, 3, 12)
    for a in range(2):
        for b in range(3):
            p1, _ = depth_to_points(depth[a, b][None], K[None], E[a, b][None])
            torch.testing.assert_close(pts[a, b], p1[0])


def test_dtype_kept_and_float32_default():
    gen = torch.Generator().manual_seed(5)
    K, E = random_camera(gen, 1, H=3, W=3)
    pts, _ = depth_to_points(torch.ones(1, 3, 3, dtype=F64), K, E)
    assert pts.dtype == F64
    pts32, _ = depth_to_points(torch.ones(1, 3, 3), K.float(), E.float())
    assert pts32.dtype == torch.float32
    torch.testing.assert_close(pts32, pts.float(), rtol=1e-5, atol=1e-5)


def test_project_points_behind_camera_finite():
    E = camera_extrinsics(torch.zeros(3, dtype=F64), torch.eye(3, dtype=F64))
    K = fovy_intrinsics(60.0, 10, 10, dtype=F64)
    p = torch.tensor([[[0.1, 0.2, 1.0], [0.0, 0.0, 0.0], [0.1, 0.0, -2.0]]], dtype=F64)  # behind, at, in front
    uv, depth = project_points(p, K[None], E[None])
    assert torch.isfinite(uv).all()
    torch.testing.assert_close(depth[0], torch.tensor([-1.0, 0.0, 2.0], dtype=F64))
    f = 5 / math.tan(math.radians(30))
    assert uv[0, 2, 0].item() == pytest.approx(5 + f * 0.1 / 2.0, rel=1e-12)
    assert uv[0, 2, 1].item() == pytest.approx(5.0, rel=1e-12)
