"""The point-cloud transforms inside TorchRL envs: specs, batching, padding rule, errors, rerun."""

from __future__ import annotations

import shutil
import subprocess
from functools import partial

import mujoco
import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import ParallelEnv, SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from clar_rl.core import keys
from clar_rl.envs import make_metaworld_env, render_state_from_data
from clar_rl.envs.experts import ScriptedExpert
from clar_rl.envs import IMAGE_KINDS, WarpScene
from clar_rl.transforms import (
    CropWorkspace,
    DepthToPointCloud,
    FarthestPointSample,
    FusePointClouds,
    RenderRGBD,
    point_cloud_transforms,
)
from clar_rl.transforms import CloudSpec

SMALL = dict(height=48, width=48, num_points=128)


def test_transformed_env_passes_check_env_specs_alone():
    env = TransformedEnv(make_metaworld_env("reach", seed=0), point_cloud_transforms("reach", CloudSpec(cameras=("corner", "corner2"), **SMALL)))
    check_env_specs(env)
    td = env.rollout(3, ScriptedExpert("reach"))
    assert td["next", keys.POINT_CLOUD].shape == (3, 128, 3)
    assert keys.CAMERAS not in td["next"].keys()
    assert env.observation_spec[keys.POINT_CLOUD].shape == (128, 3)


def test_transformed_serial_env_passes_check_env_specs():
    env = TransformedEnv(
        SerialEnv(2, partial(make_metaworld_env, "reach")),
        point_cloud_transforms("reach", CloudSpec(cameras=("corner",), colors=True, **SMALL), keep_images=True),
    )
    check_env_specs(env)
    td = env.rollout(2)
    assert td["next", keys.POINT_CLOUD].shape == (2, 2, 128, 6)
    rgb = td["next", keys.CAMERAS, "corner", keys.RGB]
    assert rgb.shape == (2, 2, 48, 48, 3) and rgb.dtype == torch.uint8
    assert env.observation_spec[keys.CAMERAS, "corner", keys.DEPTH].shape == (2, 48, 48)


def test_parallel_env_is_rendered_by_one_batched_scene_in_the_parent():
    """Workers only step physics; one scene of nworld = number of envs renders them all, and what
    it renders for each env equals that env's state rendered alone."""
    chain = point_cloud_transforms("reach", CloudSpec(cameras=("corner",), **SMALL), keep_images=True)
    render = chain[0]
    assert isinstance(render, RenderRGBD)
    render._threads = 1  # one scene, one launch (CPU threads would split the batch over sub-scenes)
    env = TransformedEnv(ParallelEnv(2, partial(make_metaworld_env, "reach")), chain)
    try:  # a failed assert must not leave worker processes behind (pytest would wait on them)
        env.set_seed(3)
        td = env.reset()
        assert render.scene.nworld == 2
        alone = WarpScene(render.mj_model, ["corner"], 48, 48, device="cpu")
        for i in range(2):
            single = alone.render(td[keys.RENDER_STATE][i])
            assert torch.equal(single["corner", keys.DEPTH], td[keys.CAMERAS, "corner", keys.DEPTH][i])
        assert not torch.equal(td[keys.POINT_CLOUD][0], td[keys.POINT_CLOUD][1])
    finally:
        env.close()


def test_threaded_cpu_render_equals_one_launch():
    """Worlds split over CPU threads (and cameras, for one world) give the single-launch images."""
    from clar_rl.envs import task_model

    envs = [make_metaworld_env("reach", seed=s) for s in (0, 1, 2)]
    states = torch.stack([e.reset()[keys.RENDER_STATE] for e in envs])
    cams = ["corner", "corner2"]
    one = WarpScene(task_model("reach"), cams, 32, 32, images=IMAGE_KINDS, device="cpu", threads=1)
    two = WarpScene(task_model("reach"), cams, 32, 32, images=IMAGE_KINDS, device="cpu", threads=2)
    a, b = one.render(states), two.render(states)
    a1, b1 = one.render(states[0]), two.render(states[0])
    for cam in cams:
        for field in (keys.DEPTH, keys.RGB, keys.SEGMENTATION, keys.EXTRINSICS):
            assert torch.equal(a[cam, field], b[cam, field])
            assert torch.equal(a1[cam, field], b1[cam, field])
    assert b.batch_size == (3,) and b1.batch_size == ()


def test_chain_works_as_a_module_on_replay_buffer_samples():
    """The same transforms applied to stored render states (no env) give the env's clouds."""
    env = TransformedEnv(make_metaworld_env("reach", seed=1), point_cloud_transforms("reach", CloudSpec(cameras=("corner",), **SMALL)))
    roll = env.rollout(4, ScriptedExpert("reach"))
    stored = TensorDict({keys.RENDER_STATE: roll["next", keys.RENDER_STATE]}, batch_size=[4])
    again = point_cloud_transforms("reach", CloudSpec(cameras=("corner",), **SMALL))(stored)
    assert torch.equal(again[keys.POINT_CLOUD], roll["next", keys.POINT_CLOUD])


def _plane_batch(depth: torch.Tensor):
    """A fake camera looking down at a plane: intrinsics/extrinsics for a (B, H, W) depth."""
    b, h, w = depth.shape
    K = torch.tensor([[h / 2, 0, w / 2], [0, h / 2, h / 2], [0, 0, 1.0]]).expand(b, 3, 3)
    E = torch.eye(4).expand(b, 4, 4).clone()
    E[:, 2, 3] = 1.0  # camera 1 m above the origin looking down (-z)
    return TensorDict({keys.CAMERAS: {"cam": {keys.DEPTH: depth, keys.INTRINSICS: K, keys.EXTRINSICS: E}}}, batch_size=[b])


