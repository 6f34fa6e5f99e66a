"""Cameras from a pose (clar_rl.ops._camera.look_at / orbit_camera) against MuJoCo's own camera poses
and closed forms; moved cameras rendered through point_cloud_transforms(CloudSpec(camera_poses=...))."""

import math

import mujoco
import numpy as np
import pytest
import torch
from tensordict import TensorDict

from clar_rl.envs.backend import Backend
from clar_rl.ops import CameraOffset, camera_extrinsics, fovy_intrinsics, look_at, orbit_camera, project_points
from clar_rl.transforms import CloudSpec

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
    with pytest.raises(ValueError, match="distance_scale must be a finite number > 0"):
        CameraOffset(distance_scale=0.0)
    with pytest.raises(ValueError, match="azimuth_deg must be a finite number"):
        CameraOffset(azimuth_deg=float("nan"))
    assert CameraOffset(azimuth_deg=-30).label == "az-30_el+0_d1_fov+0"


# ---------------------------------------------------------------------------------------------- rendering
CLOUD = dict(height=48, width=48, num_points=128)
SMALL = dict(device="cpu", keep_images=True)


def _render_state(model):
    from clar_rl.envs import render_state_from_data

    d = mujoco.MjData(model)
    mujoco.mj_forward(model, d)
    return render_state_from_data(d)


def test_override_with_the_models_own_pose_gives_bit_identical_clouds(mj_cameras):
    from clar_rl.core import keys
    from clar_rl.envs import task_model
    from clar_rl.transforms import OverrideCameraPose, RenderRGBD, point_cloud_transforms

    rs = _render_state(task_model("reach"))
    before = rs.clone()
    plain = point_cloud_transforms("reach", CloudSpec(cameras=("corner",), **CLOUD), **SMALL)
    moved = point_cloud_transforms("reach", CloudSpec(cameras=("corner",), camera_poses={"corner": mj_cameras["corner"]}, **CLOUD), **SMALL)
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
    from clar_rl.core import keys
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
    ref = point_cloud_transforms(ref_model, CloudSpec(cameras=("corner",), **CLOUD), **SMALL)(
        TensorDict({keys.RENDER_STATE: _render_state(ref_model)}, []))
    moved = point_cloud_transforms("reach", CloudSpec(cameras=("corner",), camera_poses={"corner": (xpos, xmat, fovy)}, **CLOUD), **SMALL)(
        TensorDict({keys.RENDER_STATE: _render_state(base)}, []))
    cam_ref, cam = ref[keys.CAMERAS, "corner"], moved[keys.CAMERAS, "corner"]
    assert torch.allclose(cam[keys.EXTRINSICS], cam_ref[keys.EXTRINSICS], atol=1e-6)
    assert torch.equal(cam[keys.INTRINSICS], cam_ref[keys.INTRINSICS])
    assert torch.allclose(cam[keys.EXTRINSICS][:3, 3].double(), xpos, atol=1e-6)
    dref, d = cam_ref[keys.DEPTH], cam[keys.DEPTH]
    close = (d - dref).abs() <= 1e-4
    assert float(close.float().mean()) > 0.99  # float32 pose rounding may move an edge pixel
    # and the view did move: the base camera's depth differs
    plain = point_cloud_transforms("reach", CloudSpec(cameras=("corner",), **CLOUD), **SMALL)(TensorDict({keys.RENDER_STATE: _render_state(base)}, []))
    assert float(((plain[keys.CAMERAS, "corner", keys.DEPTH] - d).abs() > 1e-3).float().mean()) > 0.2
    # the moved cloud is world-frame: inside the crop box, above the table plane
    pts = moved[keys.POINT_CLOUD]
    assert bool((pts[:, 2] > 0.003).all()) and bool((pts[:, 0].abs() <= 0.675).all())


