"""Expert demonstrations for behaviour cloning: collection, storage, loading.

Layout of a demo set (``out_dir``)::

    manifest.json                  what every episode was made with: cameras, image size, points,
                                   crop, colors, steps, expert, physics backend (cpu: C MuJoCo,
                                   warp: mujoco-warp); code version (informative)
    <task>/shard_00000/            memory-mapped TensorDict (TensorDict.memmap) of the episodes kept
                                   in round 0, batch (e, T):
        point_cloud       (e, T, N, 3|6) float32 world metres (observation the action was taken on)
        point_cloud_num_valid (e, T) int64
        robot_state       (e, T, 4)  float32 hand xyz + normalised finger opening
        state             (e, T, 39) float32 MetaWorld observation
        action            (e, T, 4)  float32 the expert's action, in [-1, 1]
        success           (e, T)     bool    the episode has succeeded by the end of that step
        step              (e, T)     int64   step index 0..T-1
        episode           (e, T)     int64   index of the episode among the task's kept episodes
        seed              (e, T)     int64   the episode's seed (clar_rl.rollout.demo_seeds)
        task_id           (e, T)     int64   index of the task in clar_rl.envs.ALL_TASKS
      shard_00000/manifest.json    seeds tried in that round, which were kept (written last: a
                                   shard without it is incomplete and is redone)
    <task>/manifest.json           the task is complete: attempts, kept, acceptance rate

Episodes are kept only if the expert succeeds at some step. Seeds are tried in order
(``demo_seeds(task, n, offset)``), so the kept set does not depend on how many envs ran at once,
and an interrupted collection resumes at the first incomplete round without redoing finished
rounds or tasks.
"""

from __future__ import annotations

import json
import shutil
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase

from clar_rl import keys
from clar_rl.envs import ALL_TASKS, BatchedScriptedExpert, ScriptedExpert, batched_expert, normalize_task
from clar_rl.envs.batched import BACKENDS, resolve_backend
from clar_rl.envs.batched_experts import batched_expert_action
from clar_rl.envs.sites import MUJOCO_SITEGROUP, NO_SITES, check_sitegroup
from clar_rl.manifest import read_manifest, write_manifest

__all__ = [
    "DEMO_FORMAT_VERSION",
    "DemoConfig",
    "DemoSetMismatch",
    "MissingDemos",
    "TaskExperts",
    "collect_demos",
    "load_demos",
    "collect_command",
    "demo_task_status",
]

DEMO_FORMAT_VERSION = 1
EXPERT = "metaworld.policies.ENV_POLICY_MAP scripted expert, actions clipped to [-1, 1]"
#: the fields of a demo set that must match a request for it to be reused
MATCH_FIELDS = ("cameras", "height", "width", "num_points", "crop", "colors", "steps", "expert", "format_version",
                "backend", "sitegroup")
#: the value of a field for demo sets written before it was recorded (they all ran C MuJoCo and drew
#: no sites)
LEGACY_IDENTITY = {"backend": "cpu", "sitegroup": list(NO_SITES)}


class MissingDemos(FileNotFoundError):
    """The demo set (or a task in it) has not been collected."""


class DemoSetMismatch(ValueError):
    """A demo set exists but was made with different settings than requested."""


@dataclass
class DemoConfig:
    """What to collect (see ``recipes/config/collect.yaml``)."""

    tasks: list[str]
    out_dir: str = "data/demos"
    episodes: int = 30          # kept (successful) episodes per task
    steps: int = 200            # steps per episode
    cameras: list[str] = field(default_factory=lambda: ["corner"])
    height: int = 128
    width: int = 128
    num_points: int = 1024
    crop: dict | None = None
    colors: bool = False
    envs_per_task: int = 0      # episodes tried per task per round; 0: episodes + 20 %
    max_attempts: int = 0       # per task; 0: 3 x episodes
    num_workers: int = 1
    device: str | None = None   # render device (and the warp backend's physics device)
    fps_backend: str = "auto"
    backend: str = "cpu"        # physics: cpu (C MuJoCo) | warp (mujoco-warp) | auto (warp on a GPU)
    sitegroup: list[int] = field(default_factory=lambda: list(MUJOCO_SITEGROUP))  # sites drawn (MuJoCo's)

    def __post_init__(self) -> None:
        self.tasks = [normalize_task(t) for t in self.tasks]
        self.sitegroup = list(check_sitegroup(self.sitegroup))
        if self.backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {self.backend!r}")
        self.cameras = [self.cameras] if isinstance(self.cameras, str) else list(self.cameras)
        self.crop = None if self.crop is None else dict(self.crop)
        if self.episodes < 1 or self.steps < 1:
            raise ValueError(f"episodes and steps must be >= 1, got {self.episodes}, {self.steps}")

    def physics_backend(self) -> str:
        """The backend the collection runs: ``backend`` with ``"auto"`` resolved for all ``tasks``."""
        return resolve_backend(self.backend, self.tasks, self.device)

    def identity(self) -> dict[str, Any]:
        """The fields that define the data (compared on reuse); ``backend`` is the resolved one:
        C MuJoCo and mujoco-warp trajectories differ, so a set is never extended with the other."""
        return {
            "cameras": list(self.cameras), "height": int(self.height), "width": int(self.width),
            "num_points": int(self.num_points), "crop": self.crop, "colors": bool(self.colors),
            "steps": int(self.steps), "expert": EXPERT, "format_version": DEMO_FORMAT_VERSION,
            "backend": self.physics_backend(), "sitegroup": list(self.sitegroup),
        }


