"""Expert demonstrations for behaviour cloning: collection, storage, loading.

Layout of a demo set (``out_dir``)::

    manifest.json                  the set's identity (:data:`MATCH_FIELDS`: cameras and their
                                   randomisation, image size, points, crop, colors, steps, expert,
                                   physics backend, clouds: false = no point_cloud stored)
    <task>/shard_00000/data/       memory-mapped TensorDict of the episodes kept in round 0, (e, T):
        point_cloud       (e, T, N, 3|6) float32 world metres (observation the action was taken on;
                                         absent in a set collected with clouds=false)
        point_cloud_num_valid (e, T) int64 (absent with clouds=false)
        robot_state       (e, T, 4)  float32 hand xyz + normalised finger opening
        state             (e, T, 39) float32 MetaWorld observation
        action            (e, T, 4)  float32 the expert's action, in [-1, 1]
        success           (e, T)     bool    the episode has succeeded by the end of that step
        step              (e, T)     int64   step index 0..T-1
        episode           (e, T)     int64   index of the episode among the task's kept episodes
        seed              (e, T)     int64   the episode's seed (clar_rl.rollout.demo_seeds)
        task_id           (e, T)     int64   index of the task in clar_rl.envs.ALL_TASKS
      shard_00000/manifest.json    seeds tried in that round and which were kept; sha256 and size of
                                   every file (:func:`~clar_rl.storage.store.write_data_shard`);
                                   each kept episode's sha256
    <task>/manifest.json           the task is complete: attempts, kept, acceptance rate
    .lock                          held by the collection writing the set

A set or shard that lacks what this code records is refused (:class:`~clar_rl.storage.store.OlderArtifact`).
Episodes are kept only if the expert succeeds at some step; seeds are tried in order
(``demo_seeds(task, n, offset)``), so the kept set does not depend on how many envs ran at once, and
an interrupted collection resumes at the first incomplete round.
"""

from __future__ import annotations

import hashlib
import json
import shlex
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict

from clar_rl.core import Config, check_bool, check_int, keys, setting
from clar_rl.envs import ALL_TASKS, EVAL_TASKS, METAWORLD_MAX_PATH_LENGTH, normalize_task
from clar_rl.envs.backend import DEFAULT_BACKEND, Backend
from clar_rl.envs.sites import MUJOCO_SITEGROUP
from clar_rl.ops import CameraRandomization
from clar_rl.policies import GROUPING_CACHE_KIND
from clar_rl.storage.manifest import MANIFEST_NAME, read_manifest, write_manifest
from clar_rl.storage.store import (ArtifactMismatch, CorruptArtifact, FolderLock, ForeignFolder, OlderArtifact,
                                   check_identity, check_owned_dir, clear_owned_dir, data_records, read_memmap_dir,
                                   remove_stale_tmp, write_data_shard)
from clar_rl.transforms import CloudSpec

DEMO_FORMAT_VERSION = 1
EXPERT = "metaworld.policies.ENV_POLICY_MAP scripted expert, actions clipped to [-1, 1]"
#: the fields of a demo set that must match a request for it to be reused
MATCH_FIELDS = ("cameras", "height", "width", "num_points", "crop", "colors", "steps", "expert", "format_version",
                "backend", "sitegroup", "camera_randomization", "clouds")
#: the identity fields a collection command carries, in its order
COMMAND_FIELDS = ("cameras", "height", "width", "num_points", "steps", "colors", "backend", "sitegroup", "clouds", "crop",
                  "camera_randomization")
#: what a shard's manifest records besides its counts (written by :func:`_write_shard`)
SHARD_RECORDS = ("checksums", "bytes", "episode_sha256")

DEMO_KIND = "clar_rl.demos"
DEMO_TASK_KIND = "clar_rl.demos.task"
DEMO_SHARD_KIND = "clar_rl.demos.shard"
#: the caches a behaviour-cloning run keeps beside a demo set: a frozen encoder's features
#: (``<task>/features/``) and a trained encoder's grouping (``<task>/patches/``, :data:`GROUPING_CACHE_KIND`)
FEATURE_CACHE_KIND = "clar_rl.bc.features"
#: every path of a demo set (``clar_rl.storage.store.check_owned_dir`` patterns): its manifest, and per task
#: folder (named after its task) the task's manifest, its shards and the caches kept beside them
DEMO_FILES = ("manifest.json", ".hydra_run/*",
              *(f"{t}/{rel}" for t in ALL_TASKS for rel in ("manifest.json", "shard_*/manifest.json", "shard_*/data/*",
                                                            "features/*", "patches/*")))
