"""One cloud path: ``clar_rl.ops._cloud`` behind the transforms, the pre-training builder and RH20T.

The builder's cloud and the transform chain's cloud of the same ``render_state`` are compared on a
real MetaWorld scene; the stages are checked against direct computations; bad inputs (a float point
count, integer depth, a 4x4 "intrinsics") are refused with messages that name the fix.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from clar_rl.core import keys
from clar_rl.ops import _cloud as ops_cloud
from clar_rl.ops import depth_to_points, project_points
from clar_rl.transforms import (
    CropWorkspace,
    DepthToPointCloud,
    FarthestPointSample,
    FusePointClouds,
    point_cloud_transforms,
)
from clar_rl.transforms import CloudSpec

TASK = "pick-place"
SIZE, POINTS = 32, 128


@pytest.fixture(scope="module")
def builder_batch():
    """Two worlds of the pre-training builder at one frame: its posed render_state, its views and
    its cloud, made by the builder's own functions."""
    from clar_rl.data import PretrainDataConfig
    from clar_rl.data._pretrain import _fuse_samples, _render_views, _rng, _STREAM_CAMERAS, _TaskRollouts, sample_cameras

    cfg = PretrainDataConfig(tasks=(TASK,), num_views=2, image_size=SIZE, num_points=POINTS, seed=5).resolved("cpu")
    rollouts = _TaskRollouts(cfg, "cpu", 2)
    pool = rollouts.use(TASK, 2)
    pool.reset([10, 11])
    rs = pool.raw[TASK].get(keys.RENDER_STATE)
    pos, mat = zip(*(sample_cameras(_rng(cfg.seed, TASK, e, 0, _STREAM_CAMERAS), cfg.num_views, cfg.camera) for e in range(2)))
    rs[keys.CAM_XPOS][:, rollouts.slots] = torch.stack(pos)
    rs[keys.CAM_XMAT][:, rollouts.slots] = torch.stack(mat)
    views = _render_views(rollouts, rs)
    pts, cols, nvalid = _fuse_samples(cfg, rollouts, views)
    out = {"cfg": cfg, "model": rollouts.scene.mj_model, "cameras": list(rollouts.scene.cameras), "render_state": rs,
           "views": views, "points": pts, "colors": cols, "num_valid": nvalid, "workspace": dict(rollouts.workspace)}
    rollouts.close()
    return out


def _chain_without_render(cameras, num_points, task):
    return [DepthToPointCloud(cameras, colors=True), FusePointClouds(cameras, colors=True),
            CropWorkspace(task=task, cameras=cameras), FarthestPointSample(num_points)]


def test_builder_cloud_is_a_real_cloud(builder_batch):
    """Guards the equality tests below against a vacuous scene: both worlds keep far more points
    than the cloud holds, the clouds differ, and lie inside the task's box."""
    b = builder_batch
    assert b["points"].shape == (2, POINTS, 3) and b["colors"].shape == (2, POINTS, 3)
    # far fewer kept points than pixels in a world is the threaded renderer's race (issue 7, item 1:
    # mesh geoms rendered at depth 0), not the cloud code's
    assert b["num_valid"].tolist() == [POINTS, POINTS], (b["views"][keys.DEPTH] > 0).sum((-1, -2)).tolist()
    assert not torch.equal(b["points"][0], b["points"][1])
    lo, hi = torch.tensor(b["workspace"]["low"]), torch.tensor(b["workspace"]["high"])
    assert bool(((b["points"] >= lo) & (b["points"] <= hi)).all())
    assert len(torch.unique(b["points"], dim=1)[0]) == POINTS  # distinct points, no padding


def test_builder_views_through_the_transforms_give_the_builder_cloud_bit_for_bit(builder_batch):
    """The builder's stored views, run through DepthToPointCloud -> Fuse -> Crop -> FPS, give exactly
    the builder's cloud: both are the same ops on the same tensors in the same order, so every float
    operation is the same (no tolerance needed). Render-free, so it holds whatever the renderer does."""
    b = builder_batch
    v = b["views"]
    cams = b["cameras"]
    td = TensorDict({keys.CAMERAS: {c: {k: v[k][:, i] for k in v} for i, c in enumerate(cams)}}, batch_size=[2])
    for t in _chain_without_render(cams, POINTS, TASK):
        td = t(td)
    assert torch.equal(td[keys.POINT_CLOUD][..., :3], b["points"])
    assert torch.equal(td[keys.POINT_CLOUD][..., 3:], b["colors"])
    assert torch.equal(td[keys.POINT_CLOUD_NUM_VALID], b["num_valid"])


