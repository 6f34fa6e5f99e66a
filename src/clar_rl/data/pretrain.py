"""Multi-view pre-training data: a MetaWorld builder, the on-disk format, and its reader.

The paper pre-trains on RH20T + RLBench ("Pre-training Dataset"); neither is reachable here, so the
builder makes the same kind of data from MetaWorld: calibrated multi-view RGB-D of robot
manipulation, fused into one world-frame cloud per sample. :mod:`clar_rl.data.rh20t` converts real
RH20T scenes to the very same format, so a run can mix or swap sources.

Sample format (``docs/CONTRACTS.md``, "Pre-training samples"), one row of a shard::

    point_cloud            (N, 3)        float32  world metres: fused cloud of ALL V views, cropped
                                                  to the task's workspace box, FPS to N points
    point_cloud_colors     (N, 3)        float32  rgb in [0, 1] of those points
    point_cloud_num_valid  ()            int64    distinct points in the cloud, min(cropped points, N)
                                                  (extra key; < N means the cloud repeats points)
    views/rgb              (V, H, W, 3)  uint8
    views/depth            (V, H, W)     float32  metres along the camera axis, 0 = miss
    views/intrinsics       (V, 3, 3)     float32  pinhole K (u right, v down, pixel centres at +0.5)
    views/extrinsics       (V, 4, 4)     float32  camera-to-world (MuJoCo camera frame: -z forward,
                                                  +x right, +y up)
    task_id                ()            int64    index into the manifest's task list

On disk::

    out_dir/
      manifest.json        kind, format_version, config, code version, seed, counts, tasks
                           [{name, descriptions}], layout, shards [{name, samples, first_sample,
                           manifest_sha256, content_sha256}], complete
      shard_00000/         a tensordict memmap (``TensorDict.load_memmap``) + its own manifest.json
      shard_00001/         (sha256 of every file of the shard)
      ...

A shard is written under a hidden tmp name and renamed when complete, so a directory named
``shard_*`` is either complete or was damaged afterwards (which its manifest detects).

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

Physics (``backend``, :data:`clar_rl.envs.batched.BACKENDS`) runs on one of the two backends of
:mod:`clar_rl.rollout`, the library's one way to step MetaWorld: ``"cpu"``, MuJoCo's C engine (one
:class:`~clar_rl.rollout.SeededMetaWorldEnv` per world in a ``SerialEnv``, MetaWorld's scripted
expert in numpy); ``"warp"``, the batched mujoco-warp env
(:class:`~clar_rl.envs.metaworld_warp.MetaWorldWarpEnv`, all episodes of a chunk as its worlds, on
the render device), the expert's torch port acting on the device states
(:class:`~clar_rl.envs.batched_experts.BatchedScriptedExpert`, the same actions as MetaWorld's
policies); ``"auto"``, warp when the render device is a GPU and every task of the build is ported
(:data:`clar_rl.envs.warp_tasks.WARP_TASKS`), else cpu. World ``i`` of a chunk is seeded with the
same per-episode seed on both backends (``set_world_seeds``), so both start the same episodes (up to
the warp env's fast hand reset); the trajectories then drift apart (float32 mujoco-warp vs float64 C
MuJoCo), so the backend that ran is part of the config: a build is never resumed on the other one.
The expert's action is perturbed on the host with the same per-episode generators on both. The
views of all worlds of a batch are rendered by ONE :class:`~clar_rl.envs.WarpScene` call per kept
step from the physics' ``render_state`` (on the warp backend: where the physics wrote it, no host
round trip), with the camera slots' poses overwritten by randomised look-at cameras.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import math
import os
import shutil
import time
import zlib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

from clar_rl import keys
from clar_rl.envs.sites import MUJOCO_SITEGROUP, NO_SITES, check_sitegroup
from clar_rl.manifest import MANIFEST_NAME, read_manifest, sha256_file, verify_checksums, write_manifest
from clar_rl.ops.camera import look_at  # re-exported: the random views' cameras are look-at cameras
from clar_rl.store import ArtifactMismatch, check_identity

__all__ = [
    "FORMAT_VERSION",
    "DATASET_KIND",
    "SHARD_KIND",
    "CameraRandomization",
    "PretrainDataConfig",
    "BuildSummary",
    "PretrainDataset",
    "ShardedDatasetWriter",
    "build_pretrain_dataset",
    "fuse_views",
    "look_at",
    "sample_cameras",
    "shard_name",
]

FORMAT_VERSION = 1
DATASET_KIND = "clar_pretrain_dataset"
SHARD_KIND = "clar_pretrain_shard"
_SHARD_PREFIX = "shard_"

# Streams of the per-sample random generators (SeedSequence entropy words).
_STREAM_ENV = 1
_STREAM_ACTIONS = 2
_STREAM_CAMERAS = 3


def shard_name(index: int) -> str:
    """Directory name of shard ``index`` (``shard_00000``)."""
    return f"{_SHARD_PREFIX}{index:05d}"


def _tmp_shard_name(index: int) -> str:
    return f".{shard_name(index)}.tmp"


# ================================================================================================
# Configuration
# ================================================================================================


@dataclass(frozen=True)
class CameraRandomization:
    """Look-at cameras sampled around the workspace, independently per view and per sample.

    Position = ``target + radius * (cos(el) cos(az), cos(el) sin(az), sin(el))`` in the world frame,
    looking at ``target`` plus a uniform jitter in ``[-target_jitter, target_jitter]^3``, with the
    world +z as "up" (no roll).

    Args:
        azimuth_deg: range of the azimuth, degrees from the world +x axis in the table plane. The
            default (-180, 0) is the half-circle on the robot's side of the table centre (y < 0.6),
            where MetaWorld's own ``corner``/``corner2``/``corner3`` cameras sit (azimuths of about
            -138, -32 and -34 degrees), so pre-training views bracket the evaluation views.
        elevation_deg: range of the elevation above the table plane, degrees.
        radius: range of the distance to the look-at point, metres.
        target: look-at point before jitter, world metres (MetaWorld's table centre is (0, 0.6, 0)).
        target_jitter: half-width of the uniform jitter of the look-at point, metres.
        fovy_deg: vertical field of view of every view; ``None`` takes the task model's ``corner``
            camera's (45 degrees in MetaWorld v3).
    """

    azimuth_deg: tuple[float, float] = (-180.0, 0.0)
    elevation_deg: tuple[float, float] = (20.0, 60.0)
    radius: tuple[float, float] = (1.0, 1.6)
    target: tuple[float, float, float] = (0.0, 0.6, 0.0)
    target_jitter: float = 0.05
    fovy_deg: float | None = None

    def validate(self) -> None:
        for name in ("azimuth_deg", "elevation_deg", "radius"):
            lo, hi = getattr(self, name)
            if not lo <= hi:
                raise ValueError(f"camera.{name} must be (low, high) with low <= high, got {(lo, hi)}")
        lo, hi = self.elevation_deg
        if not (-89.0 <= lo and hi <= 89.0):
            # at +-90 the look-at direction is parallel to "up" and the camera roll is undefined
            raise ValueError(f"camera.elevation_deg must lie in [-89, 89], got {(lo, hi)}")
        if self.radius[0] <= 0:
            raise ValueError(f"camera.radius must be positive, got {self.radius}")
        if self.target_jitter < 0:
            raise ValueError(f"camera.target_jitter must be >= 0, got {self.target_jitter}")
        if self.fovy_deg is not None and not 0 < self.fovy_deg < 180:
            raise ValueError(f"camera.fovy_deg must be in (0, 180), got {self.fovy_deg}")


@dataclass(frozen=True)
class PretrainDataConfig:
    """Everything that defines the content of a MetaWorld pre-training data set.

    Two builds with equal configs write equal samples (same render device); the config is stored in
    the manifest and a resume with a different one is refused. Runtime settings (output directory,
    device, number of envs, progress bar, threads) are not part of it; the physics ``backend`` is.

    Args:
        tasks: MetaWorld task names (without ``-v3``); the manifest's task list, in this order.
        episodes_per_task: episodes rolled out per task.
        steps_per_episode: env steps of an episode (1..200, the paper's episode length).
        frame_stride: keep the observation after every ``frame_stride``-th step (the reset
            observation, step 0, is always kept): ``ceil(steps_per_episode / frame_stride)`` samples
            per episode.
        num_views: cameras per sample (at most the model's camera count, 6).
        image_size: square image side, pixels.
        num_points: points per fused cloud (FPS).
        action_noise: std of the Gaussian added to the expert's action (action units; actions are
            clipped to [-1, 1] afterwards).
        perturb_prob: per-step probability of starting a burst of uniformly random actions.
        perturb_steps: length of such a burst, steps.
        camera: :class:`CameraRandomization`.
        shard_size: samples per shard (the last shard may be smaller).
        seed: root seed of every random draw.
        max_depth: optional far limit of the depth images used for the cloud, metres (``None``:
            none; the workspace crop removes the far background anyway).
        backend: physics, ``"cpu"`` (C MuJoCo), ``"warp"`` (mujoco-warp on the render device) or
            ``"auto"`` (warp when the render device is a GPU and every task is ported, else cpu;
            see the module docstring). :func:`build_pretrain_dataset` resolves ``"auto"`` before
            it compares or stores the config (:meth:`resolved`), so a manifest always names the
            backend that ran. Manifests written before this field existed ran cpu.
        sitegroup: site groups drawn into the views and clouds, MuJoCo's ``mjvOption.sitegroup``
            (default ``(1, 1, 1, 0, 0, 0)``: goal markers and arm spheres, as MuJoCo's renderer
            draws them; see :mod:`clar_rl.envs.sites`). Manifests written before this field
            existed drew no sites (``(0, 0, 0, 0, 0, 0)``); resuming such a build with sites on is
            refused, naming the field.
    """

    tasks: tuple[str, ...] = ()
    episodes_per_task: int = 1
    steps_per_episode: int = 40
    frame_stride: int = 4
    num_views: int = 2
    image_size: int = 128
    num_points: int = 1024
    action_noise: float = 0.1
    perturb_prob: float = 0.05
    perturb_steps: int = 5
    camera: CameraRandomization = field(default_factory=CameraRandomization)
    shard_size: int = 512
    seed: int = 0
    max_depth: float | None = None
    backend: str = "cpu"
    sitegroup: tuple[int, ...] = MUJOCO_SITEGROUP

    def __post_init__(self) -> None:
        from clar_rl.envs.tasks import PRETRAIN_TASKS, normalize_task

        tasks = tuple(normalize_task(t) for t in (self.tasks or PRETRAIN_TASKS))
        object.__setattr__(self, "tasks", tasks)
        object.__setattr__(self, "sitegroup", check_sitegroup(self.sitegroup))
        if isinstance(self.camera, Mapping):
            cam = {k: tuple(v) if isinstance(v, (list, tuple)) else v for k, v in self.camera.items()}
            object.__setattr__(self, "camera", CameraRandomization(**cam))
        self.validate()

    def validate(self) -> None:
        if len(set(self.tasks)) != len(self.tasks):
            raise ValueError(f"tasks must be distinct, got {list(self.tasks)}")
        from clar_rl.ops.cloud import check_num_points

        check_num_points(self.num_points)
        for name in ("episodes_per_task", "steps_per_episode", "frame_stride", "num_views", "image_size", "shard_size", "seed"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
                raise ValueError(f"{name} must be an integer, got {value!r} ({type(value).__name__})")
            if name != "seed" and value < 1:
                raise ValueError(f"{name} must be >= 1, got {value}")
        if not 1 <= self.steps_per_episode <= 200:
            raise ValueError(f"steps_per_episode must be in [1, 200] (the paper's episodes), got {self.steps_per_episode}")
        if self.action_noise < 0:
            raise ValueError(f"action_noise must be >= 0, got {self.action_noise}")
        if not 0 <= self.perturb_prob <= 1:
            raise ValueError(f"perturb_prob must be in [0, 1], got {self.perturb_prob}")
        if self.perturb_steps < 0:
            raise ValueError(f"perturb_steps must be >= 0, got {self.perturb_steps}")
        if self.seed < 0:
            raise ValueError(f"seed must be >= 0, got {self.seed}")
        self.camera.validate()
        from clar_rl.envs.batched import BACKENDS

        if self.backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {self.backend!r}")

    def resolved(self, device: str | None = None) -> PretrainDataConfig:
        """This config with ``backend`` resolved for ``device`` (the render device; ``None``: GPU if
        Warp sees one) and every task: ``"cpu"`` or ``"warp"``
        (:func:`clar_rl.envs.batched.resolve_backend`).

        Raises:
            ValueError: ``backend="warp"`` with a task that is not ported (names it).
        """
        from clar_rl.envs.batched import resolve_backend

        return dataclasses.replace(self, backend=resolve_backend(self.backend, self.tasks, device))

    # ------------------------------------------------------------------ layout
    @property
    def frames_per_episode(self) -> int:
        return math.ceil(self.steps_per_episode / self.frame_stride)

    @property
    def num_samples(self) -> int:
        return len(self.tasks) * self.episodes_per_task * self.frames_per_episode

    @property
    def num_shards(self) -> int:
        return math.ceil(self.num_samples / self.shard_size)

    def locate(self, sample: int) -> tuple[int, int, int]:
        """``(task index, episode, frame)`` of global sample index ``sample``; env step = frame * frame_stride."""
        if not 0 <= sample < self.num_samples:
            raise IndexError(f"sample {sample} out of range [0, {self.num_samples})")
        episode_global, frame = divmod(sample, self.frames_per_episode)
        task, episode = divmod(episode_global, self.episodes_per_task)
        return task, episode, frame

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (lists for tuples): what the manifest stores and compares."""
        return json.loads(json.dumps(dataclasses.asdict(self)))

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> PretrainDataConfig:
        """The config of a stored data set; fields it predates take the values those builds had."""
        data = {**LEGACY_CONFIG, **dict(data)}
        data["tasks"] = tuple(data.get("tasks") or ())
        return cls(**data)


#: Values of config fields for data sets built before the field existed: those builds ran C MuJoCo
#: and drew no sites.
LEGACY_CONFIG: dict[str, Any] = {"backend": "cpu", "sitegroup": list(NO_SITES)}


@dataclass
class BuildSummary:
    """What a build did: counts, bytes on disk, wall time (``seconds``: this call, verification included)."""

    out_dir: Path
    samples: int
    shards: int
    shards_built: int
    shards_skipped: int
    bytes: int
    seconds: float
    complete: bool
    built_samples: int = 0  # samples of the shards built in this call
    backend: str = ""  # physics the MetaWorld builder ran ("cpu" | "warp"; "" for other sources)

    @property
    def samples_per_second(self) -> float:
        """Samples built in this call per second of this call (0 if none were built)."""
        return self.built_samples / self.seconds if self.built_samples and self.seconds > 0 else 0.0

    def table(self) -> str:
        """Markdown table of the summary."""
        rows = [
            ("samples", f"{self.samples}"),
            ("shards", f"{self.shards} ({self.shards_built} built, {self.shards_skipped} already complete)"),
            ("bytes", f"{self.bytes} ({self.bytes / 2**20:.1f} MiB)"),
            ("seconds", f"{self.seconds:.1f}"),
            ("samples/s (this run)", f"{self.samples_per_second:.2f}"),
            ("complete", f"{self.complete}"),
            ("out_dir", f"{self.out_dir}"),
        ]
        if self.backend:
            rows.insert(0, ("physics backend", self.backend))
        lines = ["| field | value |", "|---|---|"] + [f"| {k} | {v} |" for k, v in rows]
        return "\n".join(lines)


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

    :func:`clar_rl.ops.cloud.depth_to_cloud`, the code behind the point-cloud transforms: each view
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
        backend: FPS backend (``clar_rl.ops.fps``).

    Returns:
        points (B, N, 3) float32 world metres, colors (B, N, 3) float32 in [0, 1], num_valid (B,)
        int64 distinct points in the cloud (``min(kept points, N)``).

    Raises:
        ValueError: a sample keeps no point (names the samples and the box).
    """
    from clar_rl.ops.cloud import depth_to_cloud

    cloud = depth_to_cloud(
        depth, intrinsics, extrinsics, num_points=num_points, rgb=rgb, low=low, high=high, table_z=table_z,
        max_depth=max_depth, backend=backend,
    )
    return cloud.points, cloud.colors, cloud.num_valid


# ================================================================================================
# Shards and manifests (shared by the MetaWorld builder and the RH20T converter)
# ================================================================================================


def _shard_files(directory: Path) -> list[str]:
    """Relative paths of every file under ``directory`` except its manifest, sorted."""
    out = []
    for root, _, files in os.walk(directory):
        for f in files:
            rel = os.path.relpath(os.path.join(root, f), directory)
            if rel not in (MANIFEST_NAME, MANIFEST_NAME + ".tmp"):
                out.append(rel.replace(os.sep, "/"))
    return sorted(out)


def _content_sha256(checksums: Mapping[str, str]) -> str:
    """Digest of a shard's content: its files' names and sha256, independent of when it was written."""
    return hashlib.sha256(json.dumps(sorted(checksums.items())).encode()).hexdigest()


def _dir_bytes(directory: Path) -> int:
    return sum(p.stat().st_size for p in directory.rglob("*") if p.is_file())


class ShardedDatasetWriter:
    """Resumable writer of a sharded pre-training data set (format in the module docstring).

    Args:
        out_dir: data set directory (created).
        config: JSON-ready dict that defines the content; a directory holding another config raises.
        seed: recorded in the manifests.
        tasks: ``[{"name": str, "descriptions": [str, ...]}, ...]`` (``task_id`` indexes this list).
        num_samples, shard_size: layout; shard ``k`` holds samples ``[k * shard_size, ...)``.
        layout: extra JSON-ready description of how samples map to the source (stored as is).
        legacy_config: values of config fields that manifests written before those fields existed
            lack (an on-disk config missing such a field is compared as if it held this value).

    Use :meth:`open` first (checks / cleans the directory), then :meth:`is_complete` and
    :meth:`write_shard` per shard, then :meth:`finalize`.
    """

    def __init__(
        self,
        out_dir: str | os.PathLike,
        *,
        config: Mapping[str, Any],
        seed: int | None,
        tasks: Sequence[Mapping[str, Any]],
        num_samples: int,
        shard_size: int,
        layout: Mapping[str, Any] | None = None,
        legacy_config: Mapping[str, Any] | None = None,
    ) -> None:
        self.out_dir = Path(out_dir)
        self.config = json.loads(json.dumps(config))
        self.seed = seed
        self.tasks = [{"name": str(t["name"]), "descriptions": [str(d) for d in t.get("descriptions", [])]} for t in tasks]
        self.num_samples = int(num_samples)
        self.shard_size = int(shard_size)
        self.num_shards = math.ceil(self.num_samples / self.shard_size)
        self.layout = dict(layout or {})
        self.legacy_config = json.loads(json.dumps(dict(legacy_config or {})))
        self._records: dict[int, dict[str, Any]] = {}

    def shard_range(self, index: int) -> tuple[int, int]:
        start = index * self.shard_size
        return start, min(start + self.shard_size, self.num_samples)

    # ------------------------------------------------------------------ open / resume
    def open(self) -> None:
        """Check the directory: refuse another config, drop partial tmp shards and damaged shards.

        Every existing ``shard_*`` is verified against its manifest (sha256 of all its files); the
        top-level manifest is rewritten from what verified.
        """
        self.out_dir.mkdir(parents=True, exist_ok=True)
        manifest_path = self.out_dir / MANIFEST_NAME
        if manifest_path.exists():
            old = read_manifest(self.out_dir)
            if old.get("kind") != DATASET_KIND:
                raise ValueError(f"{self.out_dir} holds a {old.get('kind')!r} artifact, not a {DATASET_KIND!r}")
            if old.get("format_version") != FORMAT_VERSION:
                raise ValueError(
                    f"{self.out_dir} holds format_version {old.get('format_version')}, this code writes {FORMAT_VERSION}: "
                    "use another out_dir"
                )
            check_identity(
                old.get("config") or {}, self.config, legacy=self.legacy_config,
                what=f"{self.out_dir} already holds a data set built with another config; differing fields",
                line="{field}: {stored!r} (on disk) != {requested!r} (requested)", head=":\n  ", join="\n  ",
                tail="\n", fix="use another out_dir, or delete this one to rebuild",
            )
        else:
            visible = [p.name for p in self.out_dir.iterdir() if not p.name.startswith(".")]
            if visible:
                raise ValueError(
                    f"{self.out_dir} is not empty ({sorted(visible)[:5]}) and holds no {MANIFEST_NAME}: "
                    "refusing to write a data set into it"
                )
        # A tmp shard is a shard whose writing was interrupted: discard it.
        for p in self.out_dir.glob(f".{_SHARD_PREFIX}*.tmp"):
            shutil.rmtree(p, ignore_errors=True)
        self._records = {}
        for index in range(self.num_shards):
            directory = self.out_dir / shard_name(index)
            if not directory.exists():
                continue
            manifest = self._verified_manifest(index)
            if manifest is None:  # damaged after it was written: rebuild it
                shutil.rmtree(directory)
            else:
                self._records[index] = self._record(index, directory, manifest)
        self._write_top(complete=self.all_complete())

    def _verified_manifest(self, index: int) -> dict[str, Any] | None:
        """The shard's manifest if the shard is complete and matches its checksums, else None."""
        directory = self.out_dir / shard_name(index)
        if not directory.is_dir():
            return None
        try:
            manifest = read_manifest(directory)
        except (FileNotFoundError, json.JSONDecodeError):
            return None
        start, stop = self.shard_range(index)
        if manifest.get("kind") != SHARD_KIND or manifest.get("counts", {}).get("samples") != stop - start:
            return None
        if manifest.get("shard_index") != index or manifest.get("first_sample") != start:
            return None
        if sorted(manifest.get("checksums", {})) != _shard_files(directory):
            return None
        if verify_checksums(directory, manifest):
            return None
        return manifest

    def is_complete(self, index: int) -> bool:
        """True when shard ``index`` verified in :meth:`open` or was written since."""
        return index in self._records

    def missing(self) -> list[int]:
        """Indices of the shards still to write."""
        return [i for i in range(self.num_shards) if i not in self._records]

    def all_complete(self) -> bool:
        return not self.missing()

    # ------------------------------------------------------------------ writing
    def write_shard(self, index: int, samples: TensorDictBase, extra: Mapping[str, Any] | None = None) -> Path:
        """Write ``samples`` (batch ``[n]``, CPU) as shard ``index``: memmap to a tmp dir, manifest, rename."""
        start, stop = self.shard_range(index)
        if samples.batch_size != torch.Size([stop - start]):
            raise ValueError(f"shard {index} needs {stop - start} samples, got batch {tuple(samples.batch_size)}")
        final = self.out_dir / shard_name(index)
        tmp = self.out_dir / _tmp_shard_name(index)
        if tmp.exists():
            shutil.rmtree(tmp)
        samples.memmap_(tmp)
        write_manifest(
            tmp,
            kind=SHARD_KIND,
            format_version=FORMAT_VERSION,
            seed=self.seed,
            counts={"samples": stop - start},
            files=_shard_files(tmp),
            extra={"shard_index": index, "first_sample": start, **dict(extra or {})},
        )
        if final.exists():
            shutil.rmtree(final)
        os.replace(tmp, final)
        self._records[index] = self._record(index, final, read_manifest(final))
        self._write_top(complete=self.all_complete())
        return final

    def _record(self, index: int, directory: Path, manifest: Mapping[str, Any]) -> dict[str, Any]:
        start, stop = self.shard_range(index)
        return {
            "index": index,
            "name": shard_name(index),
            "samples": stop - start,
            "first_sample": start,
            "manifest_sha256": sha256_file(directory / MANIFEST_NAME),
            "content_sha256": _content_sha256(manifest.get("checksums", {})),
        }

    def _write_top(self, *, complete: bool) -> None:
        write_manifest(
            self.out_dir,
            kind=DATASET_KIND,
            format_version=FORMAT_VERSION,
            config=self.config,
            seed=self.seed,
            counts={
                "samples": self.num_samples,
                "shards": self.num_shards,
                "tasks": len(self.tasks),
                "shards_complete": len(self._records),
            },
            extra={
                "complete": bool(complete),
                "tasks": self.tasks,
                "layout": {"shard_size": self.shard_size, **self.layout},
                "shards": [self._records[i] for i in sorted(self._records)],
            },
        )

    def finalize(self) -> bool:
        """Rewrite the top manifest; return True when every shard is complete."""
        complete = self.all_complete()
        self._write_top(complete=complete)
        return complete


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


class _TaskWorkers:
    """The physics, expert and render scene of the task being rolled out (rebuilt when the task changes).

    Physics is one of :mod:`clar_rl.rollout`'s two backends (``cfg.backend``, already resolved):

    * ``"cpu"``: a ``CpuPhysics`` of exactly ``n`` :class:`~clar_rl.rollout.SeededMetaWorldEnv`
      in one in-process ``SerialEnv`` per chunk size ``n``, kept while the task lasts (no padding
      world is ever stepped on the CPU); MetaWorld's numpy expert on the host states.
    * ``"warp"``: one ``WarpPhysics`` (one :class:`~clar_rl.envs.metaworld_warp.MetaWorldWarpEnv`)
      of ``min(max_envs, episodes_per_task)`` worlds per task, on the render device; a chunk of
      ``n`` episodes runs in worlds ``0..n-1`` and the other worlds shadow world ``n-1`` (same
      seed, same actions), their rows dropped. The expert's torch port acts on the device states
      where it exists (:func:`clar_rl.envs.batched.batched_expert`), else MetaWorld's numpy one.

    :meth:`reset`, :meth:`step` and :meth:`expert_actions` work on the ``n`` episodes of the
    current chunk; raw outputs hold ``state``, ``robot_state``, ``success`` and ``render_state``
    on the physics' device.
    """

    def __init__(self, cfg: PretrainDataConfig, device: str, max_envs: int) -> None:
        if cfg.backend not in ("cpu", "warp"):
            raise ValueError(f"_TaskWorkers needs a resolved backend (cpu | warp), got {cfg.backend!r}")
        self.cfg, self.device, self.max_envs = cfg, device, max_envs
        self.backend = cfg.backend
        self.task: str | None = None
        self.physics: dict[int, Any] = {}  # number of worlds -> physics of self.task
        self.expert = None
        self.scene = None
        self.workspace: dict = {}
        self.n = 0
        self._current = None

    def use(self, task: str, n: int) -> None:
        """Make ``task`` current with ``n`` episodes per chunk (physics, expert, scene)."""
        from clar_rl.envs import ScriptedExpert
        from clar_rl.envs.batched import batched_expert
        from clar_rl.envs.tasks import workspace_for_task

        if task != self.task:
            self.close()
            self.task = task
            self.expert = batched_expert(task) if self.backend == "warp" else ScriptedExpert(task)
            self.workspace = workspace_for_task(task)
            self.scene, self.slots, self.fovy = random_view_scene(self.cfg, task, min(n, self.max_envs), self.device)
        self.n = n
        worlds = n if self.backend == "cpu" else max(n, min(self.max_envs, self.cfg.episodes_per_task))
        if worlds not in self.physics:
            from clar_rl.rollout import CpuPhysics, WarpPhysics

            groups = {task: torch.arange(worlds)}
            # max_steps=200: one env serves many episodes of any length <= 200
            if self.backend == "cpu":
                self.physics[worlds] = CpuPhysics([task] * worlds, groups, 200, num_workers=1)
            else:
                # every chunk re-seeds its worlds (dropping prefetched resets): no reset workers
                self.physics[worlds] = WarpPhysics(groups, 200, reset_workers=0, exact_reset=False, device=self.device)
        self._current = self.physics[worlds]

    def _rows(self, raw: Mapping[str, TensorDictBase]) -> TensorDictBase:
        out = raw[self.task]
        return out if out.batch_size[0] == self.n else out[: self.n]

    def _pad(self, rows: Sequence[Any] | torch.Tensor, worlds: int):
        """``rows`` (n first) extended to ``worlds`` by repeating the last one (shadow worlds)."""
        extra = worlds - self.n
        if not extra:
            return rows
        if isinstance(rows, torch.Tensor):
            return torch.cat([rows, rows[-1:].expand(extra, *rows.shape[1:])])
        return list(rows) + [rows[-1]] * extra

    def reset(self, seeds: Sequence[int]) -> TensorDictBase:
        """Start the chunk's episodes, episode ``i`` from ``seeds[i]``; raw outputs of batch ``(n,)``."""
        worlds = self._current.groups[self.task].numel()
        return self._rows(self._current.reset(self._pad([int(s) for s in seeds], worlds)))

    def step(self, action: torch.Tensor) -> TensorDictBase:
        """Step the chunk's episodes with ``action`` (n, 4); raw outputs of batch ``(n,)``."""
        worlds = self._current.groups[self.task].numel()
        return self._rows(self._current.step(self._pad(action, worlds)))

    def expert_actions(self, state: torch.Tensor) -> np.ndarray:
        """The expert's actions (n, 4) float32 numpy of ``state`` (n, 39), on its device."""
        from clar_rl.envs.batched_experts import BatchedScriptedExpert, batched_expert_action

        if isinstance(self.expert, BatchedScriptedExpert):
            return batched_expert_action(self.task, state).cpu().numpy()
        return self.expert.act(state.cpu().numpy())

    def close(self) -> None:
        for physics in self.physics.values():
            physics.close()
        self.physics, self._current, self.scene, self.expert, self.task = {}, None, None, None, None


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


def _perturbed_actions(cfg: PretrainDataConfig, expert_actions: np.ndarray, rngs: list, bursts: list[int]) -> np.ndarray:
    """Expert action + Gaussian noise, or a uniformly random action during a burst (per env, in place on ``bursts``)."""
    out = np.empty_like(expert_actions)
    for i, rng in enumerate(rngs):
        # Draw the same numbers every step whatever the branch, so the stream stays aligned.
        start, noise, rand = rng.random(), rng.normal(size=4), rng.uniform(-1.0, 1.0, size=4)
        if bursts[i] == 0 and cfg.perturb_steps > 0 and start < cfg.perturb_prob:
            bursts[i] = cfg.perturb_steps
        if bursts[i] > 0:
            out[i] = rand
            bursts[i] -= 1
        else:
            out[i] = expert_actions[i] + cfg.action_noise * noise
    return np.clip(out, -1.0, 1.0).astype(np.float32)


def _generate_shard(cfg: PretrainDataConfig, index: int, workers: _TaskWorkers, max_envs: int, pbar=None) -> TensorDict:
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
            _rollout_chunk(cfg, t, task, episodes[c : c + max_envs], workers, buf, pbar)
    return buf


def _render_views(workers: _TaskWorkers, render_state: TensorDictBase) -> dict[str, torch.Tensor]:
    """The views of a batch of ``render_state`` (camera slots already posed): ``{rgb, depth,
    intrinsics, extrinsics}``, each (B, V, ...), one batched render."""
    out = workers.scene.render(render_state)
    cams = workers.scene.cameras
    return {k: torch.stack([out[c, k] for c in cams], dim=1) for k in (keys.RGB, keys.DEPTH, keys.INTRINSICS, keys.EXTRINSICS)}


def _fuse_samples(cfg: PretrainDataConfig, workers: _TaskWorkers, views: Mapping[str, torch.Tensor]):
    """The cloud of each sample: points (B, N, 3), colors (B, N, 3), num_valid (B,), by
    :func:`fuse_views` (the ops behind the point-cloud transforms) with the task's workspace box."""
    ws = workers.workspace
    return fuse_views(
        views[keys.DEPTH], views[keys.RGB], views[keys.INTRINSICS], views[keys.EXTRINSICS],
        num_points=cfg.num_points, low=ws["low"], high=ws["high"], table_z=ws["table_z"], max_depth=cfg.max_depth,
    )


@torch.no_grad()
def _rollout_chunk(cfg, t: int, task: str, episodes, workers: _TaskWorkers, buf: TensorDict, pbar) -> None:
    n = len(episodes)
    workers.use(task, n)
    raw = workers.reset([_episode_seed(cfg, task, e) for e, _ in episodes])
    action_rngs = [_rng(cfg.seed, task, e, _STREAM_ACTIONS) for e, _ in episodes]
    bursts = [0] * n
    last_frame = max(max(frames) for _, frames in episodes)
    t_max = last_frame * cfg.frame_stride
    for step in range(t_max + 1):
        if step % cfg.frame_stride == 0:
            f = step // cfg.frame_stride
            rows = [(i, frames[f]) for i, (_, frames) in enumerate(episodes) if f in frames]
            if rows:
                rs = raw.get(keys.RENDER_STATE).clone()  # on the physics' device (warp: no host copy)
                cam_pos, cam_mat = zip(*(sample_cameras(_rng(cfg.seed, task, e, f, _STREAM_CAMERAS), cfg.num_views, cfg.camera) for e, _ in episodes))
                dev = rs.get(keys.CAM_XPOS).device
                rs[keys.CAM_XPOS][:, workers.slots] = torch.stack(cam_pos).to(dev)
                rs[keys.CAM_XMAT][:, workers.slots] = torch.stack(cam_mat).to(dev)
                views = _render_views(workers, rs)
                which = torch.tensor([i for i, _ in rows], device=views[keys.DEPTH].device)
                views = {k: v[which] for k, v in views.items()}
                pts, cols, nvalid = _fuse_samples(cfg, workers, views)
                dst = torch.tensor([r for _, r in rows])
                buf[keys.POINT_CLOUD][dst] = pts.cpu()
                buf["point_cloud_colors"][dst] = cols.cpu()
                buf[keys.POINT_CLOUD_NUM_VALID][dst] = nvalid.cpu()
                buf[keys.TASK_ID][dst] = t
                for k, v in views.items():
                    buf[keys.VIEWS, k][dst] = v.cpu()
                if pbar is not None:
                    pbar.update(len(rows))
        if step == t_max:
            break
        actions = _perturbed_actions(cfg, workers.expert_actions(raw.get(keys.STATE)), action_rngs, bursts)
        raw = workers.step(torch.from_numpy(actions))


def build_pretrain_dataset(
    out_dir: str | os.PathLike,
    *,
    tasks: Sequence[str] | None = None,
    episodes_per_task: int = 1,
    steps_per_episode: int = 40,
    frame_stride: int = 4,
    num_views: int = 2,
    image_size: int = 128,
    num_points: int = 1024,
    action_noise: float = 0.1,
    perturb_prob: float = 0.05,
    perturb_steps: int = 5,
    camera: CameraRandomization | Mapping[str, Any] | None = None,
    shard_size: int = 512,
    seed: int = 0,
    max_depth: float | None = None,
    backend: str = "cpu",
    sitegroup: Sequence[int] | None = None,
    device: str | None = None,
    num_envs: int = 8,
    max_shards: int | None = None,
    num_threads: int | None = None,
    progress: bool = True,
    on_shard: Callable[[int, Path], None] | None = None,
) -> BuildSummary:
    """Build (or resume) a multi-view MetaWorld pre-training data set in ``out_dir``.

    Data arguments: see :class:`PretrainDataConfig` (``tasks=None``: the 35 ``PRETRAIN_TASKS``, the
    tasks not evaluated in the paper). ``backend`` (``cpu | warp | auto``) is resolved for
    ``device`` and the tasks first; the resolved one is stored in the config (and
    :attr:`BuildSummary.backend`). Runtime arguments (not part of the config):

    Args:
        device: render device (``None``: ``cuda`` when Warp sees a GPU, else ``cpu``); depth to
            points and FPS run there too, and so does the physics on the warp backend.
        num_envs: episodes stepped together (cpu: that many C MuJoCo envs; warp: the worlds of
            one env) and rendered by one batched WarpScene call.
        max_shards: build at most this many missing shards in this call, then return (the data set
            stays incomplete and a later call resumes).
        num_threads: torch intra-op threads during the build (restored afterwards); ``None`` keeps
            the current setting. On a busy CPU, 1 avoids thread oversubscription in FPS.
        progress: tqdm bar over samples.
        on_shard: called as ``on_shard(index, path)`` after each shard is written (an exception
            raised there stops the build, leaving a resumable directory).

    Resuming: complete shards (by their manifests' checksums) are kept, a partial tmp shard is
    discarded, missing shards are built; a directory built with another config raises ValueError
    (naming the differing fields, the backend included: a build never mixes the two physics).

    Raises:
        ValueError: a bad config value (``backend`` outside ``cpu | warp | auto`` lists the
            choices), ``backend="warp"`` with a task that is not ported (names it), or an
            ``out_dir`` holding another data set.

    Returns:
        :class:`BuildSummary`.
    """
    from tqdm.auto import tqdm

    from clar_rl.envs import default_render_device
    from clar_rl.envs.tasks import TASK_DESCRIPTIONS

    cfg = PretrainDataConfig(
        tasks=tuple(tasks or ()), episodes_per_task=episodes_per_task, steps_per_episode=steps_per_episode,
        frame_stride=frame_stride, num_views=num_views, image_size=image_size, num_points=num_points,
        action_noise=action_noise, perturb_prob=perturb_prob, perturb_steps=perturb_steps,
        camera=camera if camera is not None else CameraRandomization(), shard_size=shard_size, seed=seed,
        max_depth=max_depth, backend=backend, sitegroup=check_sitegroup(sitegroup),
    )
    if num_envs < 1:
        raise ValueError(f"num_envs must be >= 1, got {num_envs}")
    device = device or default_render_device()
    cfg = cfg.resolved(device)
    writer = ShardedDatasetWriter(
        out_dir,
        config=cfg.to_dict(),
        legacy_config=LEGACY_CONFIG,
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
    except ValueError as err:
        if backend == "auto" and "backend:" in str(err):
            msg = f"{err}\n(backend='auto' resolved to {cfg.backend!r} on render device {device!r})"
            if isinstance(err, ArtifactMismatch):
                raise ArtifactMismatch(msg, err.differences) from None
            raise ValueError(msg) from None
        raise
    todo = writer.missing()
    skipped = writer.num_shards - len(todo)
    if max_shards is not None:
        todo = todo[: max(int(max_shards), 0)]
    done_samples = sum(writer.shard_range(i)[1] - writer.shard_range(i)[0] for i in range(writer.num_shards) if i not in todo)
    old_threads = torch.get_num_threads()
    if num_threads is not None:
        torch.set_num_threads(int(num_threads))
    workers = _TaskWorkers(cfg, device, num_envs)
    built_samples = 0
    try:
        with tqdm(total=cfg.num_samples, initial=done_samples, disable=not progress, unit="sample", desc="pretrain data") as pbar:
            for index in todo:
                samples = _generate_shard(cfg, index, workers, num_envs, pbar)
                path = writer.write_shard(index, samples, extra={"render_device": str(device), "num_envs": num_envs})
                built_samples += samples.batch_size[0]
                if on_shard is not None:
                    on_shard(index, path)
    finally:
        workers.close()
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


# ================================================================================================
# Reader
# ================================================================================================


class PretrainDataset:
    """Read a data set written by :func:`build_pretrain_dataset` or :mod:`clar_rl.data.rh20t`.

    All shards are opened as memory-mapped tensordicts (nothing is read until indexed).

    Args:
        root: the data set directory (holds ``manifest.json``).
        allow_incomplete: open an unfinished build (only its complete shards); default raises.

    Indexing:
        ``ds[i]`` -> TensorDict with batch ``()``; ``ds[idx]`` for a 1-D tensor / list / slice of
        indices -> TensorDict with batch ``(len(idx),)`` in that order (in RAM, copied from the
        memmaps). Keys: see the module docstring. ``len(ds)``, ``ds.batch_size`` (``[len]``).

    With a torch DataLoader (batched reads through ``__getitems__``)::

        DataLoader(ds, batch_size=32, shuffle=True, collate_fn=PretrainDataset.collate)

    With torchrl: :meth:`replay_buffer` copies the samples into a ``LazyMemmapStorage``.
    """

    def __init__(self, root: str | os.PathLike, *, allow_incomplete: bool = False) -> None:
        self.root = Path(root)
        self.manifest = read_manifest(self.root)
        if self.manifest.get("kind") != DATASET_KIND:
            raise ValueError(f"{self.root} holds a {self.manifest.get('kind')!r}, not a {DATASET_KIND!r}")
        if self.manifest.get("format_version") != FORMAT_VERSION:
            raise ValueError(f"{self.root}: format_version {self.manifest.get('format_version')} is not {FORMAT_VERSION}")
        if not self.manifest.get("complete") and not allow_incomplete:
            done = self.manifest.get("counts", {}).get("shards_complete")
            raise ValueError(
                f"{self.root} is an incomplete build ({done} of {self.manifest['counts']['shards']} shards): "
                "resume the build, or pass allow_incomplete=True"
            )
        self._records = sorted(self.manifest.get("shards", []), key=lambda r: r["index"])
        self._shards = [TensorDict.load_memmap(self.root / r["name"]) for r in self._records]
        sizes = [s.batch_size[0] for s in self._shards]
        for r, n in zip(self._records, sizes):
            if n != r["samples"]:
                raise ValueError(f"{self.root / r['name']} has {n} samples, the manifest says {r['samples']}")
        self._offsets = torch.tensor([0] + list(np.cumsum(sizes)), dtype=torch.int64)

    # ------------------------------------------------------------------ metadata
    @property
    def tasks(self) -> list[str]:
        """Task names; ``task_id`` indexes this list."""
        return [t["name"] for t in self.manifest["tasks"]]

    def descriptions(self, task_id: int) -> list[str]:
        """Natural-language descriptions of task ``task_id``."""
        return list(self.manifest["tasks"][int(task_id)]["descriptions"])

    @property
    def config(self) -> dict[str, Any]:
        return self.manifest.get("config") or {}

    @property
    def layout(self) -> dict[str, Any]:
        return self.manifest.get("layout") or {}

    @property
    def num_views(self) -> int:
        return int(self._shards[0][keys.VIEWS, keys.DEPTH].shape[1]) if self._shards else 0

    def provenance(self, index: int) -> dict[str, Any]:
        """Where sample ``index`` came from: ``{task, episode, step}`` for MetaWorld builds,
        ``{scene, timestamp}`` for RH20T conversions (when the layout records them)."""
        layout = self.layout
        if layout.get("source") == "metaworld":
            cfg = PretrainDataConfig.from_dict(self.config)
            t, e, f = cfg.locate(self._global_index(index))
            return {"task": cfg.tasks[t], "episode": e, "step": f * cfg.frame_stride}
        shard, local = self._locate(torch.tensor([index]))
        manifest = read_manifest(self.root / self._records[int(shard[0])]["name"])
        samples = manifest.get("samples")
        return dict(samples[int(local[0])]) if samples else {}

    # ------------------------------------------------------------------ indexing
    def __len__(self) -> int:
        return int(self._offsets[-1])

    @property
    def batch_size(self) -> torch.Size:
        return torch.Size([len(self)])

    def _global_index(self, index: int) -> int:
        # samples of an incomplete build are numbered by their shard's first_sample
        shard, local = self._locate(torch.tensor([index]))
        return int(self._records[int(shard[0])]["first_sample"]) + int(local[0])

    def _locate(self, idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        n = len(self)
        if idx.numel() and (int(idx.min()) < -n or int(idx.max()) >= n):
            raise IndexError(f"index out of range for a data set of {n} samples")
        idx = torch.where(idx < 0, idx + n, idx)
        shard = torch.searchsorted(self._offsets, idx, right=True) - 1
        return shard, idx - self._offsets[shard]

    def __getitem__(self, index: int | slice | Sequence[int] | torch.Tensor) -> TensorDict:
        if isinstance(index, (int, np.integer)) or (isinstance(index, torch.Tensor) and index.dim() == 0):
            shard, local = self._locate(torch.tensor([int(index)]))
            return self._shards[int(shard[0])][int(local[0])].to_tensordict()
        if isinstance(index, slice):
            index = torch.arange(len(self))[index]
        idx = torch.as_tensor(index, dtype=torch.int64).reshape(-1)
        shard, local = self._locate(idx)
        parts, positions = [], []
        for s in torch.unique(shard).tolist():
            where = (shard == s).nonzero().flatten()
            parts.append(self._shards[s][local[where]].to_tensordict())
            positions.append(where)
        if not parts:
            return self._shards[0][torch.zeros(0, dtype=torch.int64)].to_tensordict()
        out = torch.cat(parts) if len(parts) > 1 else parts[0]
        order = torch.cat(positions)
        if len(parts) > 1 or not bool((order == torch.arange(len(order))).all()):
            inverse = torch.empty_like(order)
            inverse[order] = torch.arange(len(order))
            out = out[inverse]
        return out

    def __getitems__(self, indices: Sequence[int]) -> TensorDict:
        """Batched read for ``torch.utils.data.DataLoader`` (one memmap gather per shard)."""
        return self[list(indices)]

    def get_batch(self, idx: torch.Tensor) -> TensorDict:
        """``self[idx]`` (the hook ``clar_rl.train.fetch_batch`` looks for)."""
        return self[idx]

    @staticmethod
    def collate(batch: TensorDictBase | Sequence[TensorDictBase]) -> TensorDictBase:
        """DataLoader ``collate_fn``: a batched TensorDict passes through, a list of samples is stacked."""
        if isinstance(batch, TensorDictBase):
            return batch
        return torch.stack(list(batch))

    def __iter__(self):
        for i in range(len(self)):
            yield self[i]

    # ------------------------------------------------------------------ integrity / export
    def verify(self) -> list[str]:
        """Problems found (empty list = all good): every shard file against its manifest's sha256,
        and every shard manifest against the sha256 the top-level manifest recorded for it."""
        problems = []
        for r in self._records:
            directory = self.root / r["name"]
            try:
                manifest = read_manifest(directory)
            except (FileNotFoundError, json.JSONDecodeError) as err:
                problems.append(f"{r['name']}: unreadable manifest ({err})")
                continue
            if sha256_file(directory / MANIFEST_NAME) != r.get("manifest_sha256"):
                problems.append(f"{r['name']}/{MANIFEST_NAME}: sha256 differs from the top-level manifest")
            checksums = manifest.get("checksums", {})
            present = set(_shard_files(directory))
            problems += [f"{r['name']}/{f}: missing" for f in sorted(set(checksums) - present)]
            problems += [f"{r['name']}/{f}: not in the shard manifest" for f in sorted(present - set(checksums))]
            problems += [
                f"{r['name']}/{f}: sha256 mismatch"
                for f, digest in sorted(checksums.items())
                if f in present and sha256_file(directory / f) != digest
            ]
        return problems

    def replay_buffer(self, batch_size: int, *, scratch_dir: str | os.PathLike | None = None, sampler=None, **kwargs):
        """A torchrl ``TensorDictReplayBuffer`` over a ``LazyMemmapStorage`` holding every sample.

        The samples are copied shard by shard into the storage (``scratch_dir``: where its memmap
        lives; ``None`` = a temporary directory), so this doubles the disk use; prefer indexing the
        data set directly (or a DataLoader) for large builds.
        """
        from torchrl.data import LazyMemmapStorage, TensorDictReplayBuffer

        rb = TensorDictReplayBuffer(
            storage=LazyMemmapStorage(len(self), scratch_dir=scratch_dir), sampler=sampler, batch_size=batch_size, **kwargs
        )
        for shard in self._shards:
            rb.extend(shard.to_tensordict())
        return rb

    def __repr__(self) -> str:
        return f"PretrainDataset(root={str(self.root)!r}, samples={len(self)}, shards={len(self._shards)}, tasks={len(self.tasks)})"