def test_bad_depths_never_become_points():
    depth = torch.full((1, 4, 5), 0.5)
    depth[0, 0, 0] = 0.0
    depth[0, 1, 1] = float("nan")
    depth[0, 2, 2] = float("inf")
    depth[0, 3, 3] = -0.2
    depth[0, 3, 4] = float("-inf")
    td = DepthToPointCloud(["cam"])(_plane_batch(depth))
    valid = td[keys.CAMERAS, "cam", keys.VALID].reshape(4, 5)
    pts = td[keys.CAMERAS, "cam", keys.POINTS]
    assert valid.sum() == 15
    assert not valid[0, 0] and not valid[1, 1] and not valid[2, 2] and not valid[3, 3] and not valid[3, 4]
    assert torch.isfinite(pts).all()
    assert torch.allclose(pts[0][valid.reshape(-1)][:, 2], torch.full((15,), 0.5))  # plane z = 1 - 0.5


def test_fps_padding_rule_with_too_few_valid_points():
    """5 valid points, 8 requested: the 5 distinct FPS picks, then the same sequence again."""
    pts = torch.zeros(1, 10, 3)
    pts[0, :, 0] = torch.arange(10, dtype=torch.float32)
    valid = torch.zeros(1, 10, dtype=torch.bool)
    valid[0, [1, 3, 4, 7, 9]] = True
    td = TensorDict({keys.POINT_CLOUD: pts, keys.POINT_CLOUD_VALID: valid}, batch_size=[1])
    out = FarthestPointSample(8)(td)
    xs = out[keys.POINT_CLOUD][0, :, 0].tolist()
    assert xs[:5] == [1.0, 9.0, 4.0, 7.0, 3.0]  # start at the first valid, then farthest each time
    assert xs[5:] == xs[:3]
    assert out[keys.POINT_CLOUD_NUM_VALID].item() == 5
    assert keys.POINT_CLOUD_VALID not in out.keys()


def test_crop_keeps_box_and_removes_table():
    pts = torch.tensor([[[0.0, 0.6, 0.1], [0.0, 0.6, 0.0], [0.0, 0.6, 2.0], [0.9, 0.6, 0.1]]])
    def td():
        return TensorDict({keys.POINT_CLOUD: pts, keys.POINT_CLOUD_VALID: torch.ones(1, 4, dtype=torch.bool)}, batch_size=[1])

    out = CropWorkspace(task="reach")(td())
    assert out[keys.POINT_CLOUD_VALID].tolist() == [[True, False, False, False]]
    out = CropWorkspace(high=(1.0, 1.0, 3.0), table_z=None)(td())
    assert out[keys.POINT_CLOUD_VALID].tolist() == [[True, True, True, True]]


def test_crop_that_leaves_nothing_names_box_and_cameras():
    pts = torch.tensor([[[5.0, 5.0, 5.0]]])
    td = TensorDict({keys.POINT_CLOUD: pts, keys.POINT_CLOUD_VALID: torch.ones(1, 1, dtype=torch.bool)}, batch_size=[1])
    with pytest.raises(ValueError, match=r"no point in batch rows \[0\].*low=.*high=.*corner2"):
        CropWorkspace(task="reach", cameras=["corner2"])(td)
    with pytest.raises(ValueError, match="low < high"):
        CropWorkspace(low=(0, 0, 0), high=(1, -1, 1))


def test_unknown_camera_is_rejected_with_valid_names():
    with pytest.raises(ValueError, match=r"unknown camera 'front'.*corner2"):
        RenderRGBD("reach", CloudSpec(cameras=("front",)))


def test_unknown_task_is_rejected_with_valid_names():
    with pytest.raises(ValueError, match="reach"):
        point_cloud_transforms("reech", CloudSpec(cameras=("corner",)))


def test_fused_cloud_contains_each_camera_in_the_world_frame():
    """Two cameras fused: every fused point is one of the cameras' own world-frame points."""
    env = make_metaworld_env("assembly", seed=0)
    td = env.reset()
    chain = [RenderRGBD(env.mj_model, CloudSpec(cameras=("corner", "corner2"), height=32, width=32)), DepthToPointCloud(["corner", "corner2"]),
             FusePointClouds(["corner", "corner2"])]
    for t in chain:
        td = t(td)
    fused = td[keys.POINT_CLOUD]
    assert fused.shape == (2 * 32 * 32, 3)
    assert torch.equal(fused[: 32 * 32], td[keys.CAMERAS, "corner", keys.POINTS])
    assert torch.equal(td[keys.POINT_CLOUD_VALID][32 * 32 :], td[keys.CAMERAS, "corner2", keys.VALID])


def test_rerun_logger_writes_clouds_images_and_frusta(tmp_path):
    rr = pytest.importorskip("rerun")  # noqa: F841
    from clar_rl.transforms import RerunLogger

    path = tmp_path / "run.rrd"
    logger = RerunLogger(path, cameras=["corner"])
    env = TransformedEnv(make_metaworld_env("reach", seed=0), point_cloud_transforms("reach", CloudSpec(cameras=("corner",), colors=True, **SMALL), keep_images=True))
    env.append_transform(logger)
    env.rollout(3)
    logger.close()
    assert path.exists() and path.read_bytes()[:4] == b"RRF2"
    cli = shutil.which("rerun")
    if cli is None:
        pytest.skip("rerun CLI not on PATH: logged entities not checked")
    text = subprocess.run([cli, "rrd", "print", "-v", str(path)], capture_output=True, text=True, timeout=60).stdout
    for entity in ["world/point_cloud", "world/cameras/corner", "world/cameras/corner/rgb", "world/cameras/corner/depth"]:
        assert entity in text, entity