def test_bad_camera_poses_are_refused_naming_the_camera(mj_cameras):
    from clar_rl.transforms import point_cloud_transforms

    xpos, xmat, fovy = mj_cameras["corner"]
    with pytest.raises(ValueError, match=r"camera_poses\['corner'\] xmat is not a rotation"):
        point_cloud_transforms("reach", CloudSpec(cameras=("corner",), camera_poses={"corner": (xpos, 2 * xmat, fovy)}, **CLOUD), **SMALL)
    with pytest.raises(ValueError, match=r"camera_poses\['corner'\] xmat is not a rotation"):  # a reflection
        point_cloud_transforms("reach", CloudSpec(cameras=("corner",), camera_poses={"corner": (xpos, -xmat, fovy)}, **CLOUD), **SMALL)
    with pytest.raises(ValueError, match=r"fovy must be in \(0, 180\) degrees, got 180"):
        point_cloud_transforms("reach", CloudSpec(cameras=("corner",), camera_poses={"corner": (xpos, xmat, 180.0)}, **CLOUD), **SMALL)
    with pytest.raises(ValueError, match=r"xpos must have shape \(3,\)"):
        point_cloud_transforms("reach", CloudSpec(cameras=("corner",), camera_poses={"corner": (xpos[:2], xmat, fovy)}, **CLOUD), **SMALL)
    with pytest.raises(ValueError, match=r"moves \['corner2'\], which this chain does not render"):
        point_cloud_transforms("reach", CloudSpec(cameras=("corner",), camera_poses={"corner2": (xpos, xmat, fovy)}, **CLOUD), **SMALL)
    with pytest.raises(ValueError, match="unknown camera .nocam.; valid cameras of this model"):
        point_cloud_transforms("reach", CloudSpec(cameras=("nocam",), camera_poses={"nocam": (xpos, xmat, fovy)}, **CLOUD), **SMALL)


def test_warp_pool_renders_moved_cameras_from_render_state_and_refuses_in_place(mj_cameras):
    from clar_rl.rollout import TaskPool, _renderer

    poses = {"corner": mj_cameras["corner"]}
    with pytest.raises(ValueError, match="render_in_place=True .* camera_poses would be ignored"):
        TaskPool(["reach"], cloud=CloudSpec(camera_poses=poses, height=32, width=32, num_points=64), backend=Backend("warp"), device="cpu", render_in_place=True, max_steps=5)
    with TaskPool(["reach"], cloud=CloudSpec(camera_poses=poses, height=32, width=32, num_points=64), backend=Backend("warp"), device="cpu", max_steps=5) as pool:
        assert pool.render_in_place is False and _renderer(pool.chains["reach"]).source == "render_state"


# ---------------------------------------------------------------------------------------------- randomised cameras
def test_orbit_poses_is_orbit_camera_for_many_offsets_at_once(mj_cameras):
    from clar_rl.ops import orbit_poses

    xpos0, xmat0, fovy0 = mj_cameras["corner2"]
    az, el, sc = (torch.tensor(v, dtype=F64) for v in ([-40.0, 0.0, 25.0], [10.0, -5.0, 0.0], [0.8, 1.0, 1.3]))
    xpos, xmat = orbit_poses(xpos0, xmat0, TARGET, az, el, sc)
    assert xpos.shape == (3, 3) and xmat.shape == (3, 3, 3)
    for i in range(3):
        p, m, _ = orbit_camera(xpos0, xmat0, TARGET, CameraOffset(float(az[i]), float(el[i]), float(sc[i])), fovy0)
        assert torch.allclose(xpos[i], p, atol=1e-12) and torch.allclose(xmat[i], m, atol=1e-12)
    with pytest.raises(ValueError, match=r"leaves \(-90, 90\)"):
        orbit_poses(xpos0, xmat0, TARGET, az, el + 85.0, sc)


def test_camera_randomization_draws_lie_in_range_and_follow_the_seeds():
    from clar_rl.ops import CameraRandomization

    lo, hi = torch.tensor([-30.0, -10.0, 0.9], dtype=F64), torch.tensor([30.0, 5.0, 1.2], dtype=F64)
    ep = CameraRandomization(azimuth_deg=(-30, 30), elevation_deg=(-10, 5), distance_scale=(0.9, 1.2), seed=4)
    draws = torch.stack([ep.draw(s, 7, 2) for s in range(40)])  # (episodes, steps, cameras, 3)
    assert draws.shape == (40, 7, 2, 3) and draws.dtype == F64
    assert bool(((draws >= lo) & (draws <= hi)).all())
    assert bool((draws == draws[:, :1]).all())  # per episode: the same camera at every step
    assert len({tuple(d[0, 0].tolist()) for d in draws}) == 40  # a different camera in every episode
    assert not torch.equal(draws[:, 0, 0], draws[:, 0, 1])  # cameras drawn independently
    assert (draws[:, 0, :, 0].amin() < -20) and (draws[:, 0, :, 0].amax() > 20)  # the range is covered
    assert torch.equal(ep.draw(3, 7, 2), draws[3])  # a function of the seeds alone
    assert not torch.equal(CameraRandomization(azimuth_deg=(-30, 30), seed=5).draw(3, 7, 2)[..., 0], draws[3][..., 0])
    st = CameraRandomization(azimuth_deg=(-30, 30), per="step")
    d = st.draw(0, 50, 1)
    assert len(set(d[:, 0, 0].tolist())) == 50 and bool(((d[..., 1] == 0) & (d[..., 2] == 1)).all())
    assert torch.equal(CameraRandomization().draw(9, 3, 1), torch.tensor([[[0.0, 0.0, 1.0]]], dtype=F64).expand(3, 1, 3))