DEMO_KINDS = (DEMO_KIND, DEMO_TASK_KIND, DEMO_SHARD_KIND, FEATURE_CACHE_KIND, GROUPING_CACHE_KIND)


class MissingDemos(FileNotFoundError):
    """The demo set (or a task in it) has not been collected."""


class DemoSetMismatch(ArtifactMismatch):
    """A demo set exists but was made with different settings than requested."""


class NotEnoughDemos(RuntimeError):
    """A task's expert did not succeed often enough within ``max_attempts`` (names the task)."""


#: the recorded fields of every shard (shape after the (e, T) batch; None: any size)
SHARD_FIELDS = {keys.POINT_CLOUD: (None, None), keys.POINT_CLOUD_NUM_VALID: (), keys.ROBOT_STATE: (4,),
                keys.STATE: (39,), "action": (4,), keys.SUCCESS: (), "step": (), "episode": (), "seed": (),
                keys.TASK_ID: ()}
#: the fields a set collected with ``clouds=false`` does not store
CLOUD_FIELDS = (keys.POINT_CLOUD, keys.POINT_CLOUD_NUM_VALID)


def check_tasks(tasks: Any, name: str = "tasks") -> list[str]:
    """A non-empty list of distinct canonical task names (``ValueError`` naming the field otherwise);
    the bare string ``"main"`` is the paper's 15 :data:`clar_rl.envs.EVAL_TASKS` (expanded only here)."""
    if isinstance(tasks, str) and tasks == "main":
        tasks = list(EVAL_TASKS)
    tasks = [tasks] if isinstance(tasks, str) else list(tasks or [])
    if not tasks:
        raise ValueError(f"{name} is empty: name at least one task, e.g. {name}=[reach], or {name}=main for the "
                         f"15 evaluation tasks; valid names: {', '.join(ALL_TASKS)}")
    tasks = [normalize_task(t) for t in tasks]
    dup = sorted({t for t in tasks if tasks.count(t) > 1})
    if dup:
        raise ValueError(f"{name} lists {dup} more than once")
    return tasks


