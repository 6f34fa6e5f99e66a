"""Configuration of a MetaWorld pre-training data set (:class:`PretrainDataConfig`, stored in its
manifest), of one build call (:class:`PretrainBuildConfig`) and of the streaming source
(:class:`StreamConfig`: the same data fields, episodes without end); :class:`BuildSummary`: what a
build did.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from clar_rl.core import Config, setting
from clar_rl.envs.backend import DEFAULT_BACKEND
from clar_rl.envs.sites import MUJOCO_SITEGROUP, check_sitegroup


@dataclass(frozen=True)
class CameraRandomization(Config):
    """Look-at cameras sampled around the workspace, independently per view and per sample: at
    ``target + radius * (cos(el) cos(az), cos(el) sin(az), sin(el))`` (world frame, metres), looking at
    ``target`` plus a uniform jitter in ``[-target_jitter, target_jitter]^3``, world +z "up" (no roll).

    ``azimuth_deg`` (from the world +x axis in the table plane; default: the robot's half-circle, where
    MetaWorld's ``corner*`` cameras sit), ``elevation_deg`` (above the table plane) and ``radius`` are
    ``(low, high)`` ranges; ``target``: MetaWorld's table centre by default; ``fovy_deg``: every view's
    vertical field of view (``None``: the task model's ``corner`` camera's, 45 degrees in MetaWorld v3).
    """

    azimuth_deg: tuple[float, float] = (-180.0, 0.0)
    elevation_deg: tuple[float, float] = (20.0, 60.0)
    radius: tuple[float, float] = (1.0, 1.6)
    target: tuple[float, float, float] = (0.0, 0.6, 0.0)
    target_jitter: float = 0.05
    fovy_deg: float | None = None

    NAME = "camera"

    def __post_init__(self) -> None:
        from clar_rl.core import check_number

        # elevation within [-89, 89]: at +-90 the look-at direction is parallel to "up" (no defined roll)
        for name, limits in (("azimuth_deg", {}), ("elevation_deg", {"low": -89.0, "high": 89.0}),
                             ("radius", {"low": 0.0, "low_open": True})):
            value = getattr(self, name)
            if not isinstance(value, (list, tuple)) or len(value) != 2:
                raise ValueError(f"camera.{name} must be (low, high), got {value!r}")
            lo, hi = (check_number(f"camera.{name}", v, **limits) for v in value)
            if not lo <= hi:
                raise ValueError(f"camera.{name} must be (low, high) with low <= high, got {(lo, hi)}")
        if not isinstance(self.target, (list, tuple)) or len(self.target) != 3:
            raise ValueError(f"camera.target must be (x, y, z) in world metres, got {self.target!r}")
        for v in self.target:
            check_number("camera.target", v)
        check_number("camera.target_jitter", self.target_jitter, low=0.0)
        if check_number("camera.fovy_deg", self.fovy_deg, low=0.0, high=180.0, low_open=True,
                        none="the corner camera's") == 180.0:
            raise ValueError("camera.fovy_deg must be in (0, 180), got 180")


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
    """Everything that defines the content of a MetaWorld pre-training data set (stored in its
    manifest; a resume with another is refused). Equal configs write equal samples (same render device).

    Args:
        tasks: MetaWorld task names (without ``-v3``; empty: the 35 ``PRETRAIN_TASKS``), in the order
            of the manifest's task list.
        steps_per_episode: env steps of an episode (1..200, the paper's episode length).
        frame_stride: keep the observation after every ``frame_stride``-th step (and the reset's):
            ``ceil(steps_per_episode / frame_stride)`` samples per episode.
        num_views: cameras per sample (at most the model's 6); ``image_size``: their square side.
        num_points: points per fused cloud (FPS).
        action_noise: std of the Gaussian added to the expert's action (then clipped to [-1, 1]).
        perturb_prob, perturb_steps: per-step probability of a burst of uniformly random actions,
            and its length in steps.
        seed: root seed of every random draw; ``shard_size``: samples per shard (the last may be smaller).
        max_depth: optional far limit of the depth used for the cloud, metres.
        backend: physics, ``cpu`` (C MuJoCo), ``warp`` (mujoco-warp on the render device) or
            ``auto`` (warp on a GPU when every task is ported), resolved (:meth:`resolved`) before
            it is compared or stored.
        sitegroup: site groups drawn, MuJoCo's ``mjvOption.sitegroup`` (:mod:`clar_rl.envs.sites`).
    """

    episodes_per_task: int = 1
    shard_size: int = 512

    NAME = "pre-training data"

    def __post_init__(self) -> None:
        from clar_rl.core import check_int, check_number
        from clar_rl.envs import PRETRAIN_TASKS, normalize_task
        from clar_rl.envs.backend import Backend
        from clar_rl.ops import check_num_points

        tasks = tuple(normalize_task(t) for t in (self.tasks or PRETRAIN_TASKS))
        object.__setattr__(self, "tasks", tasks)
        object.__setattr__(self, "sitegroup", check_sitegroup(self.sitegroup))
        self.groups_from_mappings()
        if len(set(self.tasks)) != len(self.tasks):
            raise ValueError(f"tasks must be distinct, got {list(self.tasks)}")
        check_num_points(self.num_points)
        for name in ("episodes_per_task", "frame_stride", "num_views", "image_size", "shard_size"):
            check_int(name, getattr(self, name), low=1)
        check_int("steps_per_episode", self.steps_per_episode, low=1, high=200)  # the paper's episodes
        check_int("seed", self.seed, low=0)
        check_number("action_noise", self.action_noise, low=0.0)
        check_number("perturb_prob", self.perturb_prob, low=0.0, high=1.0)
        check_int("perturb_steps", self.perturb_steps, low=0)
        check_number("max_depth", self.max_depth, low=0.0, low_open=True, none="no far limit")
        Backend.check(self.backend)

    @classmethod
    def _fill(cls, d: dict[str, Any]) -> dict[str, Any]:
        """``camera: null`` (YAML): the default cameras."""
        return {k: v for k, v in d.items() if not (k == "camera" and v is None)}

    def resolved(self, device: str | None = None) -> PretrainDataConfig:
        """This config with ``backend`` resolved (``"cpu"`` or ``"warp"``) for the render ``device``
        (``None``: GPU if Warp sees one) and every task; ``ValueError`` for ``backend="warp"`` with a
        task that is not ported (names it)."""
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
    """One build (or resume) of a pre-training data set (:func:`clar_rl.data.run_pretrain_build`), flat
    as ``recipes/config/build_pretrain_data.yaml``: ``data`` (inline) and run options.

    Args:
        out_dir: the data set's folder (created; an existing build there is resumed).
        device: render device (``None``: ``cuda`` when Warp sees a GPU, else ``cpu``); FPS, and the
            physics on the warp backend, run there too.
        num_envs: episodes stepped together and rendered by one batched WarpScene call.
        max_shards: build at most this many missing shards, then return; ``None``: all.
        num_threads: torch intra-op threads during the build (restored after); ``None``: unchanged.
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
        from clar_rl.core import check_bool, check_int

        if not isinstance(self.out_dir, (str, Path)) or not str(self.out_dir):
            raise ValueError(f"out_dir must be a folder path, got {self.out_dir!r}")
        object.__setattr__(self, "out_dir", str(self.out_dir))
        self.groups_from_mappings()
        for name, low, none in (("num_envs", 1, None), ("max_shards", 0, "no limit"),
                                ("num_threads", 1, "the current torch setting")):
            object.__setattr__(self, name, check_int(name, getattr(self, name), low=low, none=none))
        if self.device is not None and not isinstance(self.device, str):
            raise ValueError(f"device must be a torch device name (cpu, cuda, cuda:1) or null, got {self.device!r}")
        object.__setattr__(self, "progress", check_bool("progress", self.progress))


@dataclass(frozen=True)
class StreamConfig(SampleFields):
    """What the streaming source (:class:`clar_rl.data._stream.StreamingPretrainSource`) renders: the
    builder's data fields (as in :class:`PretrainDataConfig`; ``tasks=()``: the 35 ``PRETRAIN_TASKS``)
    plus the stream's own.

    Args:
        worlds: episodes of one task rolled out together (one batched render).
        views_per_episode: camera sets (``num_views`` views each) drawn per episode and held for it;
            every kept frame is rendered from each.
        random_action_frac: probability that an episode acts uniformly at random throughout.
        mix_chunks: chunks (one task each) pooled and shuffled before they are cut into batches.
    """

    steps_per_episode: int = 60
    worlds: int = 16
    views_per_episode: int = 1
    random_action_frac: float = 0.1
    mix_chunks: int = 4

    NAME = "stream"

    def __post_init__(self) -> None:
        self.groups_from_mappings()
        from clar_rl.core import check_int, check_number

        for name in ("worlds", "views_per_episode", "mix_chunks"):
            check_int(name, getattr(self, name), low=1)
        check_number("random_action_frac", self.random_action_frac, low=0.0, high=1.0)
        object.__setattr__(self, "tasks", self.data_config().tasks)  # normalised, and every other field checked

    def data_config(self) -> PretrainDataConfig:
        """The builder's config of the same data (``episodes_per_task`` = ``worlds``)."""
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
    """What a build did: counts, bytes on disk, wall time of this call."""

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

    def table(self) -> str:
        """Markdown table of the summary."""
        rate = self.built_samples / self.seconds if self.built_samples and self.seconds > 0 else 0.0
        rows = [("physics backend", self.backend)] if self.backend else []
        rows += [("samples", self.samples),
                 ("shards", f"{self.shards} ({self.shards_built} built, {self.shards_skipped} already complete)"),
                 ("bytes", f"{self.bytes} ({self.bytes / 2**20:.1f} MiB)"), ("seconds", f"{self.seconds:.1f}"),
                 ("samples/s (this run)", f"{rate:.2f}"), ("complete", self.complete), ("out_dir", self.out_dir)]
        return "\n".join(["| field | value |", "|---|---|"] + [f"| {k} | {v} |" for k, v in rows])
