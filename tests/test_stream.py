"""The streaming pre-training source (``clar_rl.data._stream``).

One source on Warp's CPU device (warp physics, 2 ported tasks, 4 worlds, 32 px, 64 points, episodes
of 2 kept frames) serves the module. Its batches are checked against the disk builder's samples
(format), against the geometry of their own renders (crop box, every point re-projected onto a
pixel of the same render whose depth and colour it carries), against the builder's camera
distribution, and its actions against the perturbation drawn independently from the same seeds.
The background prefetcher is tested with fake producers.
"""

from __future__ import annotations

import math
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict

import clar_rl.data._pretrain as pretrain
from clar_rl.core import keys
from clar_rl.data import PretrainDataset, build_pretrain_dataset
from clar_rl.data import StreamConfig
from clar_rl.data._stream import PrefetchQueue, StreamData, StreamingPretrainSource, stream_training_data
from clar_rl.envs import workspace_for_task
from clar_rl.stages.pretrain import _run as pretrain_run
from clar_rl.stages.pretrain import PretrainRunConfig

TINY = dict(tasks=("reach", "lever-pull"), worlds=4, steps_per_episode=4, frame_stride=2, num_views=2,
            image_size=32, num_points=64, action_noise=0.3, perturb_prob=0.0, random_action_frac=0.5,
            mix_chunks=2, seed=7, backend="warp")


@pytest.fixture(scope="module")
def source():
    src = StreamingPretrainSource(StreamConfig(**TINY), device="cpu")
    yield src
    src.close()


@pytest.fixture(scope="module")
def chunk(source):
    """Training episodes 0-3 of reach, episode-major (2 frames each)."""
    return source.rollout(0, [0, 1, 2, 3])


def _world_points(points: torch.Tensor, extrinsics: torch.Tensor) -> torch.Tensor:
    """(N, 3) world points -> (N, 3) camera-frame points of a camera-to-world (4, 4)."""
    R, t = extrinsics[:3, :3].double(), extrinsics[:3, 3].double()
    return (points.double() - t) @ R


# ------------------------------------------------------------------------------------------------
# Format and geometry
# ------------------------------------------------------------------------------------------------
def test_batch_format_equals_the_disk_builders(source, tmp_path):
    """Same keys, per-sample shapes and dtypes as ``PretrainDataset(...)[idx]`` of a build with the
    same data fields; and the batch is on the render device."""
    build_pretrain_dataset(tmp_path, tasks=TINY["tasks"], episodes_per_task=1, steps_per_episode=2, frame_stride=2,
                           num_views=2, image_size=32, num_points=64, shard_size=4, backend="cpu", device="cpu",
                           num_envs=1, progress=False)
    disk = PretrainDataset(tmp_path)[torch.tensor([0, 1])]
    batch = next(source.batches(3))
    assert batch.batch_size == torch.Size([3])
    want = {k: (v.shape[1:], v.dtype) for k, v in disk.items(include_nested=True, leaves_only=True)}
    got = {k: (v.shape[1:], v.dtype) for k, v in batch.items(include_nested=True, leaves_only=True)}
    assert got == want
    assert batch[keys.VIEWS].batch_size == torch.Size([3, 2])
    assert {v.device.type for v in batch.values(include_nested=True, leaves_only=True)} == {"cpu"}


def test_clouds_lie_in_the_crop_box(chunk):
    box = workspace_for_task("reach")
    pts = chunk[keys.POINT_CLOUD]
    assert int(chunk[keys.POINT_CLOUD_NUM_VALID].min()) > 0
    assert bool((pts >= torch.tensor(box["low"]) - 1e-6).all()) and bool((pts <= torch.tensor(box["high"]) + 1e-6).all())
    assert bool((pts[..., 2] > box["table_z"]).all())
    assert bool((chunk[keys.TASK_ID] == 0).all())