@dataclass
class DemoConfig(Config):
    """What to collect (``recipes/config/collect.yaml``). The cloud settings are flat fields;
    :attr:`cloud` is them as one checked :class:`~clar_rl.transforms.CloudSpec`."""

    NAME = "collect"

    tasks: list[str] = setting()
    out_dir: str = "data/demos"
    episodes: int = 30          # kept (successful) episodes per task
    steps: int = setting(200, identity=lambda c: int(c.steps))  # steps per episode
    cameras: list[str] = setting(factory=lambda: ["corner"], identity=True)
    height: int = setting(128, identity=True)
    width: int = setting(128, identity=True)
    num_points: int = setting(1024, identity=True)
    crop: dict | None = setting(None, identity=True)
    colors: bool = setting(False, identity=True)
    envs_per_task: int = 0      # episodes tried per task per round; 0: episodes + 20 %
    max_attempts: int = 0       # per task; 0: 3 x episodes
    num_workers: int = 1
    device: str | None = None   # render device (and the warp backend's physics device)
    fps_backend: str = "auto"
    # physics: cpu (C MuJoCo) | warp (mujoco-warp) | auto (warp on a GPU); recorded as resolved
    backend: str = setting(DEFAULT_BACKEND, identity=lambda c: c.physics_backend())
    sitegroup: list[int] = setting(factory=lambda: list(MUJOCO_SITEGROUP), identity=True)  # sites drawn (MuJoCo's)
    # cameras orbited by drawn offsets, per episode or per step (clar_rl.data.demo_cameras); None: as named
    camera_randomization: CameraRandomization | None = setting(
        None, identity=lambda c: c.camera_randomization and c.camera_randomization.to_dict())
    # false: render nothing and store no point cloud (the state row, encoder.kind=state, reads only the
    # simulator state: collection runs at physics speed); the cloud fields above are then only recorded
    clouds: bool = setting(True, identity=True)

    def __post_init__(self) -> None:
        from clar_rl.ops import FPS_BACKENDS

        self.tasks = check_tasks(self.tasks)
        self.camera_randomization = CameraRandomization.from_any(self.camera_randomization)
        self.backend = Backend.check(self.backend)
        if self.fps_backend not in FPS_BACKENDS:
            raise ValueError(f"fps_backend must be one of {FPS_BACKENDS}, got {self.fps_backend!r}")
        self.episodes = check_int("episodes", self.episodes, low=1)
        self.steps = check_int("steps", self.steps, low=1, high=METAWORLD_MAX_PATH_LENGTH)
        self.envs_per_task = check_int("envs_per_task", self.envs_per_task, low=0)
        self.max_attempts = check_int("max_attempts", self.max_attempts, low=0)
        self.num_workers = check_int("num_workers", self.num_workers, low=1)
        self.clouds = check_bool("clouds", self.clouds)
        if not self.clouds and self.camera_randomization is not None:
            raise ValueError("camera_randomization moves the cameras of rendered clouds, but clouds=false renders "
                             "none: drop one of them")
        cloud = CloudSpec.from_fields(self).check_tasks(self.tasks)
        # the flat fields as the spec normalised them (lists: what Hydra and the manifest hold)
        for name, value in cloud.to_dict().items():
            setattr(self, name, value)

    @property
    def cloud(self) -> CloudSpec:
        """The cloud settings as one :class:`~clar_rl.transforms.CloudSpec`."""
        return CloudSpec.from_fields(self)

    def physics_backend(self) -> Backend:
        """The backend the collection runs: ``backend`` with ``"auto"`` resolved for all ``tasks``."""
        return Backend.parse(self.backend, self.tasks, self.device)

    def identity(self) -> dict[str, Any]:
        """The fields that define the data (compared on reuse): those marked ``identity`` (``backend``
        resolved: the two physics' trajectories differ), the expert and the format."""
        return {**super().identity(), "expert": EXPERT, "format_version": DEMO_FORMAT_VERSION}


def _hydra_value(path: str | Path) -> str:
    """A path as a Hydra override value: as it is when plain, else single-quoted."""
    text = str(path)
    if text and all(c.isalnum() or c in "/._-+~ " for c in text):
        return text
    return "'" + text.replace("\\", "\\\\").replace("'", "\\'") + "'"


def collect_command(out_dir: str | Path, tasks: Sequence[str], episodes: int | None = None, **identity: Any) -> str:
    """The ``recipes/collect.py`` command line that makes this demo set (every identity field given),
    each argument quoted for the shell."""
    parts = [f"out_dir={_hydra_value(out_dir)}", "tasks=[" + ",".join(tasks) + "]"]
    if episodes is not None:
        parts.append(f"episodes={episodes}")
    for k in COMMAND_FIELDS:
        v = identity.get(k)
        if k in ("crop", "camera_randomization"):
            if v:
                parts.append(f"{k}={{" + ",".join(f"{a}:{json.dumps(b)}" for a, b in v.items()).replace(" ", "") + "}")
        elif v is not None and (k != "clouds" or v is False):  # clouds: the default, said only when a set has none
            parts.append(f"{k}=[{','.join(str(x) for x in v)}]" if isinstance(v, (list, tuple))
                         else f"{k}={str(v).lower() if isinstance(v, bool) else v}")
    return "python recipes/collect.py " + " ".join(shlex.quote(p) for p in parts)


def _check_identity(root: Path, stored: dict[str, Any], requested: dict[str, Any], fields: Sequence[str], fix: str) -> None:
    check_identity(stored, requested, what=f"demo set {root} was made with different settings", fields=fields,
                   fix=fix, error=DemoSetMismatch)


