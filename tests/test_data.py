"""Tests of clar_rl.data: the MetaWorld pre-training builder, its on-disk format, the reader and the
RH20T adapter. Tiny sizes (2 tasks, 32 px, 128 points): well under a minute on 2 CPU cores."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from clar_rl.core import keys
from clar_rl.data import (
    CameraRandomization,
    PretrainBuildConfig,
    PretrainDataConfig,
    PretrainDataset,
    build_pretrain_dataset,
    rh20t,
    sample_cameras,
)
from clar_rl.envs import workspace_for_task
from clar_rl.ops import look_at, project_points
from clar_rl.storage.manifest import read_manifest

TASKS = ("door-open", "pick-place")
# 2 tasks x 2 episodes x 3 frames = 12 samples in shards of 5, 5, 2: shard 1 spans both tasks and
# an episode of each task is split over two shards.
SMALL = dict(
    tasks=TASKS,
    episodes_per_task=2,
    steps_per_episode=9,
    frame_stride=3,
    num_views=2,
    image_size=32,
    num_points=128,
    perturb_prob=0.3,
    perturb_steps=2,
    shard_size=5,
    seed=3,
)
RUNTIME = dict(device="cpu", num_envs=2, num_threads=1, progress=False)


def _tensors(td: TensorDict) -> dict:
    return {k: v for k, v in td.items(include_nested=True, leaves_only=True)}


def _assert_same_data(a: PretrainDataset, b: PretrainDataset) -> None:
    assert len(a) == len(b)
    ta, tb = _tensors(a[:]), _tensors(b[:])
    assert ta.keys() == tb.keys()
    for k in ta:
        assert torch.equal(ta[k], tb[k]), k


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """One uninterrupted build (A), and one built in two calls with a stale tmp shard in between (B)."""
    root = tmp_path_factory.mktemp("pretrain")
    a = root / "a"
    summary = build_pretrain_dataset(a, **SMALL, **RUNTIME)
    b = root / "b"
    first = build_pretrain_dataset(b, **SMALL, **RUNTIME, max_shards=1)
    # a build killed while writing shard 1 leaves its hidden tmp directory behind
    (b / ".tmp-shard_00001-99999" / "views").mkdir(parents=True)
    (b / ".tmp-shard_00001-99999" / "views" / "rgb.memmap").write_bytes(b"partial")
    return {"a": a, "b": b, "summary": summary, "first": first}


def test_summary_and_manifest(built):
    s = built["summary"]
    assert (s.samples, s.shards, s.shards_built, s.complete) == (12, 3, 3, True)
    assert "samples" in s.table()
    m = read_manifest(built["a"])
    assert m["kind"] == "clar_pretrain_dataset" and m["format_version"] == 2 and m["complete"]
    assert m["seed"] == 3 and m["counts"]["samples"] == 12 and m["counts"]["shards"] == 3
    assert [t["name"] for t in m["tasks"]] == list(TASKS)
    assert all(t["descriptions"] for t in m["tasks"])
    assert [r["name"] for r in m["shards"]] == ["shard_00000", "shard_00001", "shard_00002"]
    assert m["config"]["image_size"] == 32 and m["config"]["camera"]["radius"] == [1.0, 1.6]
    f = built["first"]
    assert (f.shards_built, f.complete) == (1, False)
    with pytest.raises(ValueError, match="incomplete"):
        PretrainDataset(built["b"])
    assert len(PretrainDataset(built["b"], allow_incomplete=True)) == 5


def test_a_set_in_the_older_shard_format_is_not_read(built, tmp_path):
    """Format 1 (the memmap beside each shard's manifest, not under data/) is refused by the reader
    and by a resumed build, naming both versions."""
    from clar_rl.data import DATASET_KIND, ShardedDatasetWriter
    from clar_rl.storage.manifest import write_manifest

    assert sorted(p.name for p in (built["a"] / "shard_00000").iterdir()) == ["data", "manifest.json"]
    old = tmp_path / "old"
    (old / "shard_00000").mkdir(parents=True)
    write_manifest(old, kind=DATASET_KIND, format_version=1, config={}, extra={"complete": True, "shards": []})
    with pytest.raises(ValueError, match="format_version 1 is not 2"):
        PretrainDataset(old)
    writer = ShardedDatasetWriter(old, config={}, seed=0, tasks=[], num_samples=1, shard_size=1)
    with pytest.raises(ValueError, match="holds format_version 1, this code writes 2: use another out_dir"):
        writer.open()


def test_sample_format(built):
    ds = PretrainDataset(built["a"])
    assert len(ds) == 12 and ds.batch_size == torch.Size([12]) and ds.num_views == 2
    x = ds[0]
    V, H, N = 2, 32, 128
    expect = {
        keys.POINT_CLOUD: ((N, 3), torch.float32),
        "point_cloud_colors": ((N, 3), torch.float32),
        keys.POINT_CLOUD_NUM_VALID: ((), torch.int64),
        (keys.VIEWS, keys.RGB): ((V, H, H, 3), torch.uint8),
        (keys.VIEWS, keys.DEPTH): ((V, H, H), torch.float32),
        (keys.VIEWS, keys.INTRINSICS): ((V, 3, 3), torch.float32),
        (keys.VIEWS, keys.EXTRINSICS): ((V, 4, 4), torch.float32),
        keys.TASK_ID: ((), torch.int64),
    }
    assert set(x.keys(include_nested=True, leaves_only=True)) == set(expect)
    for k, (shape, dtype) in expect.items():
        assert x[k].shape == shape and x[k].dtype == dtype, k
    batch = ds[torch.tensor([11, 0, 6])]
    assert batch.batch_size == torch.Size([3])
    assert batch[keys.TASK_ID].tolist() == [1, 0, 1]
    assert torch.equal(batch[1][keys.POINT_CLOUD], x[keys.POINT_CLOUD])
    assert ds.tasks == list(TASKS) and ds.descriptions(1) and isinstance(ds.descriptions(0)[0], str)
    assert ds.provenance(7) == {"task": "pick-place", "episode": 0, "step": 3}
    colors = batch["point_cloud_colors"]
    assert float(colors.min()) >= 0 and float(colors.max()) <= 1
    depth = batch[keys.VIEWS, keys.DEPTH]
    assert bool((depth >= 0).all()) and bool((depth > 0).any())


def test_cloud_in_workspace_and_fused_from_the_views(built):
    ds = PretrainDataset(built["a"])
    batch = ds[:]
    for i in range(len(ds)):
        box = workspace_for_task(ds.tasks[int(batch[keys.TASK_ID][i])])
        p = batch[keys.POINT_CLOUD][i]
        assert bool((p >= torch.tensor(box["low"])).all() and (p <= torch.tensor(box["high"])).all())
        assert bool((p[:, 2] > box["table_z"]).all())
        assert int(batch[keys.POINT_CLOUD_NUM_VALID][i]) > 0
    # World frame: every point, projected into the views it was fused from, lands on a pixel whose
    # depth it reproduces (it IS that pixel's back-projection), and hardly ever floats in the free
    # space a view looked through.
    pts = batch[keys.POINT_CLOUD]  # (B, N, 3)
    K, E = batch[keys.VIEWS, keys.INTRINSICS], batch[keys.VIEWS, keys.EXTRINSICS]
    depth = batch[keys.VIEWS, keys.DEPTH]
    B, V, H, W = depth.shape
    agree_any = torch.zeros(pts.shape[:2], dtype=torch.bool)
    for v in range(V):
        uv, d = project_points(pts, K[:, v], E[:, v])
        j, i = uv[..., 0].floor().long(), uv[..., 1].floor().long()
        inside = (d > 0) & (j >= 0) & (j < W) & (i >= 0) & (i < H)
        pix = depth[:, v][torch.arange(B)[:, None], i.clamp(0, H - 1), j.clamp(0, W - 1)]
        agree = inside & (pix > 0) & ((d - pix).abs() < 3e-3)
        agree_any |= inside & (pix > 0) & ((d - pix).abs() < 1e-4)
        # in front of what this view measured there by > 2 cm, or where it saw nothing; only
        # silhouette pixels of the other view (32 px images: coarse) may do that
        in_free_space = inside & ((pix == 0) | (d < pix - 0.02))
        assert float(agree.sum()) / float(inside.sum()) > 0.3, v
        assert float(in_free_space.float().mean()) < 0.15, v
    # exactly (0.1 mm) on a pixel of one of the views: the cloud is these views' back-projection
    assert float(agree_any.float().mean()) > 0.99


def test_extrinsics_are_random_look_at_rotations(built):
    ds = PretrainDataset(built["a"])
    batch = ds[:]
    E = batch[keys.VIEWS, keys.EXTRINSICS].double()  # (B, V, 4, 4)
    R = E[..., :3, :3]
    eye = torch.eye(3, dtype=torch.float64).expand_as(R)
    assert torch.allclose(R.transpose(-1, -2) @ R, eye, atol=1e-5)
    assert torch.allclose(torch.linalg.det(R), torch.ones(R.shape[:-2], dtype=torch.float64), atol=1e-5)
    assert torch.equal(E[..., 3, :], torch.tensor([0, 0, 0, 1.0], dtype=torch.float64).expand(*E.shape[:2], 4))
    # positions inside the sampled shell around the table centre, on the robot's side
    centre = torch.tensor([0.0, 0.6, 0.0], dtype=torch.float64)
    rel = E[..., :3, 3] - centre
    r = rel.norm(dim=-1)
    assert bool((r > 1.0 - 0.1).all() and (r < 1.6 + 0.1).all())
    el = torch.rad2deg(torch.asin(rel[..., 2] / r))
    assert bool((el > 15).all() and (el < 65).all())
    assert bool((rel[..., 1] < 0.1).all())
    # every camera looks at the workspace: the table centre projects inside its image, in front
    K = batch[keys.VIEWS, keys.INTRINSICS].double()
    uv, d = project_points(centre.expand(*E.shape[:2], 1, 3), K, E)
    assert bool((d > 0).all())
    assert bool(((uv >= 0) & (uv <= 32)).all())
    # fovy of the corner camera (45 deg): f = (H / 2) / tan(22.5 deg)
    assert torch.allclose(K[..., 0, 0], torch.full(K.shape[:2], 16 / math.tan(math.radians(22.5)), dtype=torch.float64))
    # cameras differ between samples and views
    assert len({tuple(np.round(p.tolist(), 6)) for p in E[..., :3, 3].reshape(-1, 3)}) == E.shape[0] * E.shape[1]


def test_resume_equals_uninterrupted(built):
    b = build_pretrain_dataset(built["b"], **SMALL, **RUNTIME)
    assert (b.shards_built, b.shards_skipped, b.complete) == (2, 1, True)
    assert not list(built["b"].glob(".tmp-*"))
    _assert_same_data(PretrainDataset(built["a"]), PretrainDataset(built["b"]))
    ma, mb = read_manifest(built["a"]), read_manifest(built["b"])
    assert [r["content_sha256"] for r in ma["shards"]] == [r["content_sha256"] for r in mb["shards"]]
    for r in ma["shards"]:
        assert read_manifest(built["a"] / r["name"])["checksums"] == read_manifest(built["b"] / r["name"])["checksums"]
    # re-running a complete build does nothing
    again = build_pretrain_dataset(built["b"], **SMALL, **RUNTIME)
    assert (again.shards_built, again.shards_skipped) == (0, 3)


def test_interrupt_from_callback_then_resume(built, tmp_path):
    def stop(index, path):
        if index == 1:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        build_pretrain_dataset(tmp_path, **SMALL, **RUNTIME, on_shard=stop)
    assert not read_manifest(tmp_path)["complete"]
    build_pretrain_dataset(tmp_path, **SMALL, **RUNTIME)
    _assert_same_data(PretrainDataset(built["a"]), PretrainDataset(tmp_path))


def test_different_config_raises(built):
    with pytest.raises(ValueError, match="image_size"):
        build_pretrain_dataset(built["a"], **{**SMALL, "image_size": 48}, **RUNTIME)
    with pytest.raises(ValueError, match="seed"):
        build_pretrain_dataset(built["a"], **{**SMALL, "seed": 4}, **RUNTIME)


def test_not_a_dataset_dir_raises(tmp_path):
    from clar_rl.storage.store import ForeignFolder

    (tmp_path / "something.txt").write_text("x")
    with pytest.raises(ForeignFolder, match=r"not empty \(something\.txt\)"):
        build_pretrain_dataset(tmp_path, **SMALL, **RUNTIME)


def test_verify_detects_corruption_and_resume_repairs_it(built, tmp_path):
    c = tmp_path / "c"
    shutil.copytree(built["a"], c)
    ds = PretrainDataset(c)
    assert ds.verify() == []
    target = c / "shard_00001" / "data" / "views" / "depth.memmap"
    raw = bytearray(target.read_bytes())
    raw[100] ^= 0xFF
    target.write_bytes(bytes(raw))
    problems = PretrainDataset(c).verify()
    assert problems == ["shard_00001/data/views/depth.memmap: sha256 mismatch"]
    # a resume rebuilds exactly the damaged shard
    s = build_pretrain_dataset(c, **SMALL, **RUNTIME)
    assert (s.shards_built, s.shards_skipped) == (1, 2)
    assert PretrainDataset(c).verify() == []
    _assert_same_data(PretrainDataset(built["a"]), PretrainDataset(c))


def test_other_seed_gives_other_data(built, tmp_path):
    build_pretrain_dataset(tmp_path, **{**SMALL, "seed": 4}, **RUNTIME, max_shards=1)
    other = PretrainDataset(tmp_path, allow_incomplete=True)[:]
    ref = PretrainDataset(built["a"])[:5]
    assert not torch.equal(other[keys.VIEWS, keys.EXTRINSICS], ref[keys.VIEWS, keys.EXTRINSICS])
    assert not torch.equal(other[keys.POINT_CLOUD], ref[keys.POINT_CLOUD])


def test_dataloader_and_replay_buffer(built, tmp_path):
    ds = PretrainDataset(built["a"])
    loader = torch.utils.data.DataLoader(ds, batch_size=4, shuffle=False, collate_fn=PretrainDataset.collate)
    batches = list(loader)
    assert [b.batch_size[0] for b in batches] == [4, 4, 4]
    assert torch.equal(batches[2][keys.POINT_CLOUD], ds[8:12][keys.POINT_CLOUD])
    stacked = PretrainDataset.collate([ds[0], ds[1]])
    assert stacked.batch_size == torch.Size([2])
    rb = ds.replay_buffer(batch_size=3, scratch_dir=tmp_path / "rb")
    assert len(rb) == 12
    sample = rb.sample()
    assert sample[keys.VIEWS, keys.RGB].shape == (3, 2, 32, 32, 3)


def test_config_validation_and_layout():
    cfg = PretrainDataConfig(**SMALL)
    assert cfg.frames_per_episode == 3 and cfg.num_samples == 12 and cfg.num_shards == 3
    assert cfg.locate(7) == (1, 0, 1)
    assert PretrainDataConfig.from_dict(cfg.to_dict()) == cfg
    assert len(PretrainDataConfig().tasks) == 35
    with pytest.raises(ValueError, match="steps_per_episode"):
        PretrainDataConfig(steps_per_episode=201)
    with pytest.raises(ValueError, match="elevation"):
        PretrainDataConfig(camera=CameraRandomization(elevation_deg=(20, 90)))
    with pytest.raises(ValueError, match="(?i)unknown"):
        PretrainDataConfig(tasks=("not-a-task",))


def _build_yaml(overrides=()) -> dict:
    """recipes/config/build_pretrain_data.yaml as the recipe reads it (Hydra, resolved)."""
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    config = str(Path(__file__).resolve().parents[1] / "recipes" / "config")
    with initialize_config_dir(config, version_base=None):
        return OmegaConf.to_container(compose("build_pretrain_data", overrides=list(overrides)), resolve=True)


def test_build_config_reads_the_recipe_yaml():
    from clar_rl.envs import PRETRAIN_TASKS

    y = _build_yaml()
    cfg = PretrainBuildConfig.from_dict(y)
    assert cfg.to_dict() == {**y, "tasks": list(PRETRAIN_TASKS)}  # every field kept as given (tasks: null = the 35)
    assert (cfg.out_dir, cfg.num_envs, cfg.num_threads, cfg.data.image_size) == ("data/pretrain_small", 8, 1, 96)
    # the YAML is the small CPU build; the library keeps its own defaults for exactly these fields
    defaults = PretrainBuildConfig(out_dir=y["out_dir"]).to_dict()
    assert {k for k in y if defaults[k] != cfg.to_dict()[k]} == {"image_size", "shard_size", "num_threads"}
    assert PretrainBuildConfig.from_dict(cfg.to_dict()) == cfg
    assert PretrainBuildConfig.from_dict(_build_yaml(["tasks=[reach]", "camera.radius=[1.2,1.3]"])).data == \
        PretrainDataConfig(**{**{k: v for k, v in y.items() if k not in ("out_dir", *PretrainBuildConfig.RUNTIME)},
                              "tasks": ("reach",), "camera": {**y["camera"], "radius": [1.2, 1.3]}})


@pytest.mark.parametrize("override, message", [
    ("num_envs=0", "num_envs must be an integer >= 1; got 0"),
    ("max_shards=-1", "max_shards must be an integer >= 0, or null for no limit; got -1"),
    ("num_threads=0", "num_threads must be an integer >= 1, or null for the current torch setting; got 0"),
    ("num_threads=1.5", "num_threads must be an integer >= 1"),
    ("progress=maybe", "progress must be true or false, got 'maybe'"),
    ("device=3", "device must be a torch device name"),
    ("steps_per_episode=201", "steps_per_episode must be an integer in \\[1, 200\\]"),
    ("camera.elevation_deg=[20,90]", "camera.elevation_deg must be a finite number in \\[-89.0, 89.0\\]; got 90"),
    ("backend=gpu", "backend must be one of"),
    ("+num_env=4", "unknown build_pretrain_data config fields \\['num_env'\\]; valid: \\['out_dir', 'tasks'"),
    ("+camera.fov=40", r"unknown camera config fields \['camera\.fov'\]; valid: \['azimuth_deg'"),
])
def test_build_config_refuses_bad_fields_before_writing(override, message, tmp_path):
    with pytest.raises(ValueError, match=message):
        PretrainBuildConfig.from_dict(_build_yaml([override]))
    key = override.lstrip("+").partition("=")[0]
    if "." not in key:  # the keyword form refuses the same before it writes anything
        value = _build_yaml([override])[key]
        with pytest.raises(ValueError, match=message):
            build_pretrain_dataset(tmp_path / "never", **{**SMALL, **RUNTIME, key: value})
        assert not (tmp_path / "never").exists()
    with pytest.raises(ValueError, match="out_dir is missing"):
        PretrainBuildConfig.from_dict({"tasks": ["reach"]})


def test_run_on_a_config_equals_the_keyword_build(built, tmp_path):
    from clar_rl.data import run_pretrain_build as run

    s = run(PretrainBuildConfig(out_dir=str(tmp_path / "c"), data=PretrainDataConfig(**SMALL), **RUNTIME))
    assert (s.samples, s.shards, s.complete, s.backend) == (12, 3, True, "cpu")
    assert read_manifest(tmp_path / "c")["config"] == read_manifest(built["a"])["config"]
    _assert_same_data(PretrainDataset(tmp_path / "c"), PretrainDataset(built["a"]))


def test_look_at_and_sample_cameras():
    eye = torch.tensor([[1.0, -0.5, 1.0], [0.0, 0.0, 2.0]], dtype=torch.float64)
    target = torch.tensor([[0.0, 0.6, 0.0], [0.1, 0.5, 0.0]], dtype=torch.float64)
    R = look_at(eye, target)
    fwd = (target - eye) / (target - eye).norm(dim=-1, keepdim=True)
    assert torch.allclose(-R[..., 2], fwd)  # looks along -z
    assert torch.allclose(torch.linalg.det(R), torch.ones(2, dtype=torch.float64))
    assert bool((R[..., 2, 1] > 0).all())  # image "up" has a positive world z component
    with pytest.raises(ValueError, match="parallel"):
        look_at(torch.tensor([0.0, 0.0, 1.0]), torch.tensor([0.0, 0.0, 0.0]))
    cam = CameraRandomization()
    p1, m1 = sample_cameras(np.random.default_rng(0), 3, cam)
    p2, m2 = sample_cameras(np.random.default_rng(0), 3, cam)
    assert torch.equal(p1, p2) and torch.equal(m1, m2) and p1.shape == (3, 3) and m1.shape == (3, 3, 3)


# ================================================================================================
# RH20T adapter on a tiny scene written here in RH20T's layout
# ================================================================================================

CALIB_TS = 1699999990000
FRAMES = (1700000000000, 1700000000100)
SERIALS = ("036422060909", "f0271510")  # a D400 (depth in mm) and an L515 (0.25 mm)
IN_HAND = "045322071843"
SPHERE_C, SPHERE_R = np.array([0.05, 0.0, 0.08]), 0.08
IMG_H, IMG_W = 72, 128  # images 1/10 of the 720 x 1280 calibration size
K_CALIB = np.array([[910.0, 0.0, 641.3], [0.0, 905.0, 356.8], [0.0, 0.0, 1.0]])
COLORS = ((200, 0, 0), (0, 200, 0))


def _rot_z(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _quat_wxyz_matrix(q):
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _pose(R, t):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def _cv_world_to_cam(eye, target):
    """OpenCV extrinsics (world -> camera; camera +x right, +y down, +z forward)."""
    z = (target - eye) / np.linalg.norm(target - eye)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z], axis=1)  # columns: camera axes in world
    return np.linalg.inv(_pose(R, eye))


def _raycast_depth(E, K_img):
    """z-depth (H, W) of the plane z = 0 and the sphere seen by an OpenCV camera (0 = miss)."""
    jj, ii = np.meshgrid(np.arange(IMG_W), np.arange(IMG_H))
    d_cam = np.stack([(jj - K_img[0, 2]) / K_img[0, 0], (ii - K_img[1, 2]) / K_img[1, 1], np.ones_like(jj, float)], -1)
    cam_to_world = np.linalg.inv(E)
    R, o = cam_to_world[:3, :3], cam_to_world[:3, 3]
    d = d_cam @ R.T  # world ray per pixel, parametrised by z-depth t: p = o + t d
    t_plane = np.where(d[..., 2] < -1e-9, -o[2] / np.where(d[..., 2] == 0, 1, d[..., 2]), np.inf)
    oc = o - SPHERE_C
    a, b, c = (d * d).sum(-1), 2 * (d * oc).sum(-1), oc @ oc - SPHERE_R**2
    disc = b * b - 4 * a * c
    t_sph = np.where(disc > 0, (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a), np.inf)
    t_sph = np.where(t_sph > 0, t_sph, np.inf)
    t = np.minimum(t_plane, t_sph)
    return np.where(np.isfinite(t), t, 0.0)


def _write_scene(root: Path):
    from PIL import Image

    cfg = root / "RH20T_cfg3"
    scene = cfg / "task_0007_user_0001_scene_0002_cfg_0003"
    calib = cfg / "calib" / str(CALIB_TS)
    calib.mkdir(parents=True)
    (scene).mkdir(parents=True)
    (scene / "metadata.json").write_text(json.dumps({"calib": CALIB_TS, "calib_quality": 5}))
    target = np.array([0.0, 0.0, 0.05])
    extr = {
        SERIALS[0]: _cv_world_to_cam(np.array([0.55, -0.45, 0.5]), target),
        SERIALS[1]: _cv_world_to_cam(np.array([-0.5, -0.35, 0.55]), target),
    }
    # robot base frame: marker_from_base (ground truth) + the calibration chain of RH20TScene
    marker_from_base = _pose(_rot_z(0.5), np.array([0.3, -0.2, 0.01]))
    tc_mat = np.array([[1, 0, 0, 0.027], [0, 1, 0, 0.0775], [0, 0, 1, 0.24], [0, 0, 0, 1.0]])
    q = np.array([0.9, 0.1, -0.3, 0.2])
    q /= np.linalg.norm(q)
    tcp = np.concatenate([[0.4, 0.1, 0.3], q])  # [x, y, z, qw, qx, qy, qz]
    T_tcp = _pose(_quat_wxyz_matrix(q), tcp[:3])
    extr[IN_HAND] = tc_mat @ np.linalg.inv(T_tcp) @ np.linalg.inv(marker_from_base)
    intr = {s: np.concatenate([K_CALIB, np.zeros((3, 1))], axis=1) for s in extr}
    np.save(calib / "intrinsics.npy", intr, allow_pickle=True)
    np.save(calib / "extrinsics.npy", {s: E[None] for s, E in extr.items()}, allow_pickle=True)
    np.save(calib / "tcp.npy", tcp)
    s = IMG_W / 1280
    K_img = K_CALIB.copy()  # exact resize in OpenCV's convention: f s, (c + 0.5) s - 0.5
    K_img[:2, :2] *= s
    K_img[:2, 2] = (K_CALIB[:2, 2] + 0.5) * s - 0.5
    for ci, serial in enumerate(SERIALS + (IN_HAND,)):
        cam = scene / f"cam_{serial}"
        (cam / "color").mkdir(parents=True)
        (cam / "depth").mkdir(parents=True)
        if serial == IN_HAND:
            # the in-hand camera has images too; the adapter must skip it when told it is in-hand
            z = np.zeros((IMG_H, IMG_W), np.uint16)
            for t in FRAMES:
                Image.fromarray(np.zeros((IMG_H, IMG_W, 3), np.uint8)).save(cam / "color" / f"{t}.jpg")
                Image.fromarray(z).save(cam / "depth" / f"{t}.png")
            continue
        depth = _raycast_depth(extr[serial], K_img)
        raw = np.round(depth / rh20t.depth_unit(serial)).astype(np.uint16)
        for t in FRAMES:
            t = t + 7 * ci  # cameras are not synchronised: the adapter takes the nearest frame
            Image.fromarray(np.full((IMG_H, IMG_W, 3), COLORS[ci], np.uint8)).save(cam / "color" / f"{t}.png")
            Image.fromarray(raw).save(cam / "depth" / f"{t}.png")
    configuration = {
        "conf_num": 3,
        "robot": "ur5",
        "in_hand": [IN_HAND],
        "tc_mat": tc_mat.tolist(),
        "align_mat_base": [[-1, 0, 0, 0], [0, -1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]],
    }
    return scene, configuration, marker_from_base


def _surface_distance(p: np.ndarray) -> np.ndarray:
    """Distance of marker-frame points to the nearer of the plane z = 0 and the sphere."""
    return np.minimum(np.abs(p[:, 2]), np.abs(np.linalg.norm(p - SPHERE_C, axis=1) - SPHERE_R))


@pytest.fixture(scope="module")
def rh20t_scene(tmp_path_factory):
    return _write_scene(tmp_path_factory.mktemp("rh20t"))


def test_rh20t_layout_and_calibration(rh20t_scene):
    scene_dir, conf, _ = rh20t_scene
    assert rh20t.parse_scene_name(scene_dir.name) == {"task": "task_0007", "task_id": 7, "user": 1, "scene": 2, "cfg": 3}
    assert rh20t.depth_unit(SERIALS[0]) == 1e-3 and rh20t.depth_unit(SERIALS[1]) == 2.5e-4
    sc = rh20t.RH20TScene(scene_dir, configuration={3: conf}, allow_pickle=True)
    assert sc.serials == sorted(SERIALS)  # the in-hand camera is excluded
    assert rh20t.RH20TScene(scene_dir, allow_pickle=True).serials == sorted(SERIALS + (IN_HAND,))  # unknown without the config
    assert sc.nearest_timestamp(SERIALS[1], FRAMES[1]) == FRAMES[1] + 7
    K = sc.intrinsics(SERIALS[0], IMG_H, IMG_W)
    assert np.allclose(K, [[91.0, 0, 64.18], [0, 90.5, 35.73], [0, 0, 1]])
    T = sc.camera_to_world(SERIALS[0])
    assert np.allclose(T[:3, 3], [0.55, -0.45, 0.5]) and np.isclose(np.linalg.det(T[:3, :3]), 1.0)
    # MuJoCo camera frame: the camera looks along -z towards the look-at point
    fwd = np.array([0.0, 0.0, 0.05]) - T[:3, 3]
    assert np.allclose(-T[:3, 2], fwd / np.linalg.norm(fwd))
    rgb, depth = sc.read(SERIALS[1], FRAMES[0])
    assert rgb.shape == (IMG_H, IMG_W, 3) and rgb.dtype == np.uint8 and depth.dtype == np.float32
    assert 0.3 < float(depth[depth > 0].min()) and float(depth.max()) < 2.0


def test_rh20t_fused_cloud_lies_on_the_known_surfaces(rh20t_scene):
    scene_dir, conf, _ = rh20t_scene
    sc = rh20t.RH20TScene(scene_dir, configuration={3: conf}, allow_pickle=True)
    x = sc.sample(FRAMES[0], num_points=512, low=(-0.4, -0.4, -0.05), high=(0.4, 0.4, 0.5))
    assert x[keys.POINT_CLOUD].shape == (512, 3) and x[keys.VIEWS, keys.DEPTH].shape == (2, IMG_H, IMG_W)
    assert x[keys.VIEWS, keys.RGB].dtype == torch.uint8 and x[keys.TASK_ID].dtype == torch.int64
    p = x[keys.POINT_CLOUD].double().numpy()
    # depth quantisation (<= 0.5 mm in z) moves a point by well under 2 mm along its ray
    assert float(_surface_distance(p).max()) < 2e-3
    # both cameras contributed, and the L515's 0.25 mm units were applied (else its points would
    # be 4x too far and off every surface)
    red = x["point_cloud_colors"][:, 0] > 0.5
    green = x["point_cloud_colors"][:, 1] > 0.5
    assert int(red.sum()) > 50 and int(green.sum()) > 50
    assert int(((np.linalg.norm(p - SPHERE_C, axis=1) - SPHERE_R) < 2e-3).sum()) > 20  # the sphere is in it
    # removing the table plane leaves only the sphere
    y = sc.sample(FRAMES[1], num_points=256, table_z=0.005)
    q = y[keys.POINT_CLOUD].double().numpy()
    assert float(np.abs(np.linalg.norm(q - SPHERE_C, axis=1) - SPHERE_R).max()) < 2e-3


def test_rh20t_base_frame_follows_the_calibration_chain(rh20t_scene):
    scene_dir, conf, marker_from_base = rh20t_scene
    sc = rh20t.RH20TScene(scene_dir, frame="base", configuration={3: conf}, allow_pickle=True)
    x = sc.sample(FRAMES[0], num_points=512)
    p_aligned = x[keys.POINT_CLOUD].double().numpy()
    align = np.asarray(conf["align_mat_base"], dtype=np.float64)
    # p_marker = marker_from_base @ align @ p_aligned_base
    p_h = np.concatenate([p_aligned, np.ones((len(p_aligned), 1))], axis=1)
    p_marker = (marker_from_base @ align @ p_h.T).T[:, :3]
    assert float(_surface_distance(p_marker).max()) < 2e-3
    assert not np.allclose(p_marker, p_aligned, atol=0.05)  # the base frame really differs
    with pytest.raises(ValueError, match="configuration"):
        rh20t.RH20TScene(scene_dir, frame="base", allow_pickle=True)


def test_rh20t_calib_tcp_formats():
    q = np.array([0.9, 0.1, -0.3, 0.2])
    q /= np.linalg.norm(q)
    T7 = rh20t.calib_tcp_matrix(np.concatenate([[1, 2, 3], q]))
    assert np.allclose(T7[:3, :3].T @ T7[:3, :3], np.eye(3)) and np.allclose(T7[:3, 3], [1, 2, 3])
    T6 = rh20t.calib_tcp_matrix(np.array([0, 0, 0, 0.0, 0.0, np.pi / 2]))
    assert np.allclose(T6[:3, :3], _rot_z(np.pi / 2))
    Tk = rh20t.calib_tcp_matrix(np.array([1000.0, 0, 0, 0, 0, 0]), robot="kuka")
    assert np.allclose(Tk[:3, 3], [1, 0, 0])


def test_convert_rh20t_to_pretrain_dataset(rh20t_scene, tmp_path):
    scene_dir, conf, _ = rh20t_scene
    summary = rh20t.convert_rh20t(
        [scene_dir], tmp_path / "ds", interval_ms=100, num_points=256, image_size=(36, 64),
        low=(-0.4, -0.4, -0.05), high=(0.4, 0.4, 0.5),
        configurations=[conf], task_descriptions={"task_0007": ["push the ball"]}, shard_size=1, progress=False,
        allow_pickle=True,
    )
    assert (summary.samples, summary.shards, summary.complete) == (2, 2, True)
    ds = PretrainDataset(tmp_path / "ds")
    assert ds.tasks == ["task_0007"] and ds.descriptions(0) == ["push the ball"] and ds.verify() == []
    x = ds[1]
    assert x[keys.VIEWS, keys.RGB].shape == (2, 36, 64, 3) and x[keys.TASK_ID] == 0
    # nearest-neighbour depth resizing misregisters by up to half a source pixel (~4 mm here)
    assert float(_surface_distance(x[keys.POINT_CLOUD].double().numpy()).max()) < 1e-2
    assert ds.provenance(1) == {"scene": scene_dir.name, "timestamp": FRAMES[1]}
    again = rh20t.convert_rh20t(
        [scene_dir], tmp_path / "ds", interval_ms=100, num_points=256, image_size=(36, 64),
        low=(-0.4, -0.4, -0.05), high=(0.4, 0.4, 0.5),
        configurations=[conf], task_descriptions={"task_0007": ["push the ball"]}, shard_size=1, progress=False,
        allow_pickle=True,
    )
    assert again.shards_built == 0


class _RunsCode:
    """Unpickling this calls touch(path): what a malicious data file could do."""

    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):
        return (Path.touch, (Path(self.path),))


def test_rh20t_pickled_npy_is_refused_by_default_and_says_how_to_opt_in(rh20t_scene, tmp_path):
    scene_dir, conf, _ = rh20t_scene
    calib = scene_dir.parent / "calib" / str(CALIB_TS)
    pattern = r"pickled \.npy.*arbitrary code.*allow_pickle=True.*RH20TScene\(\.\.\., allow_pickle=True\)"
    with pytest.raises(ValueError, match=pattern):
        rh20t.RH20TScene(scene_dir, configuration={3: conf})
    with pytest.raises(ValueError, match=pattern):
        rh20t.load_calibration(calib)
    with pytest.raises(ValueError, match=pattern):
        rh20t.convert_rh20t([scene_dir], tmp_path / "ds", configurations=[conf], progress=False)
    assert not (tmp_path / "ds").exists()  # refused before anything is written
    # a file whose unpickling runs code: refused by default, and the code did not run
    marker = tmp_path / "ran"
    evil = tmp_path / "evil.npy"
    np.save(evil, np.array([_RunsCode(marker)], dtype=object), allow_pickle=True)
    with pytest.raises(ValueError, match=pattern):
        rh20t.load_npy(evil)
    assert not marker.exists()
    # numeric .npy (RH20T's tcp.npy) loads without pickle; opting in reads the calibration
    assert np.allclose(rh20t.load_npy(calib / "tcp.npy"), np.load(calib / "tcp.npy"))
    cal = rh20t.load_calibration(calib, allow_pickle=True)
    assert sorted(cal.extrinsics) == sorted(SERIALS + (IN_HAND,)) and cal.tcp.shape == (7,)
    # a pickled file that is not the dict layout is named as such
    np.save(tmp_path / "intrinsics.npy", np.array(["x"], dtype=object), allow_pickle=True)
    with pytest.raises(ValueError, match="must hold a dict"):
        rh20t.load_calibration(tmp_path, allow_pickle=True)


def test_rh20t_timestamps_from_image_names_need_no_pickle(rh20t_scene, tmp_path):
    """Frame times come from the image names (no pickle); a camera known only by its pickled
    timestamps.npy (RH20T's resized layout) needs the opt-in."""
    scene_dir, conf, _ = rh20t_scene
    cfg_dir = tmp_path / "RH20T_cfg3"
    shutil.copytree(scene_dir.parent, cfg_dir)
    scene = cfg_dir / scene_dir.name
    cam = scene / f"cam_{SERIALS[0]}"
    times = sorted(int(p.name[:13]) for p in (cam / "color").iterdir())
    shutil.rmtree(cam / "color")
    np.save(cam / "timestamps.npy", {"color": times, "depth": times}, allow_pickle=True)
    # the calibration is pickled too, so the scene opens only with the opt-in; timestamps then follow it
    trusted = rh20t.RH20TScene(scene, configuration={3: conf}, allow_pickle=True)
    assert trusted.timestamps(SERIALS[0]) == times
    assert trusted.timestamps(SERIALS[1]) == [t + 7 for t in FRAMES]  # from its colour file names
    trusted.allow_pickle = False
    trusted._timestamps.clear()
    assert trusted.timestamps(SERIALS[1]) == [t + 7 for t in FRAMES]  # names: no pickle needed
    with pytest.raises(ValueError, match="pickled .npy.*allow_pickle=True"):
        trusted.timestamps(SERIALS[0])