def test_every_point_is_a_pixel_of_the_same_render(chunk):
    """Each cloud point projects, in at least one of its sample's views, to a pixel whose depth
    equals the point's camera depth (< 0.1 mm) and whose rgb is the point's colour: cloud and
    images come from one render."""
    for s in range(len(chunk)):
        pts, cols = chunk[keys.POINT_CLOUD][s], chunk[keys.POINT_CLOUD_COLORS][s]
        found = torch.zeros(len(pts), dtype=torch.bool)
        for v in range(2):
            K = chunk[keys.VIEWS, keys.INTRINSICS][s, v].double()
            depth, rgb = chunk[keys.VIEWS, keys.DEPTH][s, v], chunk[keys.VIEWS, keys.RGB][s, v]
            pc = _world_points(pts, chunk[keys.VIEWS, keys.EXTRINSICS][s, v])
            z = -pc[:, 2]  # MuJoCo camera: -z forward
            u = K[0, 0] * pc[:, 0] / z + K[0, 2]
            w = -K[1, 1] * pc[:, 1] / z + K[1, 2]  # +y up in the camera, v down in the image
            j, i = torch.floor(u).long(), torch.floor(w).long()
            inside = (z > 0) & (j >= 0) & (j < 32) & (i >= 0) & (i < 32)
            jj, ii = j.clamp(0, 31), i.clamp(0, 31)
            agree = inside & ((depth[ii, jj].double() - z).abs() < 1e-4)
            same_colour = (rgb[ii, jj].float() / 255.0 - cols).abs().max(-1).values < 1e-6
            found |= agree & same_colour
        assert bool(found.all()), f"sample {s}: {int((~found).sum())} points on no pixel of their render"


# ------------------------------------------------------------------------------------------------
# Cameras
# ------------------------------------------------------------------------------------------------
def test_cameras_are_held_per_episode_and_differ_across_episodes(source, chunk):
    """Within an episode every frame is rendered from the episode's drawn cameras; episodes (and
    the two views of one) differ."""
    extr = chunk[keys.VIEWS, keys.EXTRINSICS]  # (4 episodes x 2 frames, V, 4, 4)
    for k in range(4):
        ((pos, mat),) = source.episode_cameras("reach", k)
        for f in range(2):
            torch.testing.assert_close(extr[2 * k + f, :, :3, 3], pos, atol=1e-6, rtol=0)
            torch.testing.assert_close(extr[2 * k + f, :, :3, :3], mat, atol=1e-6, rtol=0)
    eyes = extr[::2, :, :3, 3].reshape(-1, 3)
    assert torch.cdist(eyes, eyes).add(torch.eye(len(eyes)) * 1e3).min() > 1e-3  # 8 distinct eyes


def test_cameras_follow_the_builders_view_distribution(source):
    """Eyes at radius, elevation and azimuth within the builder's ranges around its target, each
    looking at a point within the jitter cube; no roll (camera x axis horizontal). Training and
    held-out episodes draw different views."""
    cam = source.cfg.camera
    centre = torch.tensor(cam.target, dtype=torch.float64)
    for k in range(20):
        ((pos, mat),) = source.episode_cameras("lever-pull", k)
        off = pos.double() - centre
        r = off.norm(dim=-1)
        el = torch.rad2deg(torch.asin(off[:, 2] / r))
        az = torch.rad2deg(torch.atan2(off[:, 1], off[:, 0]))
        assert bool(((r >= cam.radius[0] - 1e-5) & (r <= cam.radius[1] + 1e-5)).all())
        assert bool(((el >= cam.elevation_deg[0] - 1e-3) & (el <= cam.elevation_deg[1] + 1e-3)).all())
        assert bool(((az >= cam.azimuth_deg[0] - 1e-3) & (az <= cam.azimuth_deg[1] + 1e-3)).all())
        fwd = -mat[:, :, 2].double()
        # the look-at point is where the forward ray is closest to the centre: within the jitter cube
        t = ((centre - pos.double()) * fwd).sum(-1, keepdim=True)
        miss = (pos.double() + t * fwd - centre).norm(dim=-1)
        assert bool((miss <= cam.target_jitter * math.sqrt(3) + 1e-5).all())
        assert bool((mat[:, 2, 0].abs() < 1e-5).all())  # x axis has no z component: no roll
        held = source.episode_cameras("lever-pull", k, held_out=True)[0][0]
        assert not torch.allclose(held, pos)