def collect_command(out_dir: str | Path, tasks: Sequence[str], episodes: int | None = None, **identity: Any) -> str:
    """The ``recipes/collect.py`` command line that makes this demo set."""
    parts = ["python recipes/collect.py", f"out_dir={out_dir}", "tasks=[" + ",".join(tasks) + "]"]
    if episodes is not None:
        parts.append(f"episodes={episodes}")
    for k in ("cameras", "height", "width", "num_points", "steps", "colors", "backend", "sitegroup"):
        if k in identity and identity[k] is not None:
            v = identity[k]
            parts.append(f"{k}=[{','.join(str(x) for x in v)}]" if isinstance(v, (list, tuple))
                         else f"{k}={str(v).lower() if isinstance(v, bool) else v}")
    return " ".join(parts)


def stored_sitegroup(identity: dict[str, Any]) -> list[int]:
    """The sites a demo set's clouds show (``identity`` as stored; older sets drew none)."""
    return list(_stored(identity, "sitegroup"))


def _stored(have: dict[str, Any], key: str) -> Any:
    """A stored identity field; sets older than the field get its :data:`LEGACY_IDENTITY` value."""
    return have.get(key, LEGACY_IDENTITY.get(key))


def _diff(want: dict[str, Any], have: dict[str, Any], fields: Sequence[str] = MATCH_FIELDS) -> list[str]:
    return [f"{k}: requested {want.get(k)!r}, stored {_stored(have, k)!r}" for k in fields
            if want.get(k) != _stored(have, k)]


def _check_root(root: Path, identity: dict[str, Any], *, create: bool) -> None:
    if (root / "manifest.json").exists():
        have = read_manifest(root).get("identity", {})
        diffs = _diff(identity, have)
        if diffs:
            raise DemoSetMismatch(
                f"demo set {root} was made with different settings: " + "; ".join(diffs)
                + ". Use another out_dir, or delete it to recollect."
            )
    elif create:
        write_manifest(root, kind="clar_rl.demos", format_version=DEMO_FORMAT_VERSION, extra={"identity": identity})
    else:
        raise MissingDemos(f"no demo set at {root}")


class TaskExperts(TensorDictModuleBase):
    """Scripted experts of several tasks over one batch: row i uses the expert of ``task_id[i]``.

    in: ``state`` (E, 39), ``task_id`` (E,) index into ``tasks``; out: ``action`` (E, 4) float32 on
    ``state``'s device.

    Args:
        tasks: the tasks ``task_id`` indexes.
        batched: use the torch port of a task's expert where it has one
            (:func:`clar_rl.envs.batched.batched_expert`: computed on ``state``'s device, the same
            actions as MetaWorld's policies), MetaWorld's numpy policies for the others. ``False``:
            MetaWorld's numpy policies for every task (rows computed on the host).
    """

    def __init__(self, tasks: Sequence[str], *, batched: bool = False):
        super().__init__()
        self.experts = [batched_expert(t) if batched else ScriptedExpert(t) for t in tasks]
        self.in_keys = [keys.STATE, keys.TASK_ID]
        self.out_keys = ["action"]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        state = td.get(keys.STATE).detach()
        tid = td.get(keys.TASK_ID).cpu()
        action = torch.zeros(state.shape[0], 4, device=state.device)
        host_state = None
        for i, expert in enumerate(self.experts):
            rows = (tid == i).nonzero().flatten()
            if not rows.numel():
                continue
            if isinstance(expert, BatchedScriptedExpert):
                r = rows.to(state.device)
                action[r] = batched_expert_action(expert.task, state[r])
            else:
                if host_state is None:
                    host_state = state.cpu().double().numpy()
                action[rows.to(state.device)] = torch.from_numpy(expert.act(host_state[rows.numpy()])).to(state.device)
        td.set("action", action)
        return td


# ----------------------------------------------------------------------------------------------
# status of a task on disk
# ----------------------------------------------------------------------------------------------
def _shards(task_dir: Path) -> list[Path]:
    return sorted(p for p in task_dir.glob("shard_*") if p.is_dir() and not p.name.endswith(".tmp"))