def _check_root(root: Path, identity: dict[str, Any]) -> None:
    """Refuse ``root`` if it holds a set made otherwise, or anything (at any depth) a demo set does
    not. Writes nothing."""
    m = read_manifest(root) if (root / MANIFEST_NAME).exists() else None
    if m is not None and m.get("kind") != DEMO_KIND:
        raise ForeignFolder(f"{root} holds a {m.get('kind')!r} artifact, not a demo set: use another out_dir")
    check_owned_dir(root, files=DEMO_FILES, kinds=DEMO_KINDS, what="demo set", doing="write demonstrations into it")
    if m is not None:
        _check_identity(root, read_identity(root), identity, MATCH_FIELDS,
                        "Use another out_dir, or delete it to recollect.")


# status of a task on disk
def _shards(task_dir: Path) -> list[Path]:
    return sorted(p for p in task_dir.glob("shard_*") if p.is_dir())


def _damaged_shard(root: Path, task: str, shard: Path) -> CorruptArtifact:
    """A shard folder without its manifest: damaged after it was written (never skipped: its episodes
    would be served under others' indices)."""
    return CorruptArtifact(f"{shard}: its {MANIFEST_NAME} is missing (the shard was damaged after it was written); "
                           f"its episodes cannot be verified. {_task_redo_hint(root, task)}", shard)


def _task_redo_hint(root: Path, task: str, lead: str = "Recollect the task") -> str:
    """:func:`_redo_hint` with the set's stored settings and kept count, as far as they read."""
    stored = read_identity(root) if (root / MANIFEST_NAME).is_file() else {}
    try:
        kept = read_manifest(root / task)["counts"]["kept"]
    except (OSError, ValueError, KeyError, TypeError):
        kept = None
    return _redo_hint(root, task, stored, kept, lead)


def demo_task_status(root: str | Path, task: str) -> dict[str, Any]:
    """Attempts and kept episodes so far for ``task`` (complete shards; a damaged one raises
    :class:`~clar_rl.storage.store.CorruptArtifact` with the command that recollects the task)."""
    task = normalize_task(task)
    task_dir = Path(root) / task
    ms = []
    for shard in _shards(task_dir):
        if not (shard / MANIFEST_NAME).exists():
            raise _damaged_shard(Path(root), task, shard)
        ms.append(read_manifest(shard))
    return {"attempts": sum(len(m["seeds"]) for m in ms), "kept": sum(sum(m["kept"]) for m in ms),
            "succeeded": sum(sum(m["succeeded"]) for m in ms), "rounds": len(ms),
            "complete": (task_dir / MANIFEST_NAME).exists()}


def episode_digests(episodes: TensorDict) -> list[str]:
    """sha256 of each episode of ``(e, T)`` episodes: every field's bytes, by sorted key."""
    out = []
    names = sorted(episodes.keys(include_nested=True, leaves_only=True), key=str)
    for i in range(episodes.batch_size[0]):
        h = hashlib.sha256()
        for k in names:
            t = episodes.get(k)[i].contiguous()
            h.update(str(k).encode())
            h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
        out.append(h.hexdigest())
    return out


def _write_shard(task_dir: Path, index: int, episodes: TensorDict | None, meta: dict[str, Any]) -> None:
    """Shard ``index`` (:func:`write_data_shard`), its manifest recording each episode's digest
    (``episodes``: ``None`` when the round kept none)."""
    write_data_shard(task_dir / f"shard_{index:05d}", episodes, kind=DEMO_SHARD_KIND,
                     format_version=DEMO_FORMAT_VERSION,
                     extra={**meta, "episode_sha256": [] if episodes is None else episode_digests(episodes)},
                     counts={"kept": int(sum(meta["kept"])), "tried": len(meta["seeds"])})


