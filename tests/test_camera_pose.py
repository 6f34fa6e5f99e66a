"""Cameras from a pose (clar_rl.ops.camera.look_at / orbit_camera) against MuJoCo's own camera poses
and closed forms; moved cameras rendered through point_cloud_transforms(camera_poses=...)."""

import math

import mujoco
import numpy as np
import pytest
import torch
from tensordict import TensorDict

from clar_rl.ops import CameraOffset, camera_extrinsics, fovy_intrinsics, look_at, orbit_camera, project_points

F64 = torch.float64
TARGET = torch.tensor([0.0, 0.6, 0.0], dtype=F64)


@pytest.fixture(scope="module")
def mj_cameras():
    """{name: (cam_xpos (3,), cam_xmat (3, 3), fovy)} from MuJoCo's mj_forward of the reach model."""
    from clar_rl.envs import task_model

    m = task_model("reach")
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    return {m.camera(i).name: (torch.from_numpy(d.cam_xpos[i].copy()), torch.from_numpy(d.cam_xmat[i].reshape(3, 3).copy()),
                               float(m.cam_fovy[i])) for i in range(m.ncam)}


def rot_z(deg: float) -> torch.Tensor:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=F64)


def test_look_at_reexported_from_the_pretrain_builder_is_the_same_function():
    from clar_rl.data import look_at as data_look_at
    from clar_rl.data.pretrain import look_at as pretrain_look_at

    assert data_look_at is look_at and pretrain_look_at is look_at


def test_look_at_reproduces_mujocos_corner_camera_which_is_upside_down(mj_cameras):
    xpos, xmat, _ = mj_cameras["corner"]
    # any point on the optical axis (-z) is a target it looks at; corner's x axis is horizontal and
    # its image "up" points down the world (MetaWorld's corner images are upside down): up = -z
    assert abs(float(xmat[2, 0])) < 1e-9 and float(xmat[2, 1]) < 0
    target = xpos - 0.7 * xmat[:, 2]
    assert torch.allclose(look_at(xpos, target, up=(0.0, 0.0, -1.0)), xmat, atol=1e-6)
    # with +z up the same camera is rolled by 180 degrees about its axis
    assert torch.allclose(look_at(xpos, target), xmat @ torch.diag(torch.tensor([-1.0, -1.0, 1.0], dtype=F64)),
                          atol=1e-6)


def test_look_at_target_projects_to_the_image_centre_and_is_a_rotation():
    eye = torch.tensor([[-1.1, -0.4, 0.6], [1.3, -0.2, 1.1], [0.2, 1.9, 0.3]], dtype=F64)
    R = look_at(eye, TARGET)
    assert torch.allclose(torch.linalg.det(R), torch.ones(3, dtype=F64), atol=1e-12)
    assert torch.allclose(R.transpose(-1, -2) @ R, torch.eye(3, dtype=F64).expand(3, 3, 3), atol=1e-12)
    K = fovy_intrinsics(torch.full((3,), 45.0, dtype=F64), 96, 128, dtype=F64)
    uv, depth = project_points(TARGET.expand(3, 1, 3), K, camera_extrinsics(eye, R))
    assert torch.allclose(uv[:, 0], torch.tensor([64.0, 48.0], dtype=F64).expand(3, 2), atol=1e-9)
    assert torch.allclose(depth[:, 0], (TARGET - eye).norm(dim=-1))
    assert bool((R[:, 2, 1] > 0).all())  # image up has a positive world z component


@pytest.mark.parametrize("camera", ["corner", "corner2", "corner3"])
def test_zero_offset_reproduces_the_models_camera(mj_cameras, camera):
    xpos0, xmat0, fovy0 = mj_cameras[camera]
    xpos, xmat, fovy = orbit_camera(xpos0, xmat0, TARGET, CameraOffset(), fovy0)
    assert torch.allclose(xpos, xpos0, atol=1e-6) and torch.allclose(xmat, xmat0, atol=1e-6) and fovy == fovy0


@pytest.mark.parametrize("az", [-90.0, -30.0, 15.0, 90.0])
def test_azimuth_rotates_the_camera_rigidly_about_the_vertical_through_the_target(mj_cameras, az):
    xpos0, xmat0, fovy0 = mj_cameras["corner2"]  # a camera with a roll and off the target
    xpos, xmat, _ = orbit_camera(xpos0, xmat0, TARGET, CameraOffset(azimuth_deg=az), fovy0)
    Rz = rot_z(az)
    assert torch.allclose(xpos, TARGET + Rz @ (xpos0 - TARGET), atol=1e-9)
    assert torch.allclose(xmat, Rz @ xmat0, atol=1e-9)
    assert abs(float(torch.linalg.det(xmat)) - 1.0) < 1e-9


