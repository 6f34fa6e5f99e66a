"""Multi-view pre-training data from MetaWorld: the builder.

The paper pre-trains on RH20T + RLBench ("Pre-training Dataset"); neither is reachable here, so the
builder makes the same kind of data from MetaWorld: calibrated multi-view RGB-D of robot
manipulation, fused into one world-frame cloud per sample. :mod:`clar_rl.data.rh20t` converts real
RH20T scenes to the very same format, so a run can mix or swap sources.

Sample format and on-disk layout: :mod:`clar_rl.data._shards` (``docs/CONTRACTS.md``,
"Pre-training samples"); the config: :mod:`clar_rl.data._pretrain_config`. This module is the
builder.

Builder (MetaWorld): sample ``g`` is frame ``f`` of episode ``e`` of task ``t``, task-major::

    g = (t * episodes_per_task + e) * frames_per_episode + f,  frame f = env step f * frame_stride

and shard ``k`` holds samples ``[k * shard_size, (k + 1) * shard_size)``. Every random draw of a
sample comes from a generator seeded by ``(seed, task name, episode[, frame])`` alone: initial
state, action noise and random-action bursts per episode; camera poses per sample. So a shard's
content depends only on the config and its index: a resumed build equals an uninterrupted one, and
re-running a shard (or an episode split over two shards) reproduces it bit for bit on the same
device. Different render devices (Warp CPU vs CUDA) may differ in the last bits of depth. On the
warp backend this rests on an episode being a function of its seed and actions alone, whatever ran
before it in its world and whichever world of the env runs it (tested on Warp's CPU device); on
CUDA it holds as far as mujoco-warp's kernels are deterministic there (its contact and constraint
rows are allocated with atomics), which the tests here cannot check.

Episodes run in :class:`clar_rl.rollout.TaskPool`, the library's one rollout engine
(``render=False``; :func:`render_episodes`), its expert (:meth:`~clar_rl.rollout.TaskPool.expert`)
acting and its physics ``backend`` (:class:`clar_rl.envs.backend.Backend`): ``"cpu"``, MuJoCo's C
engine with MetaWorld's numpy expert; ``"warp"``, the batched mujoco-warp env (all episodes of a
chunk as its worlds, on the render device) with the expert's torch port on the device states;
``"auto"``, warp when the render device is a GPU and every task of the build is ported
(:data:`clar_rl.envs.warp.WARP_TASKS`), else cpu. World ``i`` of a chunk is seeded with the
same per-episode seed on both backends (``set_world_seeds``), so both start the same episodes (up to
the warp env's fast hand reset); the trajectories then drift apart (float32 mujoco-warp vs float64 C
MuJoCo), so the backend that ran is part of the config: a build is never resumed on the other one.
The expert's action is perturbed on the host with the same per-episode generators on both. The
views of all worlds of a batch are rendered by ONE :class:`~clar_rl.envs.WarpScene` call per kept
step from the pool's ``render_state`` (:attr:`~clar_rl.rollout.TaskPool.raw`; on the warp backend:
where the physics wrote it, no host round trip), with the camera slots' poses overwritten by
randomised look-at cameras.

The streaming source (:mod:`clar_rl.data._stream`) renders the same samples without a disk: it runs
this module's pieces (``_TaskRollouts``, :func:`sample_cameras`, :func:`render_episodes` over
:class:`EpisodePlan` s, :func:`sample_batch`), so the two cannot drift apart.
"""

from __future__ import annotations

import copy
import functools
import os
import time
import zlib
from collections.abc import Callable, Container, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

from clar_rl.core import keys
from clar_rl.data._pretrain_config import (
    BuildSummary,
    CameraRandomization,
    PretrainBuildConfig,
    PretrainDataConfig,
)
from clar_rl.data._shards import DATASET_KIND, SHARD_KIND, ShardedDatasetWriter, _dir_bytes
from clar_rl.ops import look_at  # the random views' cameras are look-at cameras
from clar_rl.storage.store import ArtifactMismatch, owned_dir