# collection
def collect_demos(cfg: DemoConfig, *, progress: bool = True) -> dict[str, dict[str, Any]]:
    """Collect ``cfg.episodes`` successful expert episodes of every task (resumable); returns task ->
    {attempts, kept, acceptance, complete, seconds}. Rounds run every unfinished task at once in one
    :class:`~clar_rl.rollout.TaskPool` (``envs_per_task`` slots each); a task is complete once it has
    ``episodes`` kept episodes or ``max_attempts`` tries. One collection at a time writes ``out_dir``
    (its lock); a complete set is only read, without the lock.

    Raises:
        DemoSetMismatch: ``out_dir`` holds a demo set made with other settings (names the fields).
        ForeignFolder: ``out_dir`` holds something that is not a demo set (at any depth).
        FolderLocked: another process is collecting into ``out_dir``.
        NotEnoughDemos: a task cannot reach ``episodes`` kept episodes within ``max_attempts`` (a
            first collection that completed no task leaves ``out_dir`` empty then).
        OSError: the disk is full (the collection resumes once there is space).
    """
    root = Path(cfg.out_dir)
    identity = cfg.identity()
    _check_root(root, identity)  # before the lock: a refused request creates nothing
    done = _complete_summary(cfg, root)
    if done is not None:  # nothing to write: readers never take the writer's lock
        return {**done, "_seconds": 0.0}
    with FolderLock(root, purpose="collecting demonstrations into"):
        _check_root(root, identity)
        first = not (root / MANIFEST_NAME).exists()
        for t in cfg.tasks:
            remove_stale_tmp(root / t, "shard_*")  # interrupted shard writes
        try:
            return _collect(cfg, root, identity, progress)
        except NotEnoughDemos as err:
            # a first collection that completed no task holds nothing worth keeping, and its manifest
            # would refuse the corrected command (e.g. more steps): it leaves the folder empty
            if first and not any((root / t / MANIFEST_NAME).exists() for t in ALL_TASKS):
                clear_owned_dir(root, files=DEMO_FILES, kinds=DEMO_KINDS, what="demo set", spare=[".hydra_run"])
                raise NotEnoughDemos(f"{err}. Nothing was kept: {root} was left empty, so a corrected command "
                                     "starts afresh") from None
            raise


def _complete_summary(cfg: DemoConfig, root: Path) -> dict[str, dict[str, Any]] | None:
    """task -> its finished manifest's counts when every task of ``cfg`` is complete with at least
    ``cfg.episodes`` kept episodes, else ``None``."""
    out = {}
    for t in cfg.tasks:
        s = demo_task_status(root, t)
        if not s["complete"] or s["kept"] < cfg.episodes:
            return None
        m = read_manifest(root / t)
        if m["counts"].get("kept") != s["kept"]:
            return None
        out[t] = {**m["counts"], "acceptance": m["acceptance"], "complete": True}
    return out


