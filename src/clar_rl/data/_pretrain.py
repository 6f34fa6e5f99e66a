"""Multi-view pre-training data from MetaWorld: the builder.

The paper pre-trains on RH20T + RLBench, neither reachable here, so the builder makes the same kind
of data from MetaWorld: calibrated multi-view RGB-D of manipulation, fused into one world-frame cloud
per sample (:mod:`clar_rl.data.rh20t` converts real RH20T scenes to the same format). Sample format
and on-disk layout: :mod:`clar_rl.data._shards`; the config: :mod:`clar_rl.data._pretrain_config`.

Sample ``g`` is frame ``f`` of episode ``e`` of task ``t``, task-major::

    g = (t * episodes_per_task + e) * frames_per_episode + f,  frame f = env step f * frame_stride

and shard ``k`` holds samples ``[k * shard_size, (k + 1) * shard_size)``. Every random draw of a
sample comes from a generator seeded by ``(seed, task name, episode[, frame])`` alone (initial state,
action noise and random-action bursts per episode; camera poses per sample), so a shard depends only
on the config and its index: a resumed build equals an uninterrupted one, bit for bit on the same
device (render devices may differ in the last bits of depth; on CUDA mujoco-warp's kernels are not
checked to be deterministic).

Episodes run in :class:`clar_rl.rollout.TaskPool` (``render=False``), its expert acting, on the
physics ``backend`` (``cpu``: C MuJoCo; ``warp``: batched mujoco-warp on the render device; ``auto``:
warp on a GPU when every task is ported). Both backends start the same per-episode seeds but drift
apart (float32 vs float64), so the backend that ran is part of the config. The views of all worlds
of a batch are rendered by ONE :class:`~clar_rl.envs.WarpScene` call per kept step from the pool's
``render_state``, its camera slots posed as randomised look-at cameras.

The streaming source (:mod:`clar_rl.data._stream`) runs :func:`render_episodes` too, so the two
cannot drift apart.
"""

from __future__ import annotations

import copy
import os
import zlib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

from clar_rl.core import keys
from clar_rl.data._pretrain_config import BuildSummary, CameraRandomization, PretrainBuildConfig, PretrainDataConfig
from clar_rl.data._shards import ShardedDatasetWriter
from clar_rl.ops import depth_to_cloud, look_at
from clar_rl.storage.store import ArtifactMismatch

if TYPE_CHECKING:
    from clar_rl.rollout import TaskPool

# Streams of the per-sample random generators (SeedSequence entropy words).
_STREAM_ENV = 1
_STREAM_ACTIONS = 2
_STREAM_CAMERAS = 3


def sample_cameras(rng: np.random.Generator, num_views: int, camera: CameraRandomization) -> tuple[torch.Tensor, torch.Tensor]:
    """``num_views`` look-at camera poses: cam_xpos (V, 3) float32 world metres, cam_xmat (V, 3, 3)
    float32 world-from-camera (columns: camera x right, y up, z backward)."""
    u = rng.random((num_views, 6))  # one fixed-size draw per sample: the stream never depends on branches
    az = np.deg2rad(camera.azimuth_deg[0] + u[:, 0] * (camera.azimuth_deg[1] - camera.azimuth_deg[0]))
    el = np.deg2rad(camera.elevation_deg[0] + u[:, 1] * (camera.elevation_deg[1] - camera.elevation_deg[0]))
    r = camera.radius[0] + u[:, 2] * (camera.radius[1] - camera.radius[0])
    centre = np.asarray(camera.target, dtype=np.float64)
    target = centre + (2.0 * u[:, 3:6] - 1.0) * camera.target_jitter
    offset = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=-1) * r[:, None]
    eye = centre + offset
    xmat = look_at(torch.from_numpy(eye), torch.from_numpy(target))
    return torch.from_numpy(eye).float(), xmat.float()


def _task_word(task: str) -> int:
    # seeds are keyed by the task NAME: a task's samples do not change with the task list
    return zlib.crc32(task.encode())


