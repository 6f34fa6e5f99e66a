"""The pre-training builder's physics backends (``build_pretrain_dataset(backend=cpu|warp|auto)``).

* cpu: bit-identical to the builder before the switch (one ``MetaWorldEnv`` per world, stepped one
  by one), whose rollout code is kept here, verbatim, as the reference;
* warp on Warp's CPU device: a tiny build of two ported tasks whose reset frames match the cpu
  build's (same seeds, same cameras), that resumes bit for bit, whose samples do not depend on the
  shard layout (an episode re-run in another shard, as another world, with other companions);
* the config: backend recorded (resolved), mismatch on resume, unported tasks, bad values, auto.

Tiny sizes (32 px, 128-256 points, <= 10 frames): about a minute on 2 CPU cores.
"""

from __future__ import annotations


import numpy as np
import pytest
import torch
from tensordict import TensorDict

import clar_rl.data._pretrain as pretrain
from clar_rl.core import keys
from clar_rl.data import PretrainDataConfig, PretrainDataset, build_pretrain_dataset
from clar_rl.storage.manifest import MANIFEST_NAME, read_manifest

RUNTIME = dict(device="cpu", num_envs=2, num_threads=1, progress=False)

# 2 tasks x 3 episodes x 3 frames = 18 samples in shards of 7: with num_envs=2 a task's episodes
# run in chunks of 2 and 1, a shard spans both tasks and episodes are split over two shards.
CPU_SMALL = dict(
    tasks=("reach", "pick-place"), episodes_per_task=3, steps_per_episode=9, frame_stride=3, num_views=2,
    image_size=32, num_points=128, perturb_prob=0.3, perturb_steps=2, shard_size=7, seed=3,
)
# two ported tasks x 2 episodes x 10 frames = 40 samples in shards of 15: shard 0 holds reach's
# episode 0 and half of episode 1, shard 1 the rest of it (a chunk of 1 in a 2-world env) and
# lever-pull's episode 0, shard 2 lever-pull's episode 1.
WARP_SMALL = dict(
    tasks=("reach", "lever-pull"), episodes_per_task=2, steps_per_episode=10, frame_stride=1, num_views=2,
    image_size=32, num_points=256, perturb_prob=0.3, perturb_steps=2, shard_size=15, seed=5,
)


def _tensors(td: TensorDict) -> dict:
    return {k: v for k, v in td.items(include_nested=True, leaves_only=True)}


def _assert_same(a: TensorDict, b: TensorDict) -> None:
    ta, tb = _tensors(a), _tensors(b)
    assert ta.keys() == tb.keys()
    for k in ta:
        assert torch.equal(ta[k], tb[k]), k


# ------------------------------------------------------------------------------------------------
# Reference: the builder's rollout before the backend switch (commit 360b9be), verbatim but for
# the scene set-up, which the switch left unchanged (pretrain.random_view_scene), and its output:
# (shard rows, their samples), as _rollout_chunk returns them.
# ------------------------------------------------------------------------------------------------
class _OldTaskWorkers:
    """The envs, expert and render scene of the task being rolled out (rebuilt when the task changes)."""

    def __init__(self, cfg, device: str, max_envs: int) -> None:
        self.cfg, self.device, self.max_envs = cfg, device, max_envs
        self.task = None
        self.envs: list = []
        self.expert = None
        self.scene = None
        self.workspace: dict = {}

    def use(self, task: str, n: int):
        # the scene set-up is unchanged by the switch: the builder's own function
        from clar_rl.envs import make_metaworld_env
        from clar_rl.envs.experts import ScriptedExpert
        from clar_rl.envs import workspace_for_task

        if task != self.task:
            self.close()
            self.task = task
            self.expert = ScriptedExpert(task)
            self.workspace = workspace_for_task(task)
            self.scene, self.slots = pretrain.random_view_scene(
                self.cfg, task, min(n, self.max_envs), self.device
            )
        while len(self.envs) < n:
            # max_steps=200: one env serves many episodes of any length <= 200
            self.envs.append(make_metaworld_env(task, seed=0, max_steps=200))
        return self.envs[:n]

    def close(self) -> None:
        for env in self.envs:
            env.close()
        self.envs, self.scene, self.expert, self.task = [], None, None, None