if TYPE_CHECKING:
    from clar_rl.rollout import TaskPool

__all__ = [
    "EpisodePlan",
    "build_pretrain_dataset",
    "fuse_views",
    "render_episodes",
    "run",
    "sample_batch",
    "sample_cameras",
]

# Streams of the per-sample random generators (SeedSequence entropy words).
_STREAM_ENV = 1
_STREAM_ACTIONS = 2
_STREAM_CAMERAS = 3


# ================================================================================================
# Geometry: randomised cameras and view fusion
# ================================================================================================


def sample_cameras(rng: np.random.Generator, num_views: int, camera: CameraRandomization) -> tuple[torch.Tensor, torch.Tensor]:
    """Draw ``num_views`` look-at camera poses.

    Returns:
        cam_xpos: (V, 3) float32 world metres; cam_xmat: (V, 3, 3) float32 world-from-camera
        (columns: camera x right, y up, z backward).
    """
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


def fuse_views(
    depth: torch.Tensor,
    rgb: torch.Tensor,
    intrinsics: torch.Tensor,
    extrinsics: torch.Tensor,
    *,
    num_points: int,
    low: Sequence[float] | None = None,
    high: Sequence[float] | None = None,
    table_z: float | None = None,
    max_depth: float | None = None,
    backend: str = "auto",
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One fixed-size world-frame cloud per sample from all of its views, with its colours.

    :func:`clar_rl.ops._cloud.depth_to_cloud`, the code behind the point-cloud transforms: each view
    back-projected, the views fused, the box ``low <= xyz <= high`` and ``z > table_z`` kept (each
    bound optional), ``num_points`` drawn by farthest point sampling (start: the first kept point;
    fewer kept points than ``num_points``: the FPS order repeated cyclically, ``docs/CONTRACTS.md``).

    Args:
        depth: (B, V, H, W) float metres along the camera axis, 0 = miss.
        rgb: (B, V, H, W, 3) uint8.
        intrinsics: (B, V, 3, 3) pinhole K, pixel centres at +0.5.
        extrinsics: (B, V, 4, 4) camera-to-world (MuJoCo camera frame).
        num_points: N.
        low, high: optional (3,) crop box corners, world metres.
        table_z: optional: points with z <= table_z are removed.
        max_depth: optional far limit, metres.
        backend: FPS backend (``clar_rl.ops._fps``).

    Returns:
        points (B, N, 3) float32 world metres, colors (B, N, 3) float32 in [0, 1], num_valid (B,)
        int64 distinct points in the cloud (``min(kept points, N)``).

    Raises:
        ValueError: a sample keeps no point (names the samples and the box).
    """
    from clar_rl.ops import depth_to_cloud

    cloud = depth_to_cloud(
        depth, intrinsics, extrinsics, num_points=num_points, rgb=rgb, low=low, high=high, table_z=table_z,
        max_depth=max_depth, backend=backend,
    )
    return cloud.points, cloud.colors, cloud.num_valid


# ================================================================================================
# MetaWorld builder
# ================================================================================================


def _task_word(task: str) -> int:
    # Seeds are keyed by the task NAME (not its index) so that a task's samples do not change
    # when the task list does.
    return zlib.crc32(task.encode())


def _rng(seed: int, task: str, *words: int) -> np.random.Generator:
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence([seed, _task_word(task), *words])))


def _episode_seed(cfg: PretrainDataConfig, task: str, episode: int) -> int:
    """The env seed of ``episode`` of ``task`` (its initial state), the same on both backends."""
    return int(np.random.SeedSequence([cfg.seed, _task_word(task), episode, _STREAM_ENV]).generate_state(1)[0])


def random_view_scene(cfg: PretrainDataConfig, task: str, nworld: int, device: str | None):
    """The render scene of ``task``'s random views: ``(scene, slots, fovy)``.

    The first ``cfg.num_views`` camera slots of (a copy of) the task's model are re-used as the
    random cameras: their poses are overwritten in every ``render_state``, their fovy here
    (``WarpScene`` reads it from the model). ``slots`` are those camera ids.
    """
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
    return scene, slots, fovy


class _TaskRollouts:
    """The pools and random-view scene of the task being rolled out (rebuilt when the task changes).

    Episodes run in :class:`~clar_rl.rollout.TaskPool` s of the task (``render=False``: no chain;
    their physics' ``render_state`` is rendered here, from the random views), one per number of
    worlds, kept while the task lasts; the expert is the pool's (:meth:`~clar_rl.rollout.TaskPool.expert`).
    On the cpu backend a chunk of ``n`` episodes runs in a pool of exactly ``n`` slots (one
    in-process ``SerialEnv``: no padding world is ever stepped on the CPU); on the warp backend in
    a pool of ``max(n, min(max_envs, episodes_per_task))`` worlds (one per task, on the render
    device), where the worlds past ``n`` shadow world ``n-1`` (same seed, same actions), their rows
    dropped.
    """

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
            self.scene, self.slots, _ = random_view_scene(self.cfg, task, min(n, self.max_envs), self.device)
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


def _alloc_shard(cfg: PretrainDataConfig, n: int) -> TensorDict:
    V, S, N = cfg.num_views, cfg.image_size, cfg.num_points
    return TensorDict(
        {
            keys.POINT_CLOUD: torch.zeros(n, N, 3),
            "point_cloud_colors": torch.zeros(n, N, 3),
            keys.POINT_CLOUD_NUM_VALID: torch.zeros(n, dtype=torch.int64),
            keys.VIEWS: TensorDict(
                {
                    keys.RGB: torch.zeros(n, V, S, S, 3, dtype=torch.uint8),
                    keys.DEPTH: torch.zeros(n, V, S, S),
                    keys.INTRINSICS: torch.zeros(n, V, 3, 3),
                    keys.EXTRINSICS: torch.zeros(n, V, 4, 4),
                },
                batch_size=[n, V],
            ),
            keys.TASK_ID: torch.zeros(n, dtype=torch.int64),
        },
        batch_size=[n],
    )


def _perturbed_actions(
    cfg: PretrainDataConfig, expert_actions: np.ndarray, rngs: list, bursts: list[int], random_episode: Sequence[bool] | None = None
) -> np.ndarray:
    """Expert action + Gaussian noise, or a uniformly random action during a burst (per env, in place
    on ``bursts``) or throughout a random-action episode (``random_episode[i]``, the streaming source's)."""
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
    stop = min(start + cfg.shard_size, cfg.num_samples)
    buf = _alloc_shard(cfg, stop - start)
    # episodes -> {frame: row in this shard}, in sample order (task-major)
    plan: dict[tuple[int, int], dict[int, int]] = {}
    for g in range(start, stop):
        t, e, f = cfg.locate(g)
        plan.setdefault((t, e), {})[f] = g - start
    by_task: dict[int, list[tuple[int, dict[int, int]]]] = {}
    for (t, e), frames in plan.items():
        by_task.setdefault(t, []).append((e, frames))
    for t, episodes in by_task.items():
        task = cfg.tasks[t]
        for c in range(0, len(episodes), max_envs):
            _rollout_chunk(cfg, t, task, episodes[c : c + max_envs], rollouts, buf, pbar)
    return buf


def _render_views(rollouts: _TaskRollouts, render_state: TensorDictBase) -> dict[str, torch.Tensor]:
    """The views of a batch of ``render_state`` (camera slots already posed): ``{rgb, depth,
    intrinsics, extrinsics}``, each (B, V, ...), one batched render."""
    out = rollouts.scene.render(render_state)
    cams = rollouts.scene.cameras
    return {k: torch.stack([out[c, k] for c in cams], dim=1) for k in (keys.RGB, keys.DEPTH, keys.INTRINSICS, keys.EXTRINSICS)}


def _fuse_samples(cfg: PretrainDataConfig, rollouts: _TaskRollouts, views: Mapping[str, torch.Tensor]):
    """The cloud of each sample: points (B, N, 3), colors (B, N, 3), num_valid (B,), by
    :func:`fuse_views` (the ops behind the point-cloud transforms) with the task's workspace box."""
    ws = rollouts.workspace
    return fuse_views(
        views[keys.DEPTH], views[keys.RGB], views[keys.INTRINSICS], views[keys.EXTRINSICS],
        num_points=cfg.num_points, low=ws["low"], high=ws["high"], table_z=ws["table_z"], max_depth=cfg.max_depth,
    )


def sample_batch(task_id: int, views: Mapping[str, torch.Tensor], points: torch.Tensor, colors: torch.Tensor,
                 num_valid: torch.Tensor) -> TensorDict:
    """The samples of one render in the sample format (:mod:`clar_rl.data._shards`), on the render
    device: the one place the builder and the streaming source assemble a sample.

    Args:
        task_id: index of the task in the task list.
        views: ``{rgb (B, V, H, W, 3) uint8, depth (B, V, H, W), intrinsics (B, V, 3, 3),
            extrinsics (B, V, 4, 4)}``.
        points, colors: (B, N, 3) float32 (world metres; rgb in [0, 1]); num_valid: (B,) int64.
    """
    b, v = views[keys.DEPTH].shape[:2]
    return TensorDict(
        {
            keys.POINT_CLOUD: points,
            keys.POINT_CLOUD_COLORS: colors,
            keys.POINT_CLOUD_NUM_VALID: num_valid,
            keys.VIEWS: TensorDict({k: views[k] for k in (keys.RGB, keys.DEPTH, keys.INTRINSICS, keys.EXTRINSICS)},
                                   batch_size=[b, v]),
            keys.TASK_ID: torch.full((b,), int(task_id), dtype=torch.int64, device=points.device),
        },
        batch_size=[b],
    )


@dataclass
class EpisodePlan:
    """One episode to roll out: where it starts, how its actions are perturbed, what is kept.

    Attributes:
        seed: env seed (its initial state; the same on both backends).
        actions: its action-perturbation generator (:func:`_perturbed_actions`).
        cameras: frame -> camera sets ``[(cam_xpos (V, 3), cam_xmat (V, 3, 3)), ...]`` to render
            that frame from (the builder: one set drawn per frame; the stream: the episode's sets).
        frames: the frames kept (frame ``f`` = the observation after env step ``f * frame_stride``).
        random_actions: every action uniformly random (a random-action episode).
    """

    seed: int
    actions: np.random.Generator
    cameras: Callable[[int], Sequence[tuple[torch.Tensor, torch.Tensor]]]
    frames: Container[int]
    random_actions: bool = False


@torch.no_grad()
def render_episodes(cfg: PretrainDataConfig, task: str, plans: Sequence[EpisodePlan], rollouts: _TaskRollouts,
                    on_frame: Callable[[int, list[int], int, dict, tuple], None], last_frame: int) -> None:
    """Roll out ``plans`` together (one chunk of ``task``) up to ``last_frame``: :meth:`TaskPool.rollout
    <clar_rl.rollout.TaskPool.rollout>` in the pool of ``rollouts``, the pool's expert acting, its
    actions perturbed per episode (:func:`_perturbed_actions`).

    At every kept frame ``f`` and for every camera set ``j`` the worlds are rendered in ONE batched
    call with the camera slots posed, and ``on_frame(f, rows, j, views, (points, colors, num_valid))``
    gets the episodes ``rows`` that keep ``f`` with their views (each ``(len(rows), V, ...)``, on the
    render device) and fused clouds (:func:`fuse_views`, the task's workspace box).
    """
    n = len(plans)
    pool = rollouts.use(task, n)
    expert, shadow = pool.expert(), pool.num_slots - n  # the shadow worlds repeat episode n-1
    rngs, randoms, bursts = [p.actions for p in plans], [p.random_actions for p in plans], [0] * n

    def render(step: int) -> None:  # the frame of env step ``step``, where one is kept
        f = step // cfg.frame_stride
        rows = [i for i, p in enumerate(plans) if f in p.frames]
        if step % cfg.frame_stride or not rows:
            return
        raw = pool.raw[task][:n]
        sets = [p.cameras(f) for p in plans]
        for j in range(len(sets[0])):
            rs = raw.get(keys.RENDER_STATE).clone()  # on the physics' device (warp: no host copy)
            dev = rs.get(keys.CAM_XPOS).device
            rs[keys.CAM_XPOS][:, rollouts.slots] = torch.stack([s[j][0] for s in sets]).to(dev)
            rs[keys.CAM_XMAT][:, rollouts.slots] = torch.stack([s[j][1] for s in sets]).to(dev)
            views = _render_views(rollouts, rs)
            which = torch.tensor(rows, device=views[keys.DEPTH].device)
            views = {k: v[which] for k, v in views.items()}
            on_frame(f, rows, j, views, _fuse_samples(cfg, rollouts, views))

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


def _frame_cameras(cfg: PretrainDataConfig, task: str, episode: int, frame: int) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """The builder's views: one camera set per sample, drawn from ``(seed, task, episode, frame)``."""
    return [sample_cameras(_rng(cfg.seed, task, episode, frame, _STREAM_CAMERAS), cfg.num_views, cfg.camera)]


def _rollout_chunk(cfg, t: int, task: str, episodes, rollouts: _TaskRollouts, buf: TensorDict, pbar) -> None:
    """The builder's chunk: ``episodes`` = ``[(episode, {frame: row of buf})]`` rolled out into ``buf``."""
    plans = [
        EpisodePlan(_episode_seed(cfg, task, e), _rng(cfg.seed, task, e, _STREAM_ACTIONS),
                    functools.partial(_frame_cameras, cfg, task, e), frames)
        for e, frames in episodes
    ]

    def write(f: int, rows: list[int], _set: int, views: dict, cloud: tuple) -> None:
        dst = torch.tensor([episodes[i][1][f] for i in rows])
        buf[dst] = sample_batch(t, views, *cloud).cpu()
        if pbar is not None:
            pbar.update(len(rows))

    render_episodes(cfg, task, plans, rollouts, write, max(max(frames) for _, frames in episodes))


def build_pretrain_dataset(
    out_dir: str | os.PathLike, *, on_shard: Callable[[int, Path], None] | None = None, **fields: Any
) -> BuildSummary:
    """Build (or resume) a multi-view MetaWorld pre-training data set in ``out_dir``: the keyword
    form of :func:`run`, ``run(PretrainBuildConfig.from_dict({"out_dir": out_dir, **fields}))``.

    ``fields``: any of :class:`PretrainDataConfig`'s (``tasks=None``: the 35 ``PRETRAIN_TASKS``)
    and the run options of :class:`PretrainBuildConfig` (``device``, ``num_envs``, ``max_shards``,
    ``num_threads``, ``progress``), with their defaults; an unknown name is an error listing them.
    """
    return run(PretrainBuildConfig.from_dict({"out_dir": os.fspath(out_dir), **fields}), on_shard=on_shard)


def run(cfg: PretrainBuildConfig, *, on_shard: Callable[[int, Path], None] | None = None) -> BuildSummary:
    """Build (or resume) the data set ``cfg.data`` in ``cfg.out_dir`` (``recipes/build_pretrain_data.py``).

    ``cfg.data.backend`` (``cpu | warp | auto``) is resolved for the render device and the tasks
    first; the resolved one is stored in the data set's config (and :attr:`BuildSummary.backend`).
    ``on_shard`` is called as ``on_shard(index, path)`` after each shard is written (an exception
    raised there stops the build, leaving a resumable directory).

    Resuming: complete shards (by their manifests' checksums) are kept, a partial tmp shard is
    discarded, missing shards are built; a directory built with another config raises ValueError
    (naming the differing fields, the backend included: a build never mixes the two physics).

    One build writes ``out_dir`` at a time (its lock), and only an empty one or a data set of its
    own (``ForeignFolder``: a folder holding anything else, at any depth).

    Raises:
        ValueError: ``backend="warp"`` with a task that is not ported (names it), or an
            ``out_dir`` holding another data set (bad field values are refused by the config).
        ForeignFolder: ``out_dir`` holds files a data set does not.
        FolderLocked: another build writes ``out_dir``.

    Returns:
        :class:`BuildSummary`.
    """
    from clar_rl.storage.manifest import MANIFEST_NAME

    with owned_dir(cfg.out_dir, files=PRETRAIN_SET_FILES, kinds=[DATASET_KIND, SHARD_KIND], what="pre-training data set",
                   marker=MANIFEST_NAME, doing="build a data set into it", purpose="building a pre-training data set in"):
        return _run(cfg, on_shard)


#: every path of a pre-training data set (``clar_rl.storage.store.check_owned_dir`` patterns), Hydra's log included
PRETRAIN_SET_FILES = ("manifest.json", "shard_*/*", ".hydra_run/*")


def _run(cfg: PretrainBuildConfig, on_shard: Callable[[int, Path], None] | None) -> BuildSummary:
    from tqdm.auto import tqdm

    from clar_rl.envs import default_render_device
    from clar_rl.envs import TASK_DESCRIPTIONS

    out_dir, num_envs, max_shards, num_threads = cfg.out_dir, cfg.num_envs, cfg.max_shards, cfg.num_threads
    progress = cfg.progress
    backend = cfg.data.backend
    device = cfg.device or default_render_device()
    cfg = cfg.data.resolved(device)  # from here on: the data set's config, as stored
    writer = ShardedDatasetWriter(
        out_dir,
        config=cfg.to_dict(),
        seed=cfg.seed,
        tasks=[{"name": t, "descriptions": list(TASK_DESCRIPTIONS.get(t, []))} for t in cfg.tasks],
        num_samples=cfg.num_samples,
        shard_size=cfg.shard_size,
        layout={
            "source": "metaworld",
            "order": "task-major: sample = (task * episodes_per_task + episode) * frames_per_episode + frame",
            "episodes_per_task": cfg.episodes_per_task,
            "frames_per_episode": cfg.frames_per_episode,
            "frame_stride": cfg.frame_stride,
        },
    )
    t0 = time.perf_counter()
    try:
        writer.open()
    except ArtifactMismatch as err:
        if backend == "auto" and any(d.field == "backend" for d in err.differences):
            msg = f"{err}\n(backend='auto' resolved to {cfg.backend!r} on render device {device!r})"
            raise ArtifactMismatch(msg, err.differences) from None
        raise
    todo = writer.missing()
    skipped = writer.num_shards - len(todo)
    if max_shards is not None:
        todo = todo[:max_shards]
    done_samples = sum(writer.shard_range(i)[1] - writer.shard_range(i)[0] for i in range(writer.num_shards) if i not in todo)
    old_threads = torch.get_num_threads()
    if num_threads is not None:
        torch.set_num_threads(num_threads)
    rollouts = _TaskRollouts(cfg, device, num_envs)
    built_samples = 0
    try:
        with tqdm(total=cfg.num_samples, initial=done_samples, disable=not progress, unit="sample", desc="pretrain data") as pbar:
            for index in todo:
                samples = _generate_shard(cfg, index, rollouts, num_envs, pbar)
                path = writer.write_shard(index, samples, extra={"render_device": str(device), "num_envs": num_envs})
                built_samples += samples.batch_size[0]
                if on_shard is not None:
                    on_shard(index, path)
    finally:
        rollouts.close()
        if num_threads is not None:
            torch.set_num_threads(old_threads)
    complete = writer.finalize()
    summary = BuildSummary(
        out_dir=Path(out_dir),
        samples=cfg.num_samples,
        shards=writer.num_shards,
        shards_built=len(todo),
        shards_skipped=skipped,
        bytes=_dir_bytes(Path(out_dir)),
        seconds=time.perf_counter() - t0,
        complete=complete,
        built_samples=built_samples,
        backend=cfg.backend,
    )
    return summary