def _rng(seed: int, task: str, *words: int) -> np.random.Generator:
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence([seed, _task_word(task), *words])))


def _episode_seed(seed: int, task: str, *episode: int) -> int:
    """The env seed of the episode of ``task`` that the words ``episode`` name (its initial state), the
    same on both backends."""
    return int(np.random.SeedSequence([seed, _task_word(task), *episode, _STREAM_ENV]).generate_state(1)[0])


def random_view_scene(cfg: PretrainDataConfig, task: str, nworld: int, device: str | None):
    """The render scene of ``task``'s random views: ``(scene, slots)``. The first
    ``cfg.num_views`` camera slots (``slots``) of a copy of the task's model are the random cameras:
    their poses are overwritten in every ``render_state``, their fovy here."""
    from clar_rl.envs import WarpScene, task_model
    from clar_rl.envs.sites import model_source, register_model_source

    model = copy.deepcopy(task_model(task))
    register_model_source(model, model_source(task_model(task)))  # the copy draws its sites too
    names = [model.camera(i).name for i in range(model.ncam)]
    if cfg.num_views > model.ncam:
        raise ValueError(f"num_views={cfg.num_views} exceeds the {model.ncam} camera slots of {task!r}")
    fovy = cfg.camera.fovy_deg
    if fovy is None:
        fovy = float(model.cam_fovy[names.index("corner")]) if "corner" in names else 45.0
    slots = list(range(cfg.num_views))
    for i in slots:
        model.cam_fovy[i] = fovy
        model.cam_sensorsize[i] = 0.0
        model.cam_projection[i] = 0  # perspective
    scene = WarpScene(model, [names[i] for i in slots], cfg.image_size, cfg.image_size, device=device, nworld=nworld,
                      sitegroup=cfg.sitegroup)
    return scene, slots


class _TaskRollouts:
    """The pools (one per number of worlds, ``render=False``) and random-view scene of the task being
    rolled out, rebuilt when the task changes. On cpu a chunk of ``n`` episodes runs in a pool of
    exactly ``n`` slots; on warp in one of ``max(n, min(max_envs, episodes_per_task))`` worlds, those
    past ``n`` shadowing world ``n-1`` (same seed and actions, rows dropped)."""

    def __init__(self, cfg: PretrainDataConfig, device: str, max_envs: int) -> None:
        self.cfg, self.device, self.max_envs = cfg, device, max_envs
        self.task: str | None = None
        self.pools: dict[int, TaskPool] = {}  # number of worlds -> pool of self.task
        self.scene, self.slots, self.workspace = None, [], {}

    def use(self, task: str, n: int) -> TaskPool:
        """The pool of ``task`` for a chunk of ``n`` episodes (``task`` made current: pools, scene)."""
        from clar_rl.envs import workspace_for_task
        from clar_rl.rollout import TaskPool

        if task != self.task:
            self.close()
            self.task, self.workspace = task, workspace_for_task(task)
            self.scene, self.slots = random_view_scene(self.cfg, task, min(n, self.max_envs), self.device)
        worlds = n if self.cfg.backend == "cpu" else max(n, min(self.max_envs, self.cfg.episodes_per_task))
        if worlds not in self.pools:
            # max_steps=200: one pool serves many episodes of any length <= 200; render_in_place=False:
            # the warp envs write the render_state rendered here
            self.pools[worlds] = TaskPool([task] * worlds, backend=self.cfg.backend, max_steps=200, device=self.device,
                                          render=False, render_in_place=False)
        return self.pools[worlds]

    def close(self) -> None:
        for pool in self.pools.values():
            pool.close()
        self.pools, self.scene, self.task = {}, None, None