def test_builder_cloud_equals_transform_chain_for_the_same_render_state(builder_batch):
    """The public chain (``point_cloud_transforms`` with the builder's model, cameras and the task's
    box) on the builder's render_state renders the builder's images and gives its cloud, bit for
    bit (same renderer, same ops)."""
    from clar_rl.envs import workspace_for_task

    b = builder_batch
    chain = point_cloud_transforms(b["model"], CloudSpec(cameras=b["cameras"], height=SIZE, width=SIZE, num_points=POINTS, colors=True, crop=workspace_for_task(TASK)), keep_images=True, device="cpu")
    out = chain(TensorDict({keys.RENDER_STATE: b["render_state"]}, batch_size=[2]))
    for i, cam in enumerate(b["cameras"]):
        for k in (keys.DEPTH, keys.RGB, keys.INTRINSICS, keys.EXTRINSICS):
            # a mismatch here is the renderer's (issue 7, item 1), not the cloud code's
            assert torch.equal(out[keys.CAMERAS, cam, k], b["views"][k][:, i]), (cam, k)
    assert torch.equal(out[keys.POINT_CLOUD][..., :3], b["points"])
    assert torch.equal(out[keys.POINT_CLOUD][..., 3:], b["colors"])
    assert torch.equal(out[keys.POINT_CLOUD_NUM_VALID], b["num_valid"])


def test_depth_to_cloud_matches_a_direct_computation():
    """Two synthetic views: the kept set is exactly the back-projected points inside the box and
    above the table; every cloud point is one of them, with its pixel's colour; FPS picks distinct
    points; optional bounds are really optional."""
    gen = torch.Generator().manual_seed(0)
    B, V, H, W = 2, 2, 6, 8
    depth = torch.rand(B, V, H, W, generator=gen) + 0.5
    depth[0, 0, 0, :3] = 0.0  # misses
    rgb = torch.randint(0, 256, (B, V, H, W, 3), generator=gen, dtype=torch.uint8)
    K = torch.tensor([[4.0, 0, 4], [0, 4.0, 3], [0, 0, 1]]).expand(B, V, 3, 3)
    E = torch.eye(4).repeat(B, V, 1, 1)
    E[:, 1, 0, 3] = 0.3  # second view shifted along x
    E[..., 2, 3] = 2.0
    low, high, table_z = (-0.5, -0.5, 0.0), (0.5, 0.5, 1.5), 0.6
    cloud = ops_cloud.depth_to_cloud(depth, K, E, rgb=rgb, num_points=16, low=low, high=high, table_z=table_z)
    # direct: back-project every pixel, keep by the box, compare as sets
    pts, ok = depth_to_points(depth.reshape(B * V, H, W), K.reshape(-1, 3, 3), E.reshape(-1, 4, 4))
    pts, ok = pts.reshape(B, V * H * W, 3), ok.reshape(B, V * H * W)
    cols = rgb.reshape(B, V * H * W, 3).float() / 255
    keep = ok & (pts >= torch.tensor(low)).all(-1) & (pts <= torch.tensor(high)).all(-1) & (pts[..., 2] > table_z)
    for b in range(B):
        kept = pts[b][keep[b]]
        assert int(cloud.num_valid[b]) == min(int(keep[b].sum()), 16)
        d = (cloud.points[b][:, None] - kept[None]).abs().sum(-1)
        j = d.argmin(1)
        assert float(d.min(1).values.max()) == 0.0  # every point is a kept point
        assert torch.equal(cloud.colors[b], cols[b][keep[b]][j])  # with its own pixel's colour
        assert len(set(j.tolist())) == 16  # FPS: distinct picks while enough points are kept
    # no bounds: only invalid depths are dropped; without rgb there are no colours
    free = ops_cloud.depth_to_cloud(depth, K, E, num_points=V * H * W)
    assert free.colors is None and free.num_valid.tolist() == [V * H * W - 3, V * H * W]


def test_crop_error_names_rows_box_and_views():
    depth = torch.ones(1, 1, 4, 4)
    K = torch.tensor([[2.0, 0, 2], [0, 2.0, 2], [0, 0, 1]]).expand(1, 1, 3, 3)
    E = torch.eye(4).expand(1, 1, 4, 4)
    with pytest.raises(ValueError, match=r"no point in batch rows \[0\].*low=\[5\.0, 5\.0, 5\.0\].*cameras=\['cam'\]"):
        ops_cloud.depth_to_cloud(depth, K, E, num_points=4, low=(5, 5, 5), high=(6, 6, 6), cameras=["cam"])
    with pytest.raises(ValueError, match="low < high"):
        ops_cloud.depth_to_cloud(depth, K, E, num_points=4, low=(0, 0, 0), high=(1, -1, 1))
    with pytest.raises(ValueError, match=r"crop high must be \(x, y, z\)"):
        CropWorkspace(high=(1.0, 1.0))