# ------------------------------------------------------------------------------------------------
# Actions
# ------------------------------------------------------------------------------------------------
def _recorded_rollout(source, monkeypatch, random_episode: bool):
    """Roll out training episode 5 of reach forced (not) random; returns the experts' actions and
    the actions stepped, per step (1, 4) each."""
    monkeypatch.setattr(source, "is_random_episode", lambda task, k, held_out=False: random_episode)
    from clar_rl.envs.experts import TaskExperts
    from clar_rl.rollout import TaskPool

    experts, stepped = [], []
    expert_forward, step = TaskExperts.forward, TaskPool.step

    def record_expert(self, td):
        out = expert_forward(self, td)
        experts.append(out.get("action").cpu().numpy().copy())
        return out

    def record_step(self, action, *args, **kwargs):
        stepped.append(action[:1].clone())  # episode 5 is world 0; the others shadow it
        return step(self, action, *args, **kwargs)

    monkeypatch.setattr(TaskExperts, "forward", record_expert)
    monkeypatch.setattr(TaskPool, "step", record_step)
    source.rollout(0, [5])
    return np.concatenate(experts), torch.cat(stepped).numpy()


def _reference_draws(seed: int, task: str, episode: int, steps: int):
    """The perturbation stream of the builder's episode, drawn independently: per step (start,
    noise (4,), uniform (4,))."""
    rng = pretrain._rng(seed, task, episode, pretrain._STREAM_ACTIONS)
    return [(rng.random(), rng.normal(size=4), rng.uniform(-1.0, 1.0, size=4)) for _ in range(steps)]


def test_noisy_episode_acts_expert_plus_its_seeded_noise(source, monkeypatch):
    experts, stepped = _recorded_rollout(source, monkeypatch, random_episode=False)
    assert len(stepped) == 2  # 2 frames kept, stride 2: steps 0..2, two actions
    draws = _reference_draws(TINY["seed"], "reach", 5, len(stepped))
    want = np.clip(experts + TINY["action_noise"] * np.stack([d[1] for d in draws]), -1, 1).astype(np.float32)
    np.testing.assert_array_equal(stepped, want)
    assert np.abs(stepped - np.clip(experts, -1, 1)).max() > 0.05  # the noise really moves the actions


def test_random_action_episode_ignores_the_expert(source, monkeypatch):
    experts, stepped = _recorded_rollout(source, monkeypatch, random_episode=True)
    draws = _reference_draws(TINY["seed"], "reach", 5, len(stepped))
    np.testing.assert_array_equal(stepped, np.stack([d[2] for d in draws]).astype(np.float32))
    assert np.abs(stepped - experts).max() > 0.1


def test_random_episode_fraction_and_builder_seeds(source):
    """random_action_frac=0.5 marks about half of the episodes; a training episode starts from the
    builder's seed of the same episode, a held-out one from another."""
    flags = [source.is_random_episode("reach", k) for k in range(200)]
    assert 70 < sum(flags) < 130
    for frac, want in ((0.0, False), (1.0, True)):
        other = StreamingPretrainSource(StreamConfig(**{**TINY, "random_action_frac": frac}), device="cpu")
        assert {other.is_random_episode("reach", k) for k in range(50)} == {want}
    for k in range(3):
        assert source.episode_plan("reach", k).seed == pretrain._episode_seed(source.data_cfg.seed, "reach", k)
        assert source.episode_plan("reach", k, held_out=True).seed != source.episode_plan("reach", k).seed


# ------------------------------------------------------------------------------------------------
# Batches and the held-out set
# ------------------------------------------------------------------------------------------------
def test_batches_shuffle_a_pool_of_both_tasks_without_repeats(source):
    """The first pool (2 chunks: reach then lever-pull episodes 0-3) cut into batches of 6: two
    batches, 12 distinct samples of that pool, both tasks mixed into them."""
    fresh = StreamingPretrainSource(StreamConfig(**TINY), device="cpu")
    fresh._rollouts = source._rollouts  # share the built physics (episodes do not depend on their world)
    try:
        it = fresh.batches(6)
        got = torch.cat([next(it), next(it)])
    finally:
        fresh._rollouts = {}
    pool = torch.cat([source.rollout(0, [0, 1, 2, 3]), source.rollout(1, [0, 1, 2, 3])])
    match = (got[keys.POINT_CLOUD][:, None] == pool[keys.POINT_CLOUD][None]).flatten(2).all(-1)  # (12, 16)
    assert bool((match.sum(1) == 1).all())  # every batch row is one pool sample
    assert len(set(match.float().argmax(1).tolist())) == 12  # no sample twice
    assert set(got[keys.TASK_ID].tolist()) == {0, 1}