def demo_task_status(root: str | Path, task: str) -> dict[str, Any]:
    """Attempts and kept episodes so far for ``task`` (complete shards only)."""
    task_dir = Path(root) / normalize_task(task)
    attempts = kept = succeeded = 0
    rounds = 0
    for shard in _shards(task_dir):
        if not (shard / "manifest.json").exists():
            continue
        m = read_manifest(shard)
        attempts += len(m["seeds"])
        kept += sum(m["kept"])
        succeeded += sum(m["succeeded"])
        rounds += 1
    done = (task_dir / "manifest.json").exists()
    return {"attempts": attempts, "kept": kept, "succeeded": succeeded, "rounds": rounds, "complete": done}


def _write_shard(task_dir: Path, index: int, episodes: TensorDict | None, meta: dict[str, Any]) -> None:
    final = task_dir / f"shard_{index:05d}"
    tmp = task_dir / f"shard_{index:05d}.tmp"
    for p in (tmp, final):
        if p.exists():
            shutil.rmtree(p)
    tmp.mkdir(parents=True)
    if episodes is not None and episodes.batch_size[0] > 0:
        episodes.memmap_(prefix=tmp / "data")
    write_manifest(tmp, kind="clar_rl.demos.shard", format_version=DEMO_FORMAT_VERSION, extra=meta,
                   counts={"kept": int(sum(meta["kept"])), "tried": len(meta["seeds"])})
    tmp.rename(final)


# ----------------------------------------------------------------------------------------------
# collection
# ----------------------------------------------------------------------------------------------
def collect_demos(cfg: DemoConfig, *, progress: bool = True) -> dict[str, dict[str, Any]]:
    """Collect ``cfg.episodes`` successful expert episodes of every task (resumable).

    Rounds run every unfinished task at once in one :class:`~clar_rl.rollout.TaskPool`
    (``envs_per_task`` slots each) on the physics of ``cfg.backend`` (recorded in the manifest:
    ``"auto"`` is stored as what it resolved to); a task is complete once it has ``episodes`` kept
    episodes or ``max_attempts`` tries. Returns task -> {attempts, kept, acceptance, complete, seconds}.

    Raises:
        DemoSetMismatch: ``out_dir`` holds a demo set made with other settings (names the fields).
        RuntimeError: a task cannot reach ``episodes`` kept episodes within ``max_attempts``.
    """
    from tqdm import tqdm

    from clar_rl.rollout import TaskPool, demo_seeds

    root = Path(cfg.out_dir)
    identity = cfg.identity()
    _check_root(root, identity, create=True)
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
                    _finish_task(root, t, s, cfg)
                todo.remove(t)
        if not todo:
            break
        # one round: per task as many tries as it still needs (at most per_round)
        slots: list[str] = []
        seeds: list[int] = []
        for t in todo:
            s = status[t]
            n = min(per_round, max_attempts - s["attempts"])
            slots += [t] * n
            seeds += demo_seeds(t, n, offset=s["attempts"])
        pool = TaskPool(
            slots, cameras=cfg.cameras, height=cfg.height, width=cfg.width, num_points=cfg.num_points,
            crop=cfg.crop, colors=cfg.colors, fps_backend=cfg.fps_backend, num_workers=cfg.num_workers,
            max_steps=cfg.steps, device=cfg.device, backend=identity["backend"], sitegroup=cfg.sitegroup,
        )
        rec = [keys.POINT_CLOUD, keys.POINT_CLOUD_NUM_VALID, keys.ROBOT_STATE, keys.STATE, "action"]
        try:
            # on the warp backend the experts' torch port runs where the states are (same actions)
            expert = TaskExperts(pool.task_names, batched=pool.backend == "warp")
            bar = tqdm(total=cfg.steps, desc=f"collect {len(todo)} task(s) x {per_round}", unit="step", disable=not progress)
            result = pool.rollout(expert, seeds, cfg.steps, record=rec, progress=bar)
            bar.close()
        finally:
            pool.close()
        success_steps = _success_per_step(result)
        for t in todo:
            idx = [i for i, s in enumerate(slots) if s == t]
            s = status[t]
            keep = [i for i in idx if bool(result.success[i])]
            keep = keep[: max(0, cfg.episodes - s["kept"])] if s["kept"] < cfg.episodes else []
            # flags of seeds beyond the needed count are stored as not kept (deterministic set)
            kept_flags = [i in keep for i in idx]
            episodes = None
            if keep:
                T = result.steps
                ki = torch.tensor(keep)
                e = len(keep)
                data = {k: result.records[k][:, ki].transpose(0, 1).contiguous() for k in rec}
                data[keys.SUCCESS] = success_steps[:, ki].transpose(0, 1).contiguous()
                data["step"] = torch.arange(T).expand(e, T).clone()
                data["episode"] = (s["kept"] + torch.arange(e)).unsqueeze(1).expand(e, T).clone()
                data["seed"] = torch.tensor([seeds[i] for i in keep]).unsqueeze(1).expand(e, T).clone()
                data[keys.TASK_ID] = torch.full((e, T), ALL_TASKS.index(t), dtype=torch.int64)
                episodes = TensorDict(data, batch_size=[e, T])
            meta = {"task": t, "seeds": [seeds[i] for i in idx], "kept": kept_flags,
                    "succeeded": [bool(result.success[i]) for i in idx],
                    "first_success": [int(result.first_success[i]) for i in idx]}
            _write_shard(root / t, status[t]["rounds"], episodes, meta)
    out = {}
    for t in cfg.tasks:
        m = read_manifest(root / t)
        out[t] = {**m["counts"], "acceptance": m["acceptance"], "complete": True}
    out["_seconds"] = time.perf_counter() - t_start  # type: ignore[assignment]
    return out