@torch.no_grad()
def _old_rollout_chunk(cfg, t, task, episodes, workers, pbar) -> list:
    from clar_rl.data._pretrain import (
        _STREAM_ACTIONS, _STREAM_CAMERAS, _STREAM_ENV, _fuse_samples, _perturbed_actions, _render_views, _rng,
        _task_word, sample_cameras,
    )

    n = len(episodes)
    envs = workers.use(task, n)
    tds = []
    for env, (e, _) in zip(envs, episodes):
        env.set_seed(int(np.random.SeedSequence([cfg.seed, _task_word(task), e, _STREAM_ENV]).generate_state(1)[0]))
        tds.append(env.reset())
    action_rngs = [_rng(cfg.seed, task, e, _STREAM_ACTIONS) for e, _ in episodes]
    bursts, out = [0] * n, []
    last_frame = max(max(frames) for _, frames in episodes)
    t_max = last_frame * cfg.frame_stride
    for step in range(t_max + 1):
        if step % cfg.frame_stride == 0:
            f = step // cfg.frame_stride
            rows = [(i, frames[f]) for i, (_, frames) in enumerate(episodes) if f in frames]
            if rows:
                rs = torch.stack([td[keys.RENDER_STATE] for td in tds])
                cam_pos, cam_mat = zip(*(sample_cameras(_rng(cfg.seed, task, e, f, _STREAM_CAMERAS), cfg.num_views, cfg.camera) for e, _ in episodes))
                rs[keys.CAM_XPOS][:, workers.slots] = torch.stack(cam_pos)
                rs[keys.CAM_XMAT][:, workers.slots] = torch.stack(cam_mat)
                views = _render_views(workers, rs)
                which = torch.tensor([i for i, _ in rows], device=views[keys.DEPTH].device)
                views = {k: v[which] for k, v in views.items()}
                pts, cols, nvalid = _fuse_samples(cfg, workers, views)
                m = len(rows)
                out.append(([r for _, r in rows], TensorDict({
                    keys.POINT_CLOUD: pts.cpu(), "point_cloud_colors": cols.cpu(), keys.POINT_CLOUD_NUM_VALID: nvalid.cpu(),
                    keys.TASK_ID: torch.full((m,), t), keys.VIEWS: TensorDict({k: v.cpu() for k, v in views.items()}, [m])}, [m])))
        if step == t_max:
            return [r for rows, _ in out for r in rows], torch.cat([samples for _, samples in out])
        states = np.stack([td[keys.STATE].numpy() for td in tds])
        actions = _perturbed_actions(cfg, workers.expert.act(states), action_rngs, bursts)
        for i, env in enumerate(envs):
            tds[i].set("action", torch.from_numpy(actions[i]))
            tds[i] = env.step(tds[i])["next"]


def test_cpu_path_is_bit_identical_to_the_per_env_builder(tmp_path, monkeypatch):
    """Every shard of a cpu build equals, bit for bit, the shard the old builder computes (one
    MetaWorldEnv per world, stepped one by one), over chunks of 2 and 1 episodes and split episodes."""
    summary = build_pretrain_dataset(tmp_path / "new", **CPU_SMALL, **RUNTIME)
    assert summary.backend == "cpu" and summary.shards == 3
    cfg = PretrainDataConfig(**CPU_SMALL)
    new = PretrainDataset(tmp_path / "new")
    monkeypatch.setattr(pretrain, "_rollout_chunk", _old_rollout_chunk)
    workers = _OldTaskWorkers(cfg, "cpu", RUNTIME["num_envs"])
    try:
        for index in range(cfg.num_shards):
            start = index * cfg.shard_size
            stop = min(start + cfg.shard_size, cfg.num_samples)
            ref = pretrain._generate_shard(cfg, index, workers, RUNTIME["num_envs"])
            _assert_same(new[start:stop], ref)
    finally:
        workers.close()
    assert int(new[:][keys.POINT_CLOUD_NUM_VALID].min()) > 0  # real clouds, not zeros on both sides


# ------------------------------------------------------------------------------------------------
# Warp on Warp's CPU device
# ------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def builds(tmp_path_factory):
    root = tmp_path_factory.mktemp("backends")
    out = {"root": root}
    out["cpu_summary"] = build_pretrain_dataset(root / "cpu", **WARP_SMALL, **RUNTIME, backend="cpu")
    out["warp_summary"] = build_pretrain_dataset(root / "warp", **WARP_SMALL, **RUNTIME, backend="warp")
    out["cpu"], out["warp"] = root / "cpu", root / "warp"
    return out


def test_warp_build_records_its_backend(builds):
    s = builds["warp_summary"]
    assert (s.backend, s.samples, s.shards, s.complete) == ("warp", 40, 3, True)
    assert "| physics backend | warp |" in s.table()
    assert read_manifest(builds["warp"])["config"]["backend"] == "warp"
    assert read_manifest(builds["cpu"])["config"]["backend"] == "cpu"
    ds = PretrainDataset(builds["warp"])
    assert ds.verify() == [] and PretrainDataConfig.from_dict(ds.config).backend == "warp"