def test_held_out_is_fixed_and_independent_of_worlds(source):
    a = source.held_out(5)
    assert a.batch_size == torch.Size([5])
    assert a[keys.TASK_ID].tolist() == [0, 0, 1, 1, 0]  # episode j is task j % 2, 2 samples each
    b = source.held_out(5)
    assert (a == b).all()
    other = StreamingPretrainSource(StreamConfig(**{**TINY, "worlds": 3}), device="cpu")
    try:
        c = other.held_out(5)
    finally:
        other.close()
    assert (a == c).all()
    train = source.rollout(0, [0])  # training episode 0 of reach: other states, other views
    assert not torch.equal(train[keys.VIEWS, keys.EXTRINSICS], a[:2][keys.VIEWS, keys.EXTRINSICS])


# ------------------------------------------------------------------------------------------------
# Config, recipe hook, prefetcher
# ------------------------------------------------------------------------------------------------
def test_bad_config_is_named():
    with pytest.raises(ValueError, match=r"unknown stream config fields \['wrolds'\].*'worlds'"):
        StreamConfig.from_dict({"wrolds": 4})
    with pytest.raises(ValueError, match="random_action_frac must be a finite number in"):
        StreamConfig(tasks=("reach",), random_action_frac=1.5)
    with pytest.raises(ValueError, match="worlds must be an integer >= 1"):
        StreamConfig(tasks=("reach",), worlds=0)
    with pytest.raises(ValueError, match=r"data.source must be one of disk, stream; got 'dsik'"):
        PretrainRunConfig.from_dict({"data": {"source": "dsik"}})
    assert PretrainRunConfig.from_dict({}).data.source == "disk"
    assert PretrainRunConfig.from_dict({"data": {"source": "stream"}}).data.source == "stream"
    cfg = {"data": {"source": "stream", "stream": {}}, "optim": {"batch_size": 4}, "teacher": {"cache_dir": "x"}}
    with pytest.raises(ValueError, match="teacher.cache_dir needs a data set on disk"):
        stream_training_data(cfg)


def test_stream_data_serves_the_trainer(source):
    data = StreamData(source, 4, prefetch=0, epoch_batches=3)
    assert len(data) == 12
    batch = data.get_batch(torch.arange(4))
    assert batch.batch_size == torch.Size([4]) and keys.POINT_CLOUD in batch.keys()
    with pytest.raises(ValueError, match="batches of 4 samples, 3 were asked for"):
        data.get_batch(torch.arange(3))


def test_held_out_while_the_producer_runs(source):
    """held_out() from the training thread while the background producer rolls out chunks on the
    same physics: the same set as computed alone, and the stream goes on."""
    want = source.held_out(5)
    data = StreamData(source, 4, prefetch=1)
    try:
        data.get_batch(torch.arange(4))
        source._held_out = None  # recompute it now, beside the producer
        got = data.held_out(5)
        assert data.get_batch(torch.arange(4)).batch_size == torch.Size([4])
    finally:
        data.prefetcher.close()
    assert (got == want).all()


def test_stream_groups_each_batch_in_the_producer_thread(source):
    """``StreamData.set_group``: the grouping runs where the batch is made (the producer thread),
    and its indices are those of the batch's own cloud."""
    from clar_rl.ops import patch_indices

    threads = []

    def group(batch):
        threads.append(threading.current_thread().name)
        center, idx = patch_indices(batch[keys.POINT_CLOUD].float(), 8, 8)
        batch.set(keys.PATCH_CENTER_INDEX, center)
        batch.set(keys.PATCH_INDEX, idx)
        return batch

    data = StreamData(source, 4, prefetch=1)
    data.set_group(group)
    try:
        batch = data.get_batch(torch.arange(4))
        with pytest.raises(RuntimeError, match="before the first batch"):
            data.set_group(None)
    finally:
        data.prefetcher.close()
    assert threads and set(threads) == {"clar-stream-producer"}
    center, idx = patch_indices(batch[keys.POINT_CLOUD].float(), 8, 8)
    assert torch.equal(batch[keys.PATCH_CENTER_INDEX], center) and torch.equal(batch[keys.PATCH_INDEX], idx)