def test_elevation_distance_and_fovy_offsets(mj_cameras):
    xpos0, xmat0, fovy0 = mj_cameras["corner"]
    d0 = xpos0 - TARGET
    el0 = math.asin(float(d0[2] / d0.norm()))
    K = fovy_intrinsics(torch.tensor(fovy0, dtype=F64), 64, 64, dtype=F64)
    uv0, _ = project_points(TARGET.view(1, 3), K, camera_extrinsics(xpos0, xmat0))
    xpos, xmat, fovy = orbit_camera(xpos0, xmat0, TARGET, CameraOffset(elevation_deg=20.0, fovy_deg=-5.0), fovy0)
    d = xpos - TARGET
    assert math.isclose(float(d.norm()), float(d0.norm()), rel_tol=1e-12)
    assert math.isclose(math.degrees(math.asin(float(d[2] / d.norm()))), math.degrees(el0) + 20.0, abs_tol=1e-9)
    assert math.isclose(math.atan2(float(d[1]), float(d[0])), math.atan2(float(d0[1]), float(d0[0])), abs_tol=1e-12)
    assert fovy == fovy0 - 5.0
    uv, _ = project_points(TARGET.view(1, 3), K, camera_extrinsics(xpos, xmat))
    assert torch.allclose(uv, uv0, atol=1e-6)  # the target stays where the base camera saw it
    xpos, xmat, _ = orbit_camera(xpos0, xmat0, TARGET, CameraOffset(distance_scale=1.5), fovy0)
    assert torch.allclose(xpos - TARGET, 1.5 * d0, atol=1e-12) and torch.allclose(xmat, xmat0, atol=1e-9)


def test_bad_offsets_are_refused_naming_the_problem(mj_cameras):
    xpos0, xmat0, fovy0 = mj_cameras["corner"]
    with pytest.raises(ValueError, match=r"leaves \(-90, 90\)"):
        orbit_camera(xpos0, xmat0, TARGET, CameraOffset(elevation_deg=80.0), fovy0)
    with pytest.raises(ValueError, match=r"fovy .* leaves \(0, 180\)"):
        orbit_camera(xpos0, xmat0, TARGET, CameraOffset(fovy_deg=-50.0), fovy0)
    with pytest.raises(ValueError, match="distance_scale must be > 0"):
        CameraOffset(distance_scale=0.0)
    with pytest.raises(ValueError, match="azimuth_deg must be a finite number"):
        CameraOffset(azimuth_deg=float("nan"))
    assert CameraOffset(azimuth_deg=-30).label == "az-30_el+0_d1_fov+0"


# ---------------------------------------------------------------------------------------------- rendering
SMALL = dict(height=48, width=48, num_points=128, device="cpu", keep_images=True)


def _render_state(model):
    from clar_rl.envs import render_state_from_data

    d = mujoco.MjData(model)
    mujoco.mj_forward(model, d)
    return render_state_from_data(d)


def test_override_with_the_models_own_pose_gives_bit_identical_clouds(mj_cameras):
    from clar_rl import keys
    from clar_rl.envs import task_model
    from clar_rl.transforms import OverrideCameraPose, RenderRGBD, point_cloud_transforms

    rs = _render_state(task_model("reach"))
    before = rs.clone()
    plain = point_cloud_transforms("reach", ["corner"], **SMALL)
    moved = point_cloud_transforms("reach", ["corner"], camera_poses={"corner": mj_cameras["corner"]}, **SMALL)
    assert isinstance(moved[0], OverrideCameraPose) and isinstance(moved[1], RenderRGBD)
    assert moved[1].source == "render_state"
    a = plain(TensorDict({keys.RENDER_STATE: rs.expand(2).clone()}, [2]))
    b = moved(TensorDict({keys.RENDER_STATE: rs.expand(2).clone()}, [2]))
    assert torch.equal(a[keys.POINT_CLOUD], b[keys.POINT_CLOUD])
    assert torch.equal(a[keys.CAMERAS, "corner", keys.DEPTH], b[keys.CAMERAS, "corner", keys.DEPTH])
    assert (rs == before).all()  # the input's poses are never written


@pytest.mark.parametrize("offset", [CameraOffset(azimuth_deg=30.0, elevation_deg=10.0),
                                    CameraOffset(azimuth_deg=-60.0, distance_scale=1.2, fovy_deg=10.0)])