@pytest.mark.parametrize("kw, match", [
    (dict(azimuth_deg=(10, -10)), r"camera_randomization.azimuth_deg must be \[low, high\] with low <= high"),
    (dict(distance_scale=(0.0, 1.0)), r"camera_randomization.distance_scale must be \[low, high\] with 0 < low"),
    (dict(elevation_deg=(0, 200)), r"camera_randomization.elevation_deg must lie in \(-180, 180\)"),
    (dict(per="episodes"), "camera_randomization.per must be one of episode, step"),
    (dict(seed=-1), "camera_randomization.seed must be an integer >= 0"),
])
def test_camera_randomization_refuses_bad_settings_naming_the_field(kw, match):
    from clar_rl.ops import CameraRandomization

    with pytest.raises(ValueError, match=match):
        CameraRandomization(**kw)


def test_camera_randomization_from_a_config():
    from clar_rl.ops import CameraRandomization

    r = CameraRandomization.from_any({"azimuth_deg": [-5, 5], "per": "step"})
    assert r == CameraRandomization(azimuth_deg=(-5.0, 5.0), per="step") and CameraRandomization.from_any(None) is None
    assert r.to_dict() == {"azimuth_deg": [-5.0, 5.0], "elevation_deg": [0.0, 0.0], "distance_scale": [1.0, 1.0],
                           "per": "step", "seed": 0}
    with pytest.raises(ValueError, match=r"unknown camera_randomization config fields \['fovy_deg'\]; valid: \['azimuth_deg'"):
        CameraRandomization.from_any({"fovy_deg": [0, 5]})


def test_per_sample_poses_move_each_row_to_its_own_camera(mj_cameras):
    """``set_rows``: row i rendered as a chain with row i's pose as its fixed pose; bad rows refused."""
    from clar_rl.core import keys
    from clar_rl.envs import task_model
    from clar_rl.transforms import point_cloud_transforms

    xpos0, xmat0, fovy0 = mj_cameras["corner"]
    poses = [orbit_camera(xpos0, xmat0, TARGET, CameraOffset(azimuth_deg=a), fovy0)[:2] for a in (-25.0, 35.0)]
    rs = _render_state(task_model("reach"))
    chain = point_cloud_transforms("reach", CloudSpec(cameras=("corner",), camera_poses={"corner": mj_cameras["corner"][:2]}, **CLOUD), **SMALL)
    chain[0].set_rows(torch.stack([p[0] for p in poses])[:, None], torch.stack([p[1] for p in poses])[:, None])
    both = chain(TensorDict({keys.RENDER_STATE: rs.expand(2).clone()}, [2]))[keys.POINT_CLOUD]
    for i, pose in enumerate(poses):
        ref = point_cloud_transforms("reach", CloudSpec(cameras=("corner",), camera_poses={"corner": pose}, **CLOUD), **SMALL)
        one = ref(TensorDict({keys.RENDER_STATE: rs.expand(1).clone()}, [1]))[keys.POINT_CLOUD]
        torch.testing.assert_close(both[i], one[0], atol=1e-6, rtol=0)
    assert not torch.allclose(both[0], both[1], atol=1e-3)
    with pytest.raises(ValueError, match=r"holds per-sample poses of 2 samples"):
        chain(TensorDict({keys.RENDER_STATE: rs.expand(3).clone()}, [3]))
    with pytest.raises(ValueError, match=r"set_rows needs xpos \(B, 1, 3\)"):
        chain[0].set_rows(torch.zeros(2, 3), torch.eye(3).expand(2, 3, 3))
    with pytest.raises(ValueError, match="not a rotation"):
        chain[0].set_rows(torch.zeros(1, 1, 3), 2 * torch.eye(3).expand(1, 1, 3, 3))
    chain[0].set_rows(None)  # the fixed pose again
    fixed = chain(TensorDict({keys.RENDER_STATE: rs.expand(3).clone()}, [3]))[keys.POINT_CLOUD]
    assert torch.equal(fixed[0], fixed[2])