def test_prepare_keeps_producer_grouping_unless_it_subsamples():
    """The trainer's batch preparation groups a batch that arrives without indices, keeps the
    indices of one that arrives grouped, and regroups one whose cloud it subsamples."""
    calls = []

    class Grouper:
        def add_group_indices(self, batch):
            calls.append(batch[keys.POINT_CLOUD].shape[-2])
            batch.set(keys.PATCH_CENTER_INDEX, torch.zeros(2, 4, dtype=torch.long))
            batch.set(keys.PATCH_INDEX, torch.zeros(2, 4, 8, dtype=torch.long))
            return batch

    def batch(n, grouped):
        td = TensorDict({keys.POINT_CLOUD: torch.randn(2, n, 3)}, batch_size=[2])
        if grouped:
            td.set(keys.PATCH_CENTER_INDEX, torch.ones(2, 4, dtype=torch.long))
            td.set(keys.PATCH_INDEX, torch.ones(2, 4, 8, dtype=torch.long))
        return td

    cfg = _compose(["data.num_points=64"])
    prepare = pretrain_run.make_prepare_batch(PretrainRunConfig.from_dict(cfg), torch.device("cpu"), Grouper())
    assert prepare(batch(64, grouped=False))[keys.PATCH_CENTER_INDEX].eq(0).all() and calls == [64]
    assert prepare(batch(64, grouped=True))[keys.PATCH_CENTER_INDEX].eq(1).all() and calls == [64]
    assert prepare(batch(96, grouped=True))[keys.PATCH_CENTER_INDEX].eq(0).all() and calls == [64, 64]


def _wait(cond, timeout=20.0):
    end = time.monotonic() + timeout
    while not cond() and time.monotonic() < end:
        time.sleep(0.01)
    return cond()


def test_prefetch_keeps_order_and_stays_bounded():
    made = []

    def produce():
        for i in range(10):
            made.append(i)
            yield i

    q = PrefetchQueue(produce, maxsize=3)
    assert _wait(lambda: q.qsize() == 3)
    time.sleep(0.1)  # a producer that ignored the bound would run on: it may hold one more item
    assert len(made) <= 4
    assert list(q) == list(range(10))  # everything, in order, then StopIteration
    assert q.produced == q.consumed == 10
    assert _wait(lambda: not q.alive)


def test_prefetch_raises_the_producers_error_after_its_items():
    def produce():
        yield 1
        yield 2
        raise KeyError("boom in the producer")

    q = PrefetchQueue(produce, maxsize=1)
    assert q.get() == 1 and q.get() == 2
    with pytest.raises(KeyError, match="boom in the producer"):
        q.get()
    with pytest.raises(StopIteration):
        q.get()


def test_prefetch_close_stops_an_endless_producer():
    def produce():
        i = 0
        while True:
            yield i
            i += 1

    q = PrefetchQueue(produce, maxsize=2)
    assert q.get() == 0
    q.close()
    assert not q.alive
    with pytest.raises(ValueError, match="maxsize must be >= 1"):
        PrefetchQueue(produce, maxsize=0)



# ------------------------------------------------------------------------------------------------
# The pre-training run (clar_rl.stages.pretrain._run, recipes/pretrain.py) on a stream
# ------------------------------------------------------------------------------------------------
RECIPES = Path(__file__).resolve().parents[1] / "recipes"


def _compose(overrides):
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(RECIPES / "config"), version_base=None):
        return compose("pretrain", overrides=overrides, return_hydra_config=False)


def test_recipe_config_reaches_the_stream():
    """``data.source=stream`` overrides arrive in the source's config; unset fields keep the
    StreamConfig defaults, the stream's points default to ``data.num_points``."""
    cfg = _compose(["data.source=stream", "data.stream.tasks=[reach]", "data.stream.worlds=2", "data.num_points=32",
                    "data.stream.prefetch=0", "data.stream.device=cpu", "optim.batch_size=4",
                    "data.stream.camera={radius:[1.1,1.2]}"])
    data, tasks = pretrain_run.build_data(PretrainRunConfig.from_dict(cfg))
    try:
        assert isinstance(data, StreamData) and data.prefetcher is None and data.batch_size == 4
        got = data.source.cfg
        assert got.tasks == ("reach",) and got.worlds == 2 and got.num_points == 32
        assert got.camera.radius == (1.1, 1.2) and got.camera.elevation_deg == (20.0, 60.0)
        assert got.steps_per_episode == StreamConfig().steps_per_episode
        assert [t["name"] for t in tasks] == ["reach"] and tasks[0]["descriptions"]
    finally:
        data.close()


