"""Configuration of a MetaWorld pre-training data set and the summary of a build.

:class:`PretrainDataConfig` is everything that defines the content of a build (stored in its
manifest, compared on resume); :class:`CameraRandomization` the random look-at cameras of its
views; :class:`PretrainBuildConfig` one build call (output folder, data config and run options:
what ``recipes/build_pretrain_data.py`` checks its flat YAML into); :class:`BuildSummary` what one
build call did. The builder is :mod:`clar_rl.data._pretrain`,
the on-disk format :mod:`clar_rl.data._shards`. :class:`StreamConfig` is the streaming source's
(:mod:`clar_rl.data._stream`): the same data fields, episodes without end.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from clar_rl.core import Config, setting
from clar_rl.envs.backend import DEFAULT_BACKEND
from clar_rl.envs.sites import MUJOCO_SITEGROUP, check_sitegroup

__all__ = ["CameraRandomization", "PretrainDataConfig", "PretrainBuildConfig", "StreamConfig", "BuildSummary"]


@dataclass(frozen=True)
class CameraRandomization(Config):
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

    NAME = "camera"

    def validate(self) -> None:
        from clar_rl.core import check_number

        for name in ("azimuth_deg", "elevation_deg", "radius"):
            value = getattr(self, name)
            if not isinstance(value, (list, tuple)) or len(value) != 2:
                raise ValueError(f"camera.{name} must be (low, high), got {value!r}")
            lo, hi = (check_number(f"camera.{name}", v) for v in value)
            if not lo <= hi:
                raise ValueError(f"camera.{name} must be (low, high) with low <= high, got {(lo, hi)}")
        if not isinstance(self.target, (list, tuple)) or len(self.target) != 3:
            raise ValueError(f"camera.target must be (x, y, z) in world metres, got {self.target!r}")
        for v in self.target:
            check_number("camera.target", v)
        check_number("camera.target_jitter", self.target_jitter, low=0.0)
        check_number("camera.fovy_deg", self.fovy_deg, low=0.0, high=180.0, low_open=True, none="the corner camera's")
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
class SampleFields(Config):
    """The fields that define rendered pre-training samples, shared by a disk build
    (:class:`PretrainDataConfig`, where each is described) and the stream (:class:`StreamConfig`)."""

    tasks: tuple[str, ...] = ()
    steps_per_episode: int = 40
    frame_stride: int = 4
    num_views: int = 2
    image_size: int = 128
    num_points: int = 1024
    action_noise: float = 0.1
    perturb_prob: float = 0.05
    perturb_steps: int = 5
    camera: CameraRandomization = field(default_factory=CameraRandomization)
    seed: int = 0
    max_depth: float | None = None
    backend: str = DEFAULT_BACKEND
    sitegroup: tuple[int, ...] = MUJOCO_SITEGROUP

    @property
    def frames_per_episode(self) -> int:
        return math.ceil(self.steps_per_episode / self.frame_stride)


@dataclass(frozen=True)
class PretrainDataConfig(SampleFields):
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
            backend that ran.
        sitegroup: site groups drawn into the views and clouds, MuJoCo's ``mjvOption.sitegroup``
            (default ``(1, 1, 1, 0, 0, 0)``: goal markers and arm spheres, as MuJoCo's renderer
            draws them; see :mod:`clar_rl.envs.sites`).
    """

    episodes_per_task: int = 1
    shard_size: int = 512

    NAME = "pre-training data"

    def __post_init__(self) -> None:
        from clar_rl.envs import PRETRAIN_TASKS, normalize_task

        tasks = tuple(normalize_task(t) for t in (self.tasks or PRETRAIN_TASKS))
        object.__setattr__(self, "tasks", tasks)
        object.__setattr__(self, "sitegroup", check_sitegroup(self.sitegroup))
        self.groups_from_mappings()
        self.validate()

    @classmethod
    def _fill(cls, d: dict[str, Any]) -> dict[str, Any]:
        """``camera: null`` (YAML): the default cameras."""
        return {k: v for k, v in d.items() if not (k == "camera" and v is None)}

    def validate(self) -> None:
        if len(set(self.tasks)) != len(self.tasks):
            raise ValueError(f"tasks must be distinct, got {list(self.tasks)}")
        from clar_rl.ops import check_num_points

        check_num_points(self.num_points)
        for name in ("episodes_per_task", "steps_per_episode", "frame_stride", "num_views", "image_size", "shard_size", "seed"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
                raise ValueError(f"{name} must be an integer, got {value!r} ({type(value).__name__})")
            if name != "seed" and value < 1:
                raise ValueError(f"{name} must be >= 1, got {value}")
        if not 1 <= self.steps_per_episode <= 200:
            raise ValueError(f"steps_per_episode must be in [1, 200] (the paper's episodes), got {self.steps_per_episode}")
        from clar_rl.core import check_int, check_number

        check_number("action_noise", self.action_noise, low=0.0)
        check_number("perturb_prob", self.perturb_prob, low=0.0, high=1.0)
        check_int("perturb_steps", self.perturb_steps, low=0)
        if self.seed < 0:
            raise ValueError(f"seed must be >= 0, got {self.seed}")
        check_number("max_depth", self.max_depth, low=0.0, low_open=True, none="no far limit")
        self.camera.validate()
        from clar_rl.envs.backend import Backend

        Backend.check(self.backend)

    def resolved(self, device: str | None = None) -> PretrainDataConfig:
        """This config with ``backend`` resolved for ``device`` (the render device; ``None``: GPU if
        Warp sees one) and every task: ``"cpu"`` or ``"warp"``
        (:meth:`clar_rl.envs.backend.Backend.parse`).

        Raises:
            ValueError: ``backend="warp"`` with a task that is not ported (names it).
        """
        from clar_rl.envs.backend import Backend

        return dataclasses.replace(self, backend=Backend.parse(self.backend, self.tasks, device))

    # ------------------------------------------------------------------ layout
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



@dataclass(frozen=True)
class PretrainBuildConfig(Config):
    """One build (or resume) of a MetaWorld pre-training data set: :func:`clar_rl.data._pretrain.run`.

    Flat as ``recipes/config/build_pretrain_data.yaml`` is (:meth:`from_dict`): ``data`` holds the
    fields that define the content (:class:`PretrainDataConfig`, stored in the manifest), the others
    are run options, not part of the data set's config.

    Args:
        out_dir: the data set's folder (created; an existing build there is resumed).
        data: :class:`PretrainDataConfig` (a mapping of its fields is converted).
        device: render device (``None``: ``cuda`` when Warp sees a GPU, else ``cpu``); depth to
            points and FPS run there too, and so does the physics on the warp backend.
        num_envs: episodes stepped together (cpu: that many C MuJoCo envs; warp: the worlds of
            one env) and rendered by one batched WarpScene call.
        max_shards: build at most this many missing shards, then return (the data set stays
            incomplete and a later call resumes); ``None``: all.
        num_threads: torch intra-op threads during the build (restored afterwards); ``None`` keeps
            the current setting. On a busy CPU, 1 avoids thread oversubscription in FPS.
        progress: tqdm bar over samples.
    """

    out_dir: str = setting(missing="name the data set's folder, e.g. out_dir=data/pretrain_small")
    data: PretrainDataConfig = setting(factory=PretrainDataConfig, inline=True)
    device: str | None = None
    num_envs: int = 8
    max_shards: int | None = None
    num_threads: int | None = None
    progress: bool = True

    #: run options: the fields that are not the data set's
    RUNTIME = ("device", "num_envs", "max_shards", "num_threads", "progress")
    NAME = "build_pretrain_data"

    def __post_init__(self) -> None:
        """Every field is checked here, before anything is written (errors name the field)."""
        from clar_rl.core import check_bool, check_int

        if not isinstance(self.out_dir, (str, Path)) or not str(self.out_dir):
            raise ValueError(f"out_dir must be a folder path, got {self.out_dir!r}")
        object.__setattr__(self, "out_dir", str(self.out_dir))
        self.groups_from_mappings()
        object.__setattr__(self, "num_envs", check_int("num_envs", self.num_envs, low=1))
        object.__setattr__(self, "max_shards", check_int("max_shards", self.max_shards, low=0, none="no limit"))
        object.__setattr__(self, "num_threads", check_int("num_threads", self.num_threads, low=1,
                                                          none="the current torch setting"))
        if self.device is not None and not isinstance(self.device, str):
            raise ValueError(f"device must be a torch device name (cpu, cuda, cuda:1) or null, got {self.device!r}")
        object.__setattr__(self, "progress", check_bool("progress", self.progress))


@dataclass(frozen=True)
class StreamConfig(SampleFields):
    """What the streaming pre-training source (:class:`clar_rl.data._stream.StreamingPretrainSource`)
    renders: the builder's data fields (same meaning as :class:`PretrainDataConfig`'s) plus the
    stream's own. Runtime settings (device, DDP rank, prefetch depth) are not part of it.

    Args:
        tasks: task names (``()``: the 35 ``PRETRAIN_TASKS``, the tasks the paper does not evaluate).
        worlds: episodes of one task rolled out together (the worlds of its env, one batched render).
        steps_per_episode, frame_stride, num_views, image_size, num_points, action_noise,
            perturb_prob, perturb_steps, camera, max_depth, sitegroup: as in
            :class:`PretrainDataConfig`.
        views_per_episode: camera sets (of ``num_views`` random views each) drawn per episode, held
            for the whole episode; every kept frame is rendered from each, so a kept frame gives
            ``views_per_episode`` samples of one state.
        random_action_frac: probability that an episode acts uniformly at random throughout
            (states off the expert's path); the others are the expert's actions with noise and bursts.
        mix_chunks: chunks (one task each, consecutive tasks) pooled and shuffled before they are
            cut into batches, so a batch mixes tasks and episodes.
        seed: root seed. Training episode ``k`` of a task starts and is perturbed exactly as the
            builder's episode ``k`` of that task with the same seed; the held-out episodes come from
            separate streams.
        backend: physics, ``cpu | warp | auto`` (auto: warp on a GPU when every task is ported).
    """

    steps_per_episode: int = 60
    worlds: int = 16
    views_per_episode: int = 1
    random_action_frac: float = 0.1
    mix_chunks: int = 4

    NAME = "stream"

    def __post_init__(self) -> None:
        self.groups_from_mappings()
        for name in ("worlds", "views_per_episode", "mix_chunks"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
        from clar_rl.core import check_number

        check_number("random_action_frac", self.random_action_frac, low=0.0, high=1.0)
        object.__setattr__(self, "tasks", self.data_config().tasks)  # normalised, and every other field checked

    def data_config(self) -> PretrainDataConfig:
        """The builder's config of the same data (``episodes_per_task`` = ``worlds``: one chunk per
        task), the config the builder's shared functions read."""
        shared = {f.name: getattr(self, f.name) for f in dataclasses.fields(SampleFields)}
        return PretrainDataConfig(**{**shared, "tasks": tuple(self.tasks)}, episodes_per_task=self.worlds)

    @property
    def samples_per_episode(self) -> int:
        return self.frames_per_episode * self.views_per_episode

    @classmethod
    def _fill(cls, d: dict[str, Any]) -> dict[str, Any]:
        """Entries that are ``None`` (the YAML's ``data.stream``) take the defaults."""
        return {k: v for k, v in d.items() if v is not None}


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