@pytest.mark.parametrize("bad", [2.5, 1024.0, "1024", True, 0, -3])
def test_non_integer_point_counts_are_refused(bad):
    # checked once where a count enters (CloudSpec, a config); the kernels refuse one too (FPS: num_samples)
    with pytest.raises(ValueError, match="num_points must be a positive integer"):
        CloudSpec(num_points=bad)
    with pytest.raises(ValueError, match="num_samples must be"):
        ops_cloud.depth_to_cloud(torch.ones(1, 1, 2, 2), torch.eye(3).expand(1, 1, 3, 3), torch.eye(4).expand(1, 1, 4, 4),
                                 num_points=bad)
    with pytest.raises(ValueError, match="num_samples must be"):
        from clar_rl.ops import farthest_point_sample

        farthest_point_sample(torch.rand(1, 5, 3), bad)


def test_point_cloud_transforms_and_builder_config_refuse_a_float_point_count():
    from clar_rl.data import PretrainDataConfig

    with pytest.raises(ValueError, match=r"num_points must be a positive integer.*2\.5"):
        point_cloud_transforms("reach", CloudSpec(cameras=("corner",), num_points=2.5))
    with pytest.raises(ValueError, match=r"num_points must be a positive integer.*2\.5"):
        PretrainDataConfig(tasks=("reach",), num_points=2.5)
    with pytest.raises(ValueError, match="image_size must be an integer"):
        PretrainDataConfig(tasks=("reach",), image_size=32.0)
    # integer types that are integers are fine
    assert FarthestPointSample(np.int64(8)).num_points == 8


def _camera_td(depth, K, E):
    b = depth.shape[0]
    return TensorDict({keys.CAMERAS: {"cam": {keys.DEPTH: depth, keys.INTRINSICS: K, keys.EXTRINSICS: E}}}, batch_size=[b])


@pytest.mark.parametrize("dtype", [torch.uint16, torch.int32, torch.int64])
def test_integer_depth_is_refused_not_read_as_metres(dtype):
    depth = torch.full((1, 4, 4), 500).to(dtype)  # 500 mm
    K = torch.tensor([[2.0, 0, 2], [0, 2.0, 2], [0, 0, 1]]).expand(1, 3, 3)
    E = torch.eye(4).expand(1, 4, 4)
    pattern = r"depth must be floating-point metres.*millimetres.*depth\.float\(\) / 1000"
    with pytest.raises(TypeError, match=pattern):
        DepthToPointCloud(["cam"])(_camera_td(depth, K, E))
    with pytest.raises(TypeError, match=pattern):
        depth_to_points(depth, K, E)
    with pytest.raises(TypeError, match=pattern):
        ops_cloud.depth_to_cloud(depth[:, None], K[:, None], E[:, None], num_points=4)
    # the same image in metres is fine
    pts, valid = depth_to_points(depth.float() / 1000, K, E)
    assert bool(valid.all()) and torch.allclose(pts[..., 2], torch.full((1, 16), -0.5))


def test_4x4_or_3x4_intrinsics_are_refused():
    depth = torch.ones(9, 4, 4)  # batch 9: a 4x4 K would reshape to 16 "3x3" matrices without the check
    E = torch.eye(4).expand(9, 4, 4)
    for shape in ((4, 4), (3, 4)):
        K = torch.eye(*shape).expand(9, *shape)
        with pytest.raises(ValueError, match=r"intrinsics must be \(\.\.\., 3, 3\) pinhole K.*got shape \(9, " + str(shape[0])):
            DepthToPointCloud(["cam"])(_camera_td(depth, K, E))
        with pytest.raises(ValueError, match="intrinsics must be"):
            depth_to_points(depth, K, E)
        with pytest.raises(ValueError, match="intrinsics must be"):
            project_points(torch.zeros(9, 2, 3), K, E)
    with pytest.raises(ValueError, match="one camera per depth image"):
        ops_cloud.back_project(depth, torch.eye(3).expand(3, 3, 3), E)  # 3 cameras for 9 images
    with pytest.raises(ValueError, match=r"extrinsics must be \(\.\.\., 4, 4\)"):
        depth_to_points(depth, torch.eye(3).expand(9, 3, 3), torch.eye(3).expand(9, 3, 3))


def test_workspace_lives_with_the_task_tables_and_old_imports_still_work():
    from clar_rl.envs import _tasks as tasks
    from clar_rl.envs._tasks import TASK_WORKSPACES, WORKSPACE_DEFAULT, workspace_for_task
    from clar_rl.ops import compact_valid
    from clar_rl.envs import workspace_for_task as wft2

    assert workspace_for_task is tasks.workspace_for_task is wft2
    assert WORKSPACE_DEFAULT is tasks.WORKSPACE_DEFAULT and TASK_WORKSPACES is tasks.TASK_WORKSPACES
    assert compact_valid is ops_cloud.compact_valid
    assert workspace_for_task("reach-v3") == workspace_for_task("reach") == dict(tasks.WORKSPACE_DEFAULT)
    assert workspace_for_task("reach", table_z=None)["table_z"] == WORKSPACE_DEFAULT["table_z"]  # None = keep
    assert workspace_for_task(None, high=(1, 1, 1))["high"] == (1, 1, 1)
    with pytest.raises(ValueError, match="Did you mean 'reach'"):
        workspace_for_task("reech")