def test_recipe_trains_clar_on_prefetched_stream_batches(source, tmp_path):
    """Two CLAR steps (tiny model) on batches made by the background producer: the stream's
    samples are what the objective consumes, every loss finite."""
    made = []

    def data_builder(cfg):
        made.append(StreamData(source, int(cfg.optim.batch_size), prefetch=1))
        return made[-1], source.task_records()

    cfg = _compose(["data.source=stream", "model=tiny", "teacher.text=none", "data.num_points=64", f"run_dir={tmp_path}",
                    "optim.total_steps=2", "optim.warmup_steps=1", "optim.batch_size=4", "progress=false", "device=cpu"])
    try:
        res = pretrain_run.run(cfg, data_builder=data_builder)
    finally:
        made[-1].prefetcher.close()
    assert res.step == 2 and not res.interrupted
    assert made[-1].prefetcher.consumed == 2
    assert made[-1]._group is not None  # the run handed its grouping to the producer thread
    assert all(math.isfinite(v) for k, v in res.last.items() if k.startswith("loss"))
    # Resumed, the trainer moves a new stream past the episodes the first run can have rendered.
    starts = []
    fresh = StreamingPretrainSource(StreamConfig(**TINY), device="cpu")
    fresh.start_at = lambda episode, _orig=fresh.start_at: (starts.append(episode), _orig(episode))[1]

    def resumed_builder(cfg):
        made.append(StreamData(fresh, int(cfg.optim.batch_size), prefetch=0))
        return made[-1], fresh.task_records()

    cfg["resume"], cfg["optim"]["total_steps"] = True, 3
    cfg["resume_allow_changes"] = ["optim.total_steps"]
    try:
        res = pretrain_run.run(cfg, data_builder=resumed_builder)
    finally:
        fresh.close()
    assert res.step == 3 and res.resumed_from == 2
    assert starts == [(2 + 0 + 1) * 4 + (TINY["mix_chunks"] + 1) * TINY["worlds"]]


def _counting_source(monkeypatch, rendered):
    """A TINY source whose rollouts are stand-ins (no physics): each records (task, episodes) in
    ``rendered`` and returns 2 samples per episode tagged with the episode index."""
    from tensordict import TensorDict

    src = StreamingPretrainSource(StreamConfig(**TINY), device="cpu")

    def rollout(task_id, episodes, held_out=False):
        rendered.append((task_id, list(episodes)))
        ks = torch.tensor(episodes).repeat_interleave(2)
        return TensorDict({"episode": ks}, batch_size=[len(ks)])

    monkeypatch.setattr(src, "rollout", rollout)
    return src


def test_resumed_stream_renders_episodes_the_run_before_never_did(monkeypatch):
    """A run resumed at step n (``StreamData.resume_at``, called by the trainer) renders only
    training episodes above every one the first n steps rendered, prefetched and pooled ones too;
    a fresh run (step 0) numbers episodes from 0 as before."""
    first, second = [], []
    data = StreamData(_counting_source(monkeypatch, first), 4, prefetch=2)
    assert data.resume_at(0) == 0
    for _ in range(5):
        data.get_batch(torch.arange(4))
    assert _wait(lambda: data.prefetcher.qsize() == 2)  # the producer is as far ahead as it goes
    data.prefetcher.close()
    assert min(min(ks) for _, ks in first) == 0
    seen = max(max(ks) for _, ks in first)
    resumed = StreamData(_counting_source(monkeypatch, second), 4, prefetch=0)
    start = resumed.resume_at(5)
    got = resumed.get_batch(torch.arange(4))
    assert start > seen and min(min(ks) for _, ks in second) == start
    assert bool((got["episode"] >= start).all())
    with pytest.raises(RuntimeError, match="before the first batch"):
        resumed.resume_at(6)
    with pytest.raises(RuntimeError, match="before the first chunk"):
        resumed.source.start_at(0)
    with pytest.raises(ValueError, match="integer >= 0"):
        StreamingPretrainSource(StreamConfig(**TINY), device="cpu").start_at(-1)