def test_warp_reset_frames_match_the_cpu_build(builds):
    """Frame 0 of each episode: same seeds (set_world_seeds) and cameras on both backends, so the
    views agree up to the warp env's float32 poses / fast hand reset: depth within 1e-4 m (measured
    <= 5e-6 m), rgb on >= 99 % of the pixels (measured 100 %), the same cameras exactly, and the
    clouds (FPS may pick other points among near-identical ones) within 0.2 mm symmetric mean
    nearest-neighbour distance (measured <= 0.053 mm) and 1 mm Hausdorff (measured <= 0.49 mm).
    Later frames drift apart (float32 vs float64 physics)."""
    w, c = PretrainDataset(builds["warp"]), PretrainDataset(builds["cpu"])
    fpe = PretrainDataConfig(**WARP_SMALL).frames_per_episode
    firsts = list(range(0, len(w), fpe))
    a, b = w[firsts], c[firsts]
    assert torch.equal(a[keys.VIEWS, keys.EXTRINSICS], b[keys.VIEWS, keys.EXTRINSICS])
    assert torch.equal(a[keys.VIEWS, keys.INTRINSICS], b[keys.VIEWS, keys.INTRINSICS])
    assert torch.equal(a[keys.TASK_ID], b[keys.TASK_ID])
    depth = (a[keys.VIEWS, keys.DEPTH] - b[keys.VIEWS, keys.DEPTH]).abs()
    assert float(depth.max()) < 1e-4, float(depth.max())
    rgb_same = (a[keys.VIEWS, keys.RGB] == b[keys.VIEWS, keys.RGB]).all(-1).float().mean()
    assert float(rgb_same) >= 0.99
    for i in range(len(firsts)):
        d = torch.cdist(a[keys.POINT_CLOUD][i].double(), b[keys.POINT_CLOUD][i].double())
        near_ab, near_ba = d.min(1).values, d.min(0).values
        assert 0.5 * float(near_ab.mean() + near_ba.mean()) < 2e-4, i
        assert max(float(near_ab.max()), float(near_ba.max())) < 1e-3, i
    # the later frames are real rollouts, different from the reset frame
    last = w[[f + fpe - 1 for f in firsts]]
    assert not torch.equal(last[keys.VIEWS, keys.DEPTH], a[keys.VIEWS, keys.DEPTH])


def test_warp_resume_equals_uninterrupted(builds, tmp_path):
    first = build_pretrain_dataset(tmp_path, **WARP_SMALL, **RUNTIME, backend="warp", max_shards=1)
    assert (first.shards_built, first.complete) == (1, False)
    rest = build_pretrain_dataset(tmp_path, **WARP_SMALL, **RUNTIME, backend="warp")
    assert (rest.shards_built, rest.shards_skipped, rest.complete) == (2, 1, True)
    _assert_same(PretrainDataset(builds["warp"])[:], PretrainDataset(tmp_path)[:])
    ma, mb = read_manifest(builds["warp"]), read_manifest(tmp_path)
    assert [r["content_sha256"] for r in ma["shards"]] == [r["content_sha256"] for r in mb["shards"]]


def test_warp_samples_do_not_depend_on_the_shard_layout(builds, tmp_path):
    """With one shard, reach's episode 1 runs once, as world 1 beside episode 0; with shards of 15
    its last frames come from a re-run in shard 1, as world 0 of a chunk of 1 (world 1 shadowing
    it), after other episodes ran in that env. Same samples bit for bit: an episode is a function
    of its seed and actions alone on the warp backend too."""
    build_pretrain_dataset(tmp_path, **{**WARP_SMALL, "shard_size": 40}, **RUNTIME, backend="warp")
    _assert_same(PretrainDataset(builds["warp"])[:], PretrainDataset(tmp_path)[:])


def test_warp_episode_does_not_depend_on_the_previous_one_or_its_world():
    """MetaWorldWarpEnv: the same seeds and actions give the same states bit for bit, whatever the
    worlds ran before (cvel/cdof_dot are reset with each world) and whichever world index runs them."""
    from clar_rl.envs.warp import MetaWorldWarpEnv

    env = MetaWorldWarpEnv("reach", 2, device="cpu", reset_workers=0)
    actions = {s: torch.rand(6, 4, generator=torch.Generator().manual_seed(s)) * 2 - 1 for s in (7, 8, 9)}

    def run(seeds):
        env.set_world_seeds(seeds)
        states = [env.reset()[keys.STATE]]
        for t in range(6):
            a = torch.stack([actions[s][t] for s in seeds])
            states.append(env.step(TensorDict({"action": a}, batch_size=[2]))["next", keys.STATE])
        return torch.stack(states)

    try:
        first = run([7, 8])
        assert torch.equal(run([7, 8]), first)  # after an episode of 6 steps in both worlds
        assert torch.equal(run([8, 9])[:, 0], first[:, 1])  # other world, other companion
        assert not torch.equal(first[-1, 0], first[0, 0])
    finally:
        env.close()