def test_moved_camera_renders_as_a_model_whose_camera_sits_at_that_pose(mj_cameras, offset):
    """Reference: a copy of the model with the camera itself moved there (cam_pos/cam_quat/fovy),
    rendered without any override; MuJoCo computes that camera's pose in mj_forward."""
    from clar_rl import keys
    from clar_rl.envs import task_model
    from clar_rl.transforms import model_with_fovy, point_cloud_transforms

    xpos0, xmat0, fovy0 = mj_cameras["corner"]
    xpos, xmat, fovy = orbit_camera(xpos0, xmat0, TARGET, offset, fovy0)
    base = task_model("reach")
    ref_model = model_with_fovy(base, {"corner": fovy})
    cid = ref_model.camera("corner").id
    assert ref_model.cam_bodyid[cid] == 0  # a world camera: cam_pos/cam_quat are world poses
    ref_model.cam_pos[cid] = xpos.numpy()
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, xmat.reshape(-1).numpy())
    ref_model.cam_quat[cid] = quat
    assert base.cam_fovy[cid] == fovy0  # the copy, not the task's model, was edited
    ref = point_cloud_transforms(ref_model, ["corner"], **SMALL)(
        TensorDict({keys.RENDER_STATE: _render_state(ref_model)}, []))
    moved = point_cloud_transforms("reach", ["corner"], camera_poses={"corner": (xpos, xmat, fovy)}, **SMALL)(
        TensorDict({keys.RENDER_STATE: _render_state(base)}, []))
    cam_ref, cam = ref[keys.CAMERAS, "corner"], moved[keys.CAMERAS, "corner"]
    assert torch.allclose(cam[keys.EXTRINSICS], cam_ref[keys.EXTRINSICS], atol=1e-6)
    assert torch.equal(cam[keys.INTRINSICS], cam_ref[keys.INTRINSICS])
    assert torch.allclose(cam[keys.EXTRINSICS][:3, 3].double(), xpos, atol=1e-6)
    dref, d = cam_ref[keys.DEPTH], cam[keys.DEPTH]
    close = (d - dref).abs() <= 1e-4
    assert float(close.float().mean()) > 0.99  # float32 pose rounding may move an edge pixel
    # and the view did move: the base camera's depth differs
    plain = point_cloud_transforms("reach", ["corner"], **SMALL)(TensorDict({keys.RENDER_STATE: _render_state(base)}, []))
    assert float(((plain[keys.CAMERAS, "corner", keys.DEPTH] - d).abs() > 1e-3).float().mean()) > 0.2
    # the moved cloud is world-frame: inside the crop box, above the table plane
    pts = moved[keys.POINT_CLOUD]
    assert bool((pts[:, 2] > 0.003).all()) and bool((pts[:, 0].abs() <= 0.675).all())


def test_bad_camera_poses_are_refused_naming_the_camera(mj_cameras):
    from clar_rl.transforms import point_cloud_transforms

    xpos, xmat, fovy = mj_cameras["corner"]
    with pytest.raises(ValueError, match=r"camera_poses\['corner'\] xmat is not a rotation"):
        point_cloud_transforms("reach", ["corner"], camera_poses={"corner": (xpos, 2 * xmat, fovy)}, **SMALL)
    with pytest.raises(ValueError, match=r"camera_poses\['corner'\] xmat is not a rotation"):  # a reflection
        point_cloud_transforms("reach", ["corner"], camera_poses={"corner": (xpos, -xmat, fovy)}, **SMALL)
    with pytest.raises(ValueError, match=r"fovy must be in \(0, 180\) degrees, got 180"):
        point_cloud_transforms("reach", ["corner"], camera_poses={"corner": (xpos, xmat, 180.0)}, **SMALL)
    with pytest.raises(ValueError, match=r"xpos must have shape \(3,\)"):
        point_cloud_transforms("reach", ["corner"], camera_poses={"corner": (xpos[:2], xmat, fovy)}, **SMALL)
    with pytest.raises(ValueError, match=r"moves \['corner2'\], which this chain does not render"):
        point_cloud_transforms("reach", ["corner"], camera_poses={"corner2": (xpos, xmat, fovy)}, **SMALL)
    with pytest.raises(ValueError, match="unknown camera .nocam.; valid cameras of this model"):
        point_cloud_transforms("reach", ["nocam"], camera_poses={"nocam": (xpos, xmat, fovy)}, **SMALL)


def test_warp_pool_renders_moved_cameras_from_render_state_and_refuses_in_place(mj_cameras):
    from clar_rl.rollout import TaskPool, _renderer

    poses = {"corner": mj_cameras["corner"]}
    with pytest.raises(ValueError, match="render_in_place=True .* camera_poses would be ignored"):
        TaskPool(["reach"], backend="warp", device="cpu", camera_poses=poses, render_in_place=True,
                 height=32, width=32, num_points=64, max_steps=5)
    with TaskPool(["reach"], backend="warp", device="cpu", camera_poses=poses, height=32, width=32,
                  num_points=64, max_steps=5) as pool:
        assert pool.render_in_place is False and _renderer(pool.chains["reach"]).source == "render_state"