def _perturbed_actions(cfg: PretrainDataConfig, expert_actions: np.ndarray, rngs: list, bursts: list[int],
                       random_episode: Sequence[bool] | None = None) -> np.ndarray:
    """Expert action + Gaussian noise, or a uniformly random action during a burst (per env, in place
    on ``bursts``) or throughout a random-action episode (``random_episode[i]``)."""
    out = np.empty_like(expert_actions)
    for i, rng in enumerate(rngs):
        # Draw the same numbers every step whatever the branch, so the stream stays aligned.
        start, noise, rand = rng.random(), rng.normal(size=4), rng.uniform(-1.0, 1.0, size=4)
        if bursts[i] == 0 and cfg.perturb_steps > 0 and start < cfg.perturb_prob:
            bursts[i] = cfg.perturb_steps
        if random_episode is not None and random_episode[i]:
            out[i] = rand
        elif bursts[i] > 0:
            out[i] = rand
            bursts[i] -= 1
        else:
            out[i] = expert_actions[i] + cfg.action_noise * noise
    return np.clip(out, -1.0, 1.0).astype(np.float32)


def _generate_shard(cfg: PretrainDataConfig, index: int, rollouts: _TaskRollouts, max_envs: int, pbar=None) -> TensorDict:
    """The samples of shard ``index`` (CPU tensordict), from fresh rollouts of the episodes it touches."""
    start = index * cfg.shard_size
    # task -> episode -> {frame: row in this shard}, in sample order (task-major)
    plan: dict[int, dict[int, dict[int, int]]] = {}
    for g in range(start, min(start + cfg.shard_size, cfg.num_samples)):
        t, e, f = cfg.locate(g)
        plan.setdefault(t, {}).setdefault(e, {})[f] = g - start
    rows, parts = [], []
    for t, by_episode in plan.items():
        episodes = list(by_episode.items())
        for c in range(0, len(episodes), max_envs):
            dst, samples = _rollout_chunk(cfg, t, cfg.tasks[t], episodes[c : c + max_envs], rollouts, pbar)
            rows += dst
            parts.append(samples)
    return torch.cat(parts)[torch.as_tensor(np.argsort(rows))]


def _render_views(rollouts: _TaskRollouts, render_state: TensorDictBase) -> dict[str, torch.Tensor]:
    """``{rgb, depth, intrinsics, extrinsics}`` (B, V, ...) of a batch of posed ``render_state``, one render."""
    out = rollouts.scene.render(render_state)
    cams = rollouts.scene.cameras
    return {k: torch.stack([out[c, k] for c in cams], dim=1) for k in (keys.RGB, keys.DEPTH, keys.INTRINSICS, keys.EXTRINSICS)}


def _fuse_samples(cfg: PretrainDataConfig, rollouts: _TaskRollouts, views: Mapping[str, torch.Tensor]):
    """The cloud of each sample (:func:`clar_rl.ops.depth_to_cloud`, the point-cloud transforms'
    steps) cropped to the task's workspace box."""
    ws = rollouts.workspace
    return depth_to_cloud(views[keys.DEPTH], views[keys.INTRINSICS], views[keys.EXTRINSICS], rgb=views[keys.RGB],
                          num_points=cfg.num_points, low=ws["low"], high=ws["high"], table_z=ws["table_z"],
                          max_depth=cfg.max_depth)


def sample_batch(task_id: int, views: Mapping[str, torch.Tensor], points: torch.Tensor, colors: torch.Tensor,
                 num_valid: torch.Tensor) -> TensorDict:
    """The samples of one render in the sample format (:mod:`clar_rl.data._shards`), on the render
    device: the one place the builder, the stream and the RH20T reader assemble a sample. ``views``:
    (B, V, ...) as :func:`_render_views` gives them; ``points, colors, num_valid``: the fields of a
    :func:`~clar_rl.ops.depth_to_cloud` cloud."""
    b, v = views[keys.DEPTH].shape[:2]
    return TensorDict({
        keys.POINT_CLOUD: points, keys.POINT_CLOUD_COLORS: colors, keys.POINT_CLOUD_NUM_VALID: num_valid,
        keys.VIEWS: TensorDict({k: views[k] for k in (keys.RGB, keys.DEPTH, keys.INTRINSICS, keys.EXTRINSICS)}, [b, v]),
        keys.TASK_ID: torch.full((b,), int(task_id), dtype=torch.int64, device=points.device),
    }, batch_size=[b])