# ------------------------------------------------------------------------------------------------
# Config: backend choice, mismatch, errors
# ------------------------------------------------------------------------------------------------
def test_resume_with_another_backend_names_both(builds):
    with pytest.raises(ValueError, match=r"backend: stored 'cpu', requested 'warp'"):
        build_pretrain_dataset(builds["cpu"], **WARP_SMALL, **RUNTIME, backend="warp")
    with pytest.raises(ValueError, match=r"(?s)backend: stored 'warp', requested 'cpu'.*'auto' resolved to 'cpu'"):
        build_pretrain_dataset(builds["warp"], **WARP_SMALL, **RUNTIME, backend="auto")
    assert read_manifest(builds["warp"])["complete"]  # refused before touching anything


def test_auto_picks_cpu_on_a_cpu_render_device(builds, tmp_path):
    s = build_pretrain_dataset(tmp_path, **WARP_SMALL, **RUNTIME, backend="auto", max_shards=1)
    assert s.backend == "cpu" and read_manifest(tmp_path)["config"]["backend"] == "cpu"
    _assert_same(PretrainDataset(tmp_path, allow_incomplete=True)[:], PretrainDataset(builds["cpu"])[:15])
    # auto resolves on the device string and the task list (no GPU needed to ask)
    cfg = PretrainDataConfig(**WARP_SMALL, backend="auto")
    assert cfg.resolved("cpu").backend == "cpu" and cfg.resolved("cuda:0").backend == "warp"
    assert cfg.backend == "auto" and PretrainDataConfig(**WARP_SMALL).backend == "auto"  # the one default
    assert PretrainDataConfig(**WARP_SMALL).resolved("cpu").backend == "cpu"


def test_warp_with_an_unported_task_names_it(monkeypatch, tmp_path):
    import clar_rl.envs.warp._tasks as wt

    monkeypatch.delitem(wt.WARP_TASKS, "lever-pull")  # as if lever-pull were not ported
    with pytest.raises(ValueError, match="lever-pull.*not ported.*ported: reach"):
        build_pretrain_dataset(tmp_path, **WARP_SMALL, **RUNTIME, backend="warp")
    assert not (tmp_path / MANIFEST_NAME).exists()
    # auto takes warp only where EVERY task is ported
    assert PretrainDataConfig(**WARP_SMALL, backend="auto").resolved("cuda:0").backend == "cpu"
    assert PretrainDataConfig(**{**WARP_SMALL, "tasks": ("reach",)}, backend="auto").resolved("cuda:0").backend == "warp"


def test_bad_backend_lists_the_choices(tmp_path):
    with pytest.raises(ValueError, match=r"backend must be one of \('cpu', 'warp', 'auto'\), got 'gpu'"):
        PretrainDataConfig(**WARP_SMALL, backend="gpu")
    with pytest.raises(ValueError, match=r"one of \('cpu', 'warp', 'auto'\)"):
        build_pretrain_dataset(tmp_path, **WARP_SMALL, **RUNTIME, backend="mujoco")


def _warp_sees_a_gpu() -> bool:
    try:
        from clar_rl.envs import default_render_device

        return default_render_device().startswith("cuda")
    except Exception:  # noqa: BLE001 - no Warp / no driver: no GPU
        return False


@pytest.mark.skipif(not _warp_sees_a_gpu(), reason="needs a GPU that Warp sees")
def test_auto_on_a_gpu_runs_warp_and_reproduces_itself(tmp_path):
    """On CUDA: auto picks warp for ported tasks, and a resumed build and another shard layout give
    the uninterrupted build's samples bit for bit (mujoco-warp's CUDA kernels deterministic)."""
    gpu = {**RUNTIME, "device": "cuda"}
    a = build_pretrain_dataset(tmp_path / "a", **WARP_SMALL, **gpu, backend="auto")
    assert a.backend == "warp"
    build_pretrain_dataset(tmp_path / "b", **WARP_SMALL, **gpu, backend="auto", max_shards=1)
    build_pretrain_dataset(tmp_path / "b", **WARP_SMALL, **gpu, backend="auto")
    build_pretrain_dataset(tmp_path / "c", **{**WARP_SMALL, "shard_size": 40}, **gpu, backend="auto")
    ref = PretrainDataset(tmp_path / "a")[:]
    _assert_same(ref, PretrainDataset(tmp_path / "b")[:])
    _assert_same(ref, PretrainDataset(tmp_path / "c")[:])