def _collect(cfg: DemoConfig, root: Path, identity: dict[str, Any], progress: bool) -> dict[str, dict[str, Any]]:
    from tqdm import tqdm

    from clar_rl.data.demo_cameras import CameraSchedule
    from clar_rl.rollout import TaskPool, demo_seeds

    per_round = cfg.envs_per_task or max(1, cfg.episodes + (cfg.episodes + 4) // 5)
    max_attempts = cfg.max_attempts or 3 * cfg.episodes
    t_start = time.perf_counter()
    while True:
        status = {t: demo_task_status(root, t) for t in cfg.tasks}
        todo = list(cfg.tasks)
        for t in list(todo):
            s = status[t]
            if s["kept"] >= cfg.episodes or s["attempts"] >= max_attempts:
                if not s["complete"] or read_manifest(root / t)["counts"].get("kept") != s["kept"]:
                    if s["kept"] < cfg.episodes:
                        raise NotEnoughDemos(f"{t}: only {s['kept']} of {s['attempts']} expert episodes succeeded "
                                             f"within {cfg.steps} steps; {cfg.episodes} needed (raise max_attempts or "
                                             "lower episodes)")
                    write_manifest(root / t, kind=DEMO_TASK_KIND, format_version=DEMO_FORMAT_VERSION,
                                   counts={k: s[k] for k in ("attempts", "kept", "succeeded")},
                                   extra={"task": t, "acceptance": s["succeeded"] / max(1, s["attempts"]),
                                          "identity": identity, "envs_per_task": per_round})
                todo.remove(t)
        if not todo:
            break
        # one round: per task as many tries as it still needs (at most per_round)
        slots, seeds = [], []
        for t in todo:
            s = status[t]
            n = min(per_round, max_attempts - s["attempts"])
            slots += [t] * n
            seeds += demo_seeds(t, n, offset=s["attempts"])
        cams = None if cfg.camera_randomization is None else \
            CameraSchedule(cfg.camera_randomization, slots, seeds, cfg.cameras, cfg.steps)
        pool = TaskPool(
            slots, cloud=cfg.cloud if cams is None else cfg.cloud.replace(camera_poses=cams.pool_poses),
            fps_backend=cfg.fps_backend, num_workers=cfg.num_workers,
            max_steps=cfg.steps, device=cfg.device, backend=identity["backend"], render=cfg.clouds,
        )
        rec = [*(CLOUD_FIELDS if cfg.clouds else ()), keys.ROBOT_STATE, keys.STATE, "action"]
        try:
            expert = pool.expert()  # on the warp backend the torch port, where the states are
            bar = tqdm(total=cfg.steps, desc=f"collect {len(todo)} task(s) x {per_round}", unit="step", disable=not progress)
            if cams is not None:  # every slot's drawn cameras, from its seed (per step: redrawn after each step)
                cams.apply(pool, 0)
            result = pool.rollout(expert, seeds, cfg.steps, record=rec, progress=bar,
                                  on_step=cams and cams.on_step(pool))
            bar.close()
        finally:
            pool.close()
        fs = result.first_success.unsqueeze(0)  # (T, E): the episode has succeeded by the end of step t
        success_steps = (fs >= 0) & (torch.arange(result.steps).unsqueeze(1) >= fs)
        for t in todo:
            idx = [i for i, s in enumerate(slots) if s == t]
            s = status[t]
            keep = [i for i in idx if bool(result.success[i])][: cfg.episodes - s["kept"]]  # s["kept"] < episodes
            # flags of seeds beyond the needed count are stored as not kept (deterministic set)
            kept_flags = [i in keep for i in idx]
            episodes = None
            if keep:
                T, ki, e = result.steps, torch.tensor(keep), len(keep)
                data = {k: result.records[k][:, ki].transpose(0, 1).contiguous() for k in rec}
                data[keys.SUCCESS] = success_steps[:, ki].transpose(0, 1).contiguous()
                data["step"] = torch.arange(T).expand(e, T).clone()
                data["episode"] = (s["kept"] + torch.arange(e)).unsqueeze(1).expand(e, T).clone()
                data["seed"] = torch.tensor([seeds[i] for i in keep]).unsqueeze(1).expand(e, T).clone()
                data[keys.TASK_ID] = torch.full((e, T), ALL_TASKS.index(t), dtype=torch.int64)
                episodes = TensorDict(data, batch_size=[e, T])
            meta = {"task": t, "seeds": [seeds[i] for i in idx], "kept": kept_flags,
                    "succeeded": [bool(result.success[i]) for i in idx],
                    "first_success": [int(result.first_success[i]) for i in idx], "envs_per_task": per_round}
            if not (root / MANIFEST_NAME).exists():
                write_manifest(root, kind=DEMO_KIND, format_version=DEMO_FORMAT_VERSION, extra={"identity": identity})
            _write_shard(root / t, status[t]["rounds"], episodes, meta)
    out = _complete_summary(cfg, root)
    assert out is not None, "every task finished above"
    out["_seconds"] = time.perf_counter() - t_start  # type: ignore[assignment]
    return out


# loading
@dataclass
class DemoTask:
    """The kept episodes of one task as :func:`load_demo_task` verified them: ``data`` ``(E, T)``, the
    set's ``identity`` and ``digest`` (sha256 over the episodes' recorded digests: what a BC run
    records as its data, the same for the same episodes collected in other rounds)."""

    data: TensorDict
    identity: dict[str, Any]
    digest: str


def _command_fields(stored: dict[str, Any]) -> dict[str, Any]:
    return {k: stored[k] for k in COMMAND_FIELDS if k in stored}


def _redo_hint(root: Path, task: str, identity: dict[str, Any], episodes: int | None,
               lead: str = "Recollect the task") -> str:
    return (f"{lead}: delete {shlex.quote(str(root / task))} and run\n  "
            + collect_command(root, [task], episodes, **_command_fields(identity)))


def _used_shards(task_dir: Path, num_episodes: int | None, redo: str) -> list[tuple[Path, dict[str, Any]]]:
    """(shard, manifest) of the shards holding episodes, in order, up to ``num_episodes``
    (:class:`CorruptArtifact` for a damaged one, :class:`OlderArtifact` for one that lacks
    :data:`SHARD_RECORDS`)."""
    out, kept = [], 0
    for shard in _shards(task_dir):
        if not (shard / MANIFEST_NAME).exists():
            raise _damaged_shard(task_dir.parent, task_dir.name, shard)
        try:
            m = read_manifest(shard)
            n = int(m["counts"]["kept"])
        except (ValueError, KeyError, TypeError) as err:
            raise CorruptArtifact(f"{shard / MANIFEST_NAME}: unreadable shard manifest ({err}). {redo}", shard) from None
        if n == 0:
            continue
        lacks = [k for k in SHARD_RECORDS if not m.get(k)]
        if lacks:
            raise OlderArtifact(shard / MANIFEST_NAME, f"its manifest records no {', '.join(lacks)}",
                                _task_redo_hint(task_dir.parent, task_dir.name, "a new collection of the task"))
        if not isinstance(m["episode_sha256"], list) or len(m["episode_sha256"]) != n:
            raise CorruptArtifact(f"{shard / MANIFEST_NAME}: records {n} kept episodes but not as many episode "
                                  f"digests. {redo}", shard)
        out.append((shard, m))
        kept += n
        if num_episodes is not None and kept >= num_episodes:
            break
    return out


def _episodes_digest(used: list[tuple[Path, dict[str, Any]]], num_episodes: int | None) -> str:
    """sha256 over the recorded digests of the first ``num_episodes`` episodes."""
    eps = [str(x) for _, m in used for x in m["episode_sha256"]]
    return hashlib.sha256(json.dumps({"episodes": eps[:num_episodes]}).encode()).hexdigest()


def demo_digest(root: str | Path, task: str, num_episodes: int | None = None) -> str:
    """The :attr:`DemoTask.digest` of ``task``'s first ``num_episodes`` episodes, without reading
    their data (what :func:`load_demo_task` returns when the files verify)."""
    root = Path(root)
    task = normalize_task(task)
    return _episodes_digest(_used_shards(root / task, num_episodes, ""), num_episodes)


def _check_shard(shard: Path, td: TensorDict, m: dict[str, Any], identity: dict[str, Any], redo: str) -> None:
    """Shapes and values of one loaded shard against its manifest and the set's identity."""
    e = int(m["counts"]["kept"])
    steps = identity.get("steps")
    if td.batch_size[0] != e or (steps is not None and td.batch_size[1] != steps):
        raise CorruptArtifact(f"{shard}: holds episodes of batch {tuple(td.batch_size)}, its manifest and set say "
                              f"({e}, {steps}). {redo}", shard)
    fields = {k: v for k, v in SHARD_FIELDS.items() if identity["clouds"] or k not in CLOUD_FIELDS}
    missing = sorted(set(fields) - set(td.keys()))
    if missing:
        raise CorruptArtifact(f"{shard}: lacks {missing}. {redo}", shard)
    for k, tail in fields.items():
        t = td.get(k)
        if k == keys.POINT_CLOUD:
            n = identity.get("num_points")
            ok = t.dim() == 4 and t.shape[-1] in (3, 6) and (n is None or t.shape[2] == n)
        else:
            ok = tuple(t.shape[2:]) == tail
        if not ok:
            raise CorruptArtifact(f"{shard}: {k} has shape {tuple(t.shape)}, expected (e, T, "
                                  f"{'N, 3|6' if k == keys.POINT_CLOUD else ', '.join(map(str, tail))}). {redo}", shard)
        if t.is_floating_point() and not bool(torch.isfinite(t).all()):
            raise CorruptArtifact(f"{shard}: {k} holds non-finite values. {redo}", shard)


def load_demo_task(root: str | Path, task: str, *, num_episodes: int | None = None, expect: dict[str, Any] | None = None,
                   collect_hint: dict[str, Any] | None = None) -> DemoTask:
    """The kept episodes of ``task``, ``(E, T)`` in episode order, loaded into memory and verified:
    every file read-only, size then sha256 against the shard's manifest; shapes against the set's
    identity; float values finite.

    Args:
        num_episodes: the first this many episodes (error if fewer are stored).
        expect: identity fields the caller needs; a set made otherwise raises :class:`DemoSetMismatch`.
        collect_hint: extra ``recipes/collect.py`` arguments for the error message.

    Raises:
        MissingDemos: no demo set / task, or fewer episodes than asked (with the collection command).
        CorruptArtifact: a shard file is missing, truncated, changed or malformed (names the file
            and the command that recollects the task).
        OlderArtifact: the set or a shard was written by an older clar_rl.
    """
    root = Path(root)
    task = normalize_task(task)
    kind = read_manifest(root).get("kind") if (root / MANIFEST_NAME).exists() else None
    stored = read_identity(root) if kind == DEMO_KIND else {}
    settings = {**_command_fields(stored), **(expect or {}), **(collect_hint or {})}
    if kind not in (None, DEMO_KIND):  # another artifact: never suggest collecting into it
        other = root.parent / f"{root.name}_demos"
        raise MissingDemos(f"{root} holds a {kind!r} artifact, not a demo set: point demos at a demo set, or collect "
                           f"one into another folder, e.g.\n  {collect_command(other, [task], num_episodes, **settings)}")
    cmd = collect_command(root, [task], num_episodes, **settings)
    if not stored or not (root / task / MANIFEST_NAME).exists():
        raise MissingDemos(f"no collected demonstrations of {task!r} under {root}. Collect them with:\n  {cmd}")
    if expect:
        _check_identity(root, stored, expect, list(expect), "Collect a matching set with:\n  "
                        + collect_command(root.parent / f"{root.name}_new", [task], num_episodes, **settings))
    redo = _redo_hint(root, task, stored, read_manifest(root / task)["counts"].get("kept"))
    parts = []
    used = _used_shards(root / task, num_episodes, redo)
    for shard, m in used:
        if not (shard / "data").is_dir():
            raise CorruptArtifact(f"{shard / 'data'}: missing (the shard records {m['counts']['kept']} episodes). {redo}", shard)
        td, _ = read_memmap_dir(shard / "data", records=data_records(m), prefix="data/", redo=redo)
        _check_shard(shard, td, m, stored, redo)
        if episode_digests(td) != list(m["episode_sha256"]):
            raise CorruptArtifact(f"{shard}: its episodes differ from the digests recorded when it was written. {redo}",
                                  shard)
        parts.append(td)
    if not parts:
        raise MissingDemos(f"{root / task} holds no kept episodes. Collect them with:\n  {cmd}")
    data = torch.cat(parts, 0)
    if num_episodes is not None and data.batch_size[0] < num_episodes:
        raise MissingDemos(f"{root / task} holds {data.batch_size[0]} episodes, {num_episodes} needed. Collect more "
                           f"with:\n  {cmd}")
    data = data if num_episodes is None else data[:num_episodes]
    return DemoTask(data, stored, _episodes_digest(used, num_episodes))


def load_demos(root: str | Path, task: str, *, num_episodes: int | None = None, expect: dict[str, Any] | None = None,
               collect_hint: dict[str, Any] | None = None) -> TensorDict:
    """The episodes of :func:`load_demo_task` (``(E, T)``, verified)."""
    return load_demo_task(root, task, num_episodes=num_episodes, expect=expect, collect_hint=collect_hint).data


def read_identity(root: str | Path) -> dict[str, Any]:
    """The identity a demo set's ``manifest.json`` records; one that lacks a field of
    :data:`MATCH_FIELDS` was written by an older clar_rl (:class:`~clar_rl.storage.store.OlderArtifact`
    with the command that recollects the set)."""
    root = Path(root)
    identity = read_manifest(root).get("identity") or {}
    missing = [k for k in MATCH_FIELDS if k not in identity]
    if missing:
        tasks = sorted(p.name for p in root.iterdir() if (p / MANIFEST_NAME).is_file())
        raise OlderArtifact(root / MANIFEST_NAME, f"its identity lacks {', '.join(missing)}",
                            f"a new collection: delete {shlex.quote(str(root))} and run\n  "
                            + collect_command(root, tasks or ["<tasks>"], **_command_fields(identity)))
    return identity


def summary_table(stats: dict[str, dict[str, Any]]) -> str:
    rows = [f"| {t} | {s['attempts']} | {s['kept']} | {100 * s['acceptance']:.0f} % |" for t, s in stats.items()
            if not t.startswith("_")]
    return "\n".join(["| task | tried | kept | acceptance |", "|---|---|---|---|", *rows])