@dataclass
class EpisodePlan:
    """One episode to roll out: ``seed`` (its initial state, the same on both backends), ``actions``
    (its :func:`_perturbed_actions` generator), ``cameras``: the frames kept (frame ``f``: after env
    step ``f * frame_stride``) -> the camera sets ``[(cam_xpos (V, 3), cam_xmat (V, 3, 3)), ...]`` to
    render each from, ``random_actions`` (every action uniformly random)."""

    seed: int
    actions: np.random.Generator
    cameras: Mapping[int, Sequence[tuple[torch.Tensor, torch.Tensor]]]
    random_actions: bool = False


@torch.no_grad()
def render_episodes(cfg: PretrainDataConfig, task_id: int, plans: Sequence[EpisodePlan], rollouts: _TaskRollouts,
                    last_frame: int, pbar: Any = None) -> tuple[list[tuple[int, int, int]], TensorDict]:
    """Roll out ``plans`` together (one chunk of task ``task_id``) up to ``last_frame`` in the pool of
    ``rollouts``, the pool's expert acting with perturbed actions; at every kept frame and camera set
    the worlds are rendered in ONE call. Returns ``(plan i, frame f, camera set j)`` of every sample
    and the samples (:func:`sample_batch`, on the render device) in that order."""
    task, n = cfg.tasks[task_id], len(plans)
    pool = rollouts.use(task, n)
    expert, shadow = pool.expert(), pool.num_slots - n  # the shadow worlds repeat episode n-1
    rngs, randoms, bursts = [p.actions for p in plans], [p.random_actions for p in plans], [0] * n
    order, parts = [], []

    def render(step: int) -> None:  # the frame of env step ``step``, where one is kept
        f = step // cfg.frame_stride
        rows = [i for i, p in enumerate(plans) if f in p.cameras]
        if step % cfg.frame_stride or not rows:
            return
        raw = pool.raw[task][:n]
        sets = [p.cameras.get(f, plans[rows[0]].cameras[f]) for p in plans]  # the rows dropped: any pose
        for j in range(len(sets[0])):
            rs = raw.get(keys.RENDER_STATE).clone()  # on the physics' device (warp: no host copy)
            dev = rs.get(keys.CAM_XPOS).device
            rs[keys.CAM_XPOS][:, rollouts.slots] = torch.stack([s[j][0] for s in sets]).to(dev)
            rs[keys.CAM_XMAT][:, rollouts.slots] = torch.stack([s[j][1] for s in sets]).to(dev)
            views = _render_views(rollouts, rs)
            which = torch.tensor(rows, device=views[keys.DEPTH].device)
            views = {k: v[which] for k, v in views.items()}
            parts.append(sample_batch(task_id, views, *_fuse_samples(cfg, rollouts, views)))
            order.extend((i, f, j) for i in rows)
            if pbar is not None:
                pbar.update(len(rows))

    def act(obs: TensorDictBase) -> TensorDictBase:
        a = expert(obs[:n]).get("action").cpu().numpy()
        a = torch.from_numpy(_perturbed_actions(cfg, a, rngs, bursts, randoms))
        return obs.set("action", torch.cat([a, a[-1:].expand(shadow, 4)]))

    seeds = [p.seed for p in plans] + [plans[-1].seed] * shadow
    t_max = last_frame * cfg.frame_stride
    if t_max:
        pool.rollout(act, seeds, t_max, on_step=lambda step, _: render(step))
    else:
        pool.reset(seeds)
    render(t_max)
    return order, torch.cat(parts)