def _success_per_step(result) -> torch.Tensor:
    """(T, E) bool: the episode has succeeded by the end of step t (from ``first_success``)."""
    T = result.steps
    t = torch.arange(T).unsqueeze(1)
    fs = result.first_success.unsqueeze(0)
    return (fs >= 0) & (t >= fs)


def _finish_task(root: Path, task: str, status: dict[str, Any], cfg: DemoConfig) -> None:
    if status["kept"] < cfg.episodes:
        raise RuntimeError(
            f"{task}: only {status['kept']} of {status['attempts']} expert episodes succeeded within "
            f"{cfg.steps} steps; {cfg.episodes} needed (raise max_attempts or lower episodes)"
        )
    write_manifest(
        root / task, kind="clar_rl.demos.task", format_version=DEMO_FORMAT_VERSION,
        counts={"attempts": status["attempts"], "kept": status["kept"], "succeeded": status["succeeded"]},
        extra={"task": task, "acceptance": status["succeeded"] / max(1, status["attempts"]), "identity": cfg.identity()},
    )


# ----------------------------------------------------------------------------------------------
# loading
# ----------------------------------------------------------------------------------------------
def load_demos(
    root: str | Path,
    task: str,
    *,
    num_episodes: int | None = None,
    expect: dict[str, Any] | None = None,
    collect_hint: dict[str, Any] | None = None,
) -> TensorDict:
    """The kept episodes of ``task``, ``(E, T)`` in episode order, loaded into memory.

    Args:
        num_episodes: the first this many episodes (error if fewer are stored).
        expect: identity fields the caller needs (``cameras``, ``num_points``, ...); a stored set
            made differently raises :class:`DemoSetMismatch` naming the fields.
        collect_hint: extra ``recipes/collect.py`` arguments for the error message.

    Raises:
        MissingDemos: no demo set / task, or fewer episodes than asked; the message gives the
            collection command.
    """
    root = Path(root)
    task = normalize_task(task)
    hint = collect_hint or {}
    cmd = collect_command(root, [task], num_episodes, **{**(expect or {}), **hint})
    if not (root / "manifest.json").exists() or not (root / task / "manifest.json").exists():
        raise MissingDemos(f"no collected demonstrations of {task!r} under {root}. Collect them with:\n  {cmd}")
    if expect:
        have = read_manifest(root).get("identity", {})
        diffs = _diff(expect, have, list(expect))
        if diffs:
            raise DemoSetMismatch(f"demo set {root} was made with different settings: " + "; ".join(diffs)
                                  + f". Collect a matching set with:\n  {cmd.replace(str(root), str(root) + '_new')}")
    parts = []
    for shard in _shards(root / task):
        if (shard / "data").exists():
            parts.append(TensorDict.load_memmap(shard / "data").to_tensordict())
    if not parts:
        raise MissingDemos(f"{root / task} holds no kept episodes. Collect them with:\n  {cmd}")
    data = torch.cat(parts, 0)
    if num_episodes is not None:
        if data.batch_size[0] < num_episodes:
            raise MissingDemos(
                f"{root / task} holds {data.batch_size[0]} episodes, {num_episodes} needed. Collect more with:\n  {cmd}"
            )
        data = data[:num_episodes]
    return data


def read_identity(root: str | Path) -> dict[str, Any]:
    return read_manifest(root).get("identity", {})


def summary_table(stats: dict[str, dict[str, Any]]) -> str:
    lines = ["| task | tried | kept | acceptance |", "|---|---|---|---|"]
    for t, s in stats.items():
        if t.startswith("_"):
            continue
        lines.append(f"| {t} | {s['attempts']} | {s['kept']} | {100 * s['acceptance']:.0f} % |")
    return "\n".join(lines)


def config_dict(cfg: DemoConfig) -> dict[str, Any]:
    return json.loads(json.dumps(asdict(cfg), default=str))