def _rollout_chunk(cfg, t: int, task: str, episodes, rollouts: _TaskRollouts, pbar) -> tuple[list[int], TensorDict]:
    """The builder's chunk: ``episodes`` = ``[(episode, {frame: row of the shard})]`` rolled out, as
    (shard rows, their samples on the CPU); one camera set per sample, drawn from ``(seed, task,
    episode, frame)``."""
    plans = [EpisodePlan(_episode_seed(cfg.seed, task, e), _rng(cfg.seed, task, e, _STREAM_ACTIONS),
                         {f: [sample_cameras(_rng(cfg.seed, task, e, f, _STREAM_CAMERAS), cfg.num_views, cfg.camera)]
                          for f in frames})
             for e, frames in episodes]
    order, samples = render_episodes(cfg, t, plans, rollouts, max(max(frames) for _, frames in episodes), pbar)
    return [episodes[i][1][f] for i, f, _ in order], samples.cpu()


def build_pretrain_dataset(out_dir: str | os.PathLike, *, on_shard: Callable[[int, Path], None] | None = None,
                           **fields: Any) -> BuildSummary:
    """Build (or resume) a pre-training data set in ``out_dir``: ``run_pretrain_build(PretrainBuildConfig.from_dict(
    {"out_dir": out_dir, **fields}))``, ``fields`` any of :class:`PretrainBuildConfig`'s (the data's
    and the run options; ``tasks=None``: the 35 ``PRETRAIN_TASKS``)."""
    return run_pretrain_build(PretrainBuildConfig.from_dict({"out_dir": os.fspath(out_dir), **fields}), on_shard=on_shard)


def run_pretrain_build(cfg: PretrainBuildConfig, *, on_shard: Callable[[int, Path], None] | None = None) -> BuildSummary:
    """Build (or resume) the data set ``cfg.data`` in ``cfg.out_dir`` (``recipes/build_pretrain_data.py``)
    and return its :class:`BuildSummary`.

    ``cfg.data.backend`` is resolved for the render device and the tasks first, and stored so.
    ``on_shard(index, path)`` is called after each shard is written (an exception there stops the
    build, leaving it resumable). Resuming keeps the complete shards (by their checksums) and builds
    the missing ones.

    Raises:
        ValueError: ``backend="warp"`` with a task that is not ported, or an ``out_dir`` holding a
            data set built with another config (:class:`ArtifactMismatch`, naming the fields).
        ForeignFolder: ``out_dir`` holds files a data set does not (at any depth).
        FolderLocked: another build writes ``out_dir``.
    """
    from clar_rl.envs import TASK_DESCRIPTIONS, default_render_device

    device = cfg.device or default_render_device()
    data = cfg.data.resolved(device)  # from here on: the data set's config, as stored
    writer = ShardedDatasetWriter(
        cfg.out_dir, config=data.to_dict(), seed=data.seed, num_samples=data.num_samples, shard_size=data.shard_size,
        tasks=[{"name": t, "descriptions": list(TASK_DESCRIPTIONS.get(t, []))} for t in data.tasks],
        layout={"source": "metaworld",
                "order": "task-major: sample = (task * episodes_per_task + episode) * frames_per_episode + frame",
                "episodes_per_task": data.episodes_per_task, "frames_per_episode": data.frames_per_episode,
                "frame_stride": data.frame_stride})
    old_threads = torch.get_num_threads()
    if cfg.num_threads is not None:
        torch.set_num_threads(cfg.num_threads)
    rollouts = _TaskRollouts(data, device, cfg.num_envs)
    extra = {"render_device": str(device), "num_envs": cfg.num_envs}
    try:
        return writer.build(lambda index, pbar: (_generate_shard(data, index, rollouts, cfg.num_envs, pbar), extra),
                            desc="pretrain data", progress=cfg.progress, max_shards=cfg.max_shards,
                            on_shard=on_shard, backend=data.backend)
    except ArtifactMismatch as err:
        if cfg.data.backend == "auto" and any(d.field == "backend" for d in err.differences):
            raise ArtifactMismatch(f"{err}\n(backend='auto' resolved to {data.backend!r} on render device {device!r})",
                                   err.differences) from None
        raise
    finally:
        rollouts.close()
        if cfg.num_threads is not None:
            torch.set_num_threads(old_threads)
