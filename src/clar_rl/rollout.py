"""Batched rollouts of any tensordict policy over MetaWorld envs with the point-cloud chain::

    pool = TaskPool(["reach"] * 25, cloud=CloudSpec(cameras=("corner",)), backend=Backend.parse("auto", ["reach"]))
    result = pool.rollout(policy, seeds=eval_seeds("reach", 25), steps=200)
    result.success          # (25,) bool: success at ANY step of the episode (Lift3D's protocol)

Physics runs on C MuJoCo workers (:class:`CpuPhysics`) or mujoco-warp (:class:`WarpPhysics`); the
parent renders each task's slots with ONE batched call of its chain. An episode's initial state
depends on its seed only, never on its slot or on earlier episodes.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from functools import partial
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Composite, Unbounded
from torchrl.envs import ParallelEnv, SerialEnv, TransformedEnv

from clar_rl.core import check_int, keys
from clar_rl.envs import ALL_TASKS, MetaWorldEnv, normalize_task, task_model
from clar_rl.envs.warp import MetaWorldWarpEnv
from clar_rl.envs.experts import TaskExperts
from clar_rl.envs.actions import check_action
from clar_rl.envs.backend import Backend
from clar_rl.transforms import CloudSpec, OverrideCameraPose, RenderRGBD, TensorDictTransform, point_cloud_transforms

# Seeds, defined here only: task t's seed i of a range is range.start + t * SEEDS_PER_TASK + i (t: its
# index in ALL_TASKS). The ranges are disjoint: no evaluation starts from a demo's or validation's seed.
SEEDS_PER_TASK = 10_000
DEMO_SEED_RANGE = range(0, len(ALL_TASKS) * SEEDS_PER_TASK)
EVAL_SEED_RANGE = range(10_000_000, 10_000_000 + len(ALL_TASKS) * SEEDS_PER_TASK)
VAL_SEED_RANGE = range(20_000_000, 20_000_000 + len(ALL_TASKS) * SEEDS_PER_TASK)


def _task_seeds(base: range, task: str, n: int, offset: int) -> list[int]:
    if n < 0 or offset < 0 or offset + n > SEEDS_PER_TASK:
        raise ValueError(f"seed indices [{offset}, {offset + n}) must lie in [0, {SEEDS_PER_TASK})")
    start = base.start + ALL_TASKS.index(normalize_task(task)) * SEEDS_PER_TASK + offset
    return list(range(start, start + n))


def demo_seeds(task: str, n: int, offset: int = 0) -> list[int]:
    """Seeds of demonstration episodes ``offset .. offset+n-1`` of ``task`` (in DEMO_SEED_RANGE)."""
    return _task_seeds(DEMO_SEED_RANGE, task, n, offset)


def eval_seeds(task: str, n: int, offset: int = 0) -> list[int]:
    """Seeds of evaluation episodes ``offset .. offset+n-1`` of ``task`` (in EVAL_SEED_RANGE)."""
    return _task_seeds(EVAL_SEED_RANGE, task, n, offset)


def val_seeds(task: str, n: int, offset: int = 0) -> list[int]:
    """Seeds of validation rollouts ``offset .. offset+n-1`` of ``task`` (in VAL_SEED_RANGE)."""
    return _task_seeds(VAL_SEED_RANGE, task, n, offset)


class SeededMetaWorldEnv(MetaWorldEnv):
    """A ``MetaWorldEnv`` whose ``reset(episode_seed=s)`` re-seeds the env first (batched envs:
    ``reset(list_of_kwargs=[{"episode_seed": s0}, ...])``)."""

    def _reset(self, tensordict: TensorDictBase | None = None, episode_seed: int | None = None, **kwargs: Any):
        if episode_seed is not None:
            self.set_seed(int(episode_seed))
        return super()._reset(tensordict, **kwargs)


_KINDS = ("geom", "cam", "light", "site")  # the element axes of render_state, each counted by the model's n<kind>


def _render_state_counts(task: str) -> dict[str, int]:
    return {kind: getattr(task_model(task), "n" + kind) for kind in _KINDS}


def _leaf_kind(name: str) -> str:
    for kind in _KINDS:
        if name.startswith(kind + "_"):
            return kind
    raise KeyError(
        f"render_state entry {name!r} is not a geom_*/cam_*/light_*/site_* array; PadRenderState cannot size it"
    )


class PadRenderState(TensorDictTransform):
    """Zero-pad every ``render_state`` array along its element axis to ``counts`` (``{"geom": G,
    "cam": C, ...}``), so that envs of different tasks share one batched env."""

    def __init__(self, counts: dict[str, int]):
        super().__init__(in_keys=[], out_keys=[])
        self.counts = dict(counts)

    def _transform(self, td: TensorDictBase) -> TensorDictBase:
        rs = td.get(keys.RENDER_STATE)
        nb = td.batch_dims
        for name, x in list(rs.items()):
            n = self.counts[_leaf_kind(name)]
            have = x.shape[nb]
            if have < n:
                pad = x.new_zeros((*x.shape[:nb], n - have, *x.shape[nb + 1 :]))
                rs.set(name, torch.cat([x, pad], dim=nb))
        return td

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        rs = observation_spec[keys.RENDER_STATE]
        nb = len(rs.shape)
        for name in list(rs.keys()):
            spec = rs[name]
            shape = list(spec.shape)
            shape[nb] = max(shape[nb], self.counts[_leaf_kind(name)])
            rs[name] = Unbounded(shape=tuple(shape), dtype=spec.dtype, device=spec.device)
        return observation_spec


def _make_worker_env(task: str, max_steps: int, counts: dict[str, int] | None):
    env = SeededMetaWorldEnv(task, max_steps=max_steps)
    return env if counts is None else TransformedEnv(env, PadRenderState(counts))


#: what a physics backend hands to :meth:`TaskPool.observe` for each task
_RAW_KEYS = (keys.STATE, keys.ROBOT_STATE, keys.SUCCESS, keys.RENDER_STATE)


class CpuPhysics:
    """C MuJoCo physics: one :class:`SeededMetaWorldEnv` per slot, in ``ParallelEnv``/``SerialEnv``.

    ``reset(seeds)`` / ``step(action (E, 4))`` return ``{task: raw}``, ``raw`` the slots
    ``groups[task]`` in order: ``state (n, 39)``, ``robot_state (n, 4)``, ``success (n, 1)`` and
    ``render_state`` with the task's own rows (padding removed), on the CPU.
    """

    def __init__(self, tasks: list[str], groups: dict[str, torch.Tensor], max_steps: int, num_workers: int) -> None:
        self.num_slots = len(tasks)
        self.groups = groups
        self.counts = {t: _render_state_counts(t) for t in groups}
        pad = {k: max(c[k] for c in self.counts.values()) for k in _KINDS} if len(groups) > 1 else None
        # slots beyond E (to fill the last worker) run copies of the last task and are ignored
        workers = max(1, min(int(num_workers), self.num_slots))
        per_worker = math.ceil(self.num_slots / workers)
        slots = tasks + [tasks[-1]] * (workers * per_worker - self.num_slots)
        self._total = len(slots)
        fns = [partial(_make_worker_env, t, max_steps, pad) for t in slots]
        self._nested, self._per_worker = workers > 1, per_worker
        if workers == 1:
            self.env = SerialEnv(len(fns), fns)
        else:
            self.env = ParallelEnv(
                workers, [partial(SerialEnv, per_worker, fns[w * per_worker:(w + 1) * per_worker]) for w in range(workers)]
            )

    def _reset_kwargs(self, seeds: Sequence[int]) -> dict[str, Any]:
        seeds = [int(s) for s in seeds] + [int(seeds[-1])] * (self._total - len(seeds))
        per_env = [{"episode_seed": s} for s in seeds]
        if not self._nested:
            return {"list_of_kwargs": per_env}
        k = self._per_worker
        return {"list_of_kwargs": [{"list_of_kwargs": per_env[w * k:(w + 1) * k]} for w in range(len(per_env) // k)]}

    def _split(self, raw: TensorDictBase) -> dict[str, TensorDictBase]:
        raw = raw[: self.num_slots]
        out = {}
        for task, idx in self.groups.items():
            sub = raw[idx].select(*_RAW_KEYS)
            rs = sub.get(keys.RENDER_STATE)
            c = self.counts[task]
            for name, x in list(rs.items()):
                rs.set(name, x[:, : c[_leaf_kind(name)]].contiguous())
            out[task] = sub
        return out

    def reset(self, seeds: Sequence[int]) -> dict[str, TensorDictBase]:
        self._last = self.env.reset(**self._reset_kwargs(seeds)).reshape(-1).select(*_RAW_KEYS)
        return self._split(self._last)

    def _step_mask(self, active: torch.Tensor) -> torch.Tensor | None:
        """The ``_step`` mask (torchrl's partial steps) of the slots ``active`` (E,); with worker
        processes a worker steps whole when one of its slots is active. ``None``: everything steps."""
        on = torch.cat([active.reshape(-1).cpu().bool(), torch.zeros(self._total - self.num_slots, dtype=torch.bool)])
        if self._nested:
            on = on.reshape(*self.env.batch_size).any(1, keepdim=True).expand(*self.env.batch_size)
        on = on.reshape(*self.env.batch_size)
        return None if bool(on.all()) else on

    def step(self, action: torch.Tensor, active: torch.Tensor | None = None) -> dict[str, TensorDictBase]:
        """``active`` (E,) bool: the slots to step (``None``: all); the others keep their last observation."""
        a = action.detach().to("cpu", torch.float32)
        if a.shape[0] < self._total:
            a = torch.cat([a, a.new_zeros(self._total - a.shape[0], *a.shape[1:])])
        a = a.reshape(*self.env.batch_size, *a.shape[1:])
        td = TensorDict({"action": a}, batch_size=self.env.batch_size)
        mask = None if active is None else self._step_mask(active)
        if mask is not None and not bool(mask.any()):
            return self._split(self._last)  # nothing to step
        if mask is not None:
            td.set("_step", mask)
        raw = self.env.step(td).get("next").reshape(-1).select(*_RAW_KEYS)
        if mask is not None:
            kept = ~mask.reshape(-1)
            raw[kept] = self._last[kept]
        self._last = raw
        return self._split(raw)

    def close(self) -> None:
        if not self.env.is_closed:
            self.env.close()


#: Warp-backend pools with fewer slots per task than this reset in-process (no reset workers).
WARP_RESET_WORKERS_FROM = 1024


class WarpPhysics:
    """mujoco-warp physics: one ``MetaWorldWarpEnv`` per task (``env_kwargs``: its keyword arguments,
    e.g. ``device``, ``reset_workers``, ``render_state``), world ``j`` of task ``t`` is slot
    ``groups[t][j]`` (seeded with that slot's seed). Returns ``{task: raw}`` as :class:`CpuPhysics`,
    on the env device.
    """

    def __init__(self, groups: dict[str, torch.Tensor], max_steps: int, **env_kwargs: Any) -> None:
        self.groups = groups
        self.envs: dict[str, MetaWorldWarpEnv] = {}
        try:
            for task, idx in groups.items():
                self.envs[task] = MetaWorldWarpEnv(task, len(idx), max_steps=max_steps, **env_kwargs)
        except BaseException:
            self.close()
            raise
        self.device = next(iter(self.envs.values())).device
        self._rows = {t: idx.to(self.device) for t, idx in groups.items()}

    def reset(self, seeds: Sequence[int]) -> dict[str, TensorDictBase]:
        out = {}
        for task, env in self.envs.items():
            env.set_world_seeds([seeds[i] for i in self.groups[task].tolist()])
            out[task] = env.reset().select(*_RAW_KEYS, strict=False)
        return out

    def step(self, action: torch.Tensor, active: torch.Tensor | None = None) -> dict[str, TensorDictBase]:
        """Every world steps (``active`` is :class:`CpuPhysics`' interface; stepping fewer saves nothing)."""
        a = action.detach().to(self.device, torch.float32)
        out = {}
        for task, env in self.envs.items():
            td = TensorDict({"action": a[self._rows[task]]}, batch_size=env.batch_size, device=env.device)
            out[task] = env.step(td).get("next").select(*_RAW_KEYS, strict=False)
        return out

    def close(self) -> None:
        for env in self.envs.values():
            if not env.is_closed:
                env.close()


@dataclass
class RolloutResult:
    """Per-episode outcome of :meth:`TaskPool.rollout` (E episodes, in slot order).

    success: (E,) bool, success at any step; first_success: (E,) int64 0-based step index or -1;
    steps: steps actually run; records: key -> (steps, E, ...) CPU tensors (the observation the
    action was taken on, and the action).
    """

    tasks: list[str]
    seeds: list[int]
    success: torch.Tensor
    first_success: torch.Tensor
    steps: int
    records: dict[Any, torch.Tensor] = field(default_factory=dict)

    def per_task(self) -> dict[str, dict[str, Any]]:
        """task -> {"n", "successes", "success_rate", "seeds", "success"}."""
        out: dict[str, dict[str, Any]] = {}
        for task in dict.fromkeys(self.tasks):
            idx = [i for i, t in enumerate(self.tasks) if t == task]
            s = self.success[idx]
            out[task] = {
                "n": len(idx), "successes": int(s.sum()), "success_rate": int(s.sum()) / len(idx),
                "seeds": [self.seeds[i] for i in idx], "success": s.tolist(),
            }
        return out


def _renderer(chain) -> RenderRGBD:
    return next(t for t in chain.transforms if isinstance(t, RenderRGBD))


class TaskPool:
    """A fixed batch of env slots (``tasks[i]`` is slot i's task, any mix) with the point-cloud chains.

    Args:
        cloud: the settings of every task's chain (a checked ``CloudSpec``; ``None``: ``CloudSpec()``).
        backend: the physics, a ``Backend`` resolved for these tasks and ``device``.
        num_workers: cpu: ``ParallelEnv`` worker processes (1: all in this process); warp: reset
            workers, shared among the tasks, only from :data:`WARP_RESET_WORKERS_FROM` slots a task.
        max_steps: episode length of the envs.
        device: render device (``None``: GPU if Warp sees one), also the warp physics'.
        keep_images: keep per-camera images in the observations.
        render_in_place: warp only: renderers read the envs' data in place, not a ``render_state``
            copy (``None``: on a GPU without moved cameras; ``False``: the envs always write
            ``render_state``, :attr:`raw`). Same images either way.
        render: ``False``: no chain; observations hold ``state``, ``robot_state``, ``success`` and
            ``task_id`` only.

    Raises ValueError for no slot or ``render_in_place=True`` with moved cameras, TypeError for a
    ``backend`` that is not a ``Backend``. :meth:`close` (or a ``with``) stops the workers.
    """

    def __init__(
        self,
        tasks: Sequence[str],
        *,
        cloud: CloudSpec | None = None,
        backend: Backend,
        num_workers: int = 1,
        max_steps: int = 200,
        device: str | None = None,
        fps_backend: str = "auto",
        keep_images: bool = False,
        render_in_place: bool | None = None,
        render: bool = True,
    ) -> None:
        self.tasks = [normalize_task(t) for t in tasks]
        if not self.tasks:
            raise ValueError("TaskPool needs at least one slot")
        num_workers = check_int("num_workers", num_workers, low=1)
        self.max_steps = check_int("max_steps", max_steps, low=1)
        self._seeds: list[int] = []  # of the last reset, and the steps since (named by step's errors)
        self._t = 0
        #: the physics' outputs of the last reset or step, ``{task: (n_task,) tensordict}``
        self.raw: dict[str, TensorDictBase] = {}
        self.num_slots = len(self.tasks)
        self.task_names = list(dict.fromkeys(self.tasks))
        if not isinstance(backend, Backend):
            raise TypeError(f"TaskPool: backend must be a Backend resolved for the tasks, e.g. "
                            f"Backend.parse({backend!r}, tasks, device); got {type(backend).__name__}")
        self.backend = backend
        self.cloud = CloudSpec() if cloud is None else cloud
        self.task_index = torch.tensor([self.task_names.index(t) for t in self.tasks])
        self.groups = {t: torch.tensor([i for i, s in enumerate(self.tasks) if s == t]) for t in self.task_names}
        self.render = bool(render)
        if not self.render and (keep_images or self.cloud.camera_poses):
            raise ValueError("render=False renders nothing: keep_images and camera_poses need rendered cameras")
        self.chains = {
            t: point_cloud_transforms(t, self.cloud, keep_images=keep_images, device=device, fps_backend=fps_backend)
            for t in self.task_names
        } if self.render else {}
        self.camera_poses = dict(self.cloud.camera_poses or {})
        if self.backend == "warp":
            # Every rollout re-seeds its worlds (no prefetched reset pays), and a reset worker costs
            # seconds to spawn: only large pools use them.
            big = max(len(idx) for idx in self.groups.values()) >= WARP_RESET_WORKERS_FROM
            workers = num_workers // len(self.task_names) if big and num_workers > 1 else 0
            if render_in_place and self.camera_poses:
                raise ValueError(
                    "render_in_place=True reads the warp envs' own camera poses, so camera_poses would be ignored: "
                    "pass render_in_place=None or False (moved cameras render from render_state)"
                )
            write_state = render_in_place is False  # asked for, with or without a chain
            if render_in_place is None:
                render_in_place = self.render and not self.camera_poses and \
                    _renderer(next(iter(self.chains.values()))).scene.device.type == "cuda"
            self.render_in_place = bool(render_in_place) and self.render
            self.physics: CpuPhysics | WarpPhysics = WarpPhysics(
                self.groups, self.max_steps, reset_workers=workers, device=device,
                render_state=write_state or (self.render and not self.render_in_place),
                # step() checks the whole batch once, naming slot, task and seed: one host sync per step
                check_actions=False,
            )
            if self.render_in_place:
                for task, chain in self.chains.items():
                    _renderer(chain).source = "env"
                    _renderer(chain).bind_env(self.physics.envs[task])
        else:
            self.render_in_place = False
            self.physics = CpuPhysics(self.tasks, self.groups, self.max_steps, num_workers)

    def __enter__(self) -> "TaskPool":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self.physics.close()

    def observe(self, raw: Mapping[str, TensorDictBase], active: torch.Tensor | None = None) -> TensorDict:
        """Raw physics outputs ``{task: (n_task,) tensordict}`` -> observation of the E slots.

        Returns, on the render device in slot order: ``point_cloud`` (E, N, 3|6),
        ``point_cloud_num_valid``, ``robot_state`` (E, 4), ``state`` (E, 39), ``success`` (E, 1),
        ``task_id`` (E,) int64 (index into :attr:`task_names`) and, with ``keep_images``,
        ``cameras`` (no cloud with ``render=False``). ``active`` (E,) bool: only those slots' clouds
        are rendered, the other cloud rows are zeros (a pool rendering in place renders every slot).
        """
        pending: list[tuple[torch.Tensor, TensorDictBase]] = []
        for task, sub in raw.items():
            idx = self.groups[task]
            pending.append((idx, sub.select(keys.STATE, keys.ROBOT_STATE, keys.SUCCESS).clear_device_()))
            if not self.render:
                continue
            # no device on the chain's input: its outputs stay where it renders
            state = sub.select(keys.RENDER_STATE, strict=False).clear_device_()
            if active is not None and not self.render_in_place:
                sel = active[idx].to(torch.bool).cpu()
                if not bool(sel.any()):
                    continue
                if not bool(sel.all()):
                    leaf = next(iter(state.values(True, True)), None)
                    state, idx = state[sel.to(leaf.device) if leaf is not None else sel], idx[sel]
            pending.append((idx, self.chains[task](state).exclude(keys.RENDER_STATE)))
        clouds = [part for _, part in pending if keys.POINT_CLOUD in part.keys()]
        device = (clouds[0].get(keys.POINT_CLOUD) if clouds else pending[0][1].get(keys.STATE)).device
        out = TensorDict({keys.TASK_ID: self.task_index.to(device)}, batch_size=[self.num_slots], device=device)
        for idx, part in pending:
            idx = idx.to(device)
            for key in part.keys(True, True):
                v = part.get(key).to(device)
                if key not in out.keys(True, True):
                    out.set(key, v.new_zeros((self.num_slots, *v.shape[1:])))
                out.get(key)[idx] = v
        return out

    def set_slot_camera_poses(self, xpos: torch.Tensor | None, xmat: torch.Tensor | None = None) -> None:
        """One pose per slot of the moved cameras for the observations that follow: ``xpos (E, C, 3)``,
        ``xmat (E, C, 3, 3)``, C = the cameras of ``camera_poses`` in order; ``None``: the fixed poses."""
        if not self.camera_poses:
            raise ValueError("set_slot_camera_poses moves the cameras of camera_poses, and this pool has none: "
                             "build it with camera_poses={camera: (xpos, xmat)} for every camera to move")
        for task, chain in self.chains.items():
            override = next(t for t in chain.transforms if isinstance(t, OverrideCameraPose))
            idx = self.groups[task]
            override.set_rows(None if xpos is None else xpos[idx], None if xpos is None else xmat[idx])

    def reset(self, seeds: Sequence[int]) -> TensorDict:
        """Reset every slot, slot i from ``seeds[i]``; returns :meth:`observe` of the reset."""
        if len(seeds) != self.num_slots:
            raise ValueError(f"need one seed per slot ({self.num_slots}), got {len(seeds)}")
        self._seeds, self._t = [int(s) for s in seeds], 0
        self.raw = self.physics.reset(self._seeds)
        return self.observe(self.raw)

    def step(self, action: torch.Tensor, active: torch.Tensor | None = None,
             render_slots: torch.Tensor | None = None) -> TensorDict:
        """Step every slot with ``action`` (E, 4), on any device; returns :meth:`observe` of the next state.

        ``active`` (E,) bool: only these slots need stepping (the C MuJoCo backend skips the others'
        envs where it can and returns their last observation). ``render_slots`` (E,) bool: only these
        slots' clouds are rendered. A wrong shape or a non-finite action raises ``ValueError`` naming
        the slot, its task and seed and the step."""
        check_action(action.detach(), (self.num_slots, 4), env=f"TaskPool ({self.backend} physics)", steps=self._t,
                     label=lambda i: f"{self.tasks[i]}, seed {self._seeds[i]}", unit="slot")
        self._t += 1
        self.raw = self.physics.step(action, active)
        return self.observe(self.raw, active=render_slots)

    def expert(self) -> TaskExperts:
        """MetaWorld's scripted experts of :attr:`task_names` (``TaskExperts``): the torch port on the
        warp backend (on the device; the same actions), the numpy policies on the cpu one."""
        return TaskExperts(self.task_names, batched=self.backend == "warp")

    @torch.no_grad()
    def rollout(
        self,
        policy: Callable[[TensorDictBase], TensorDictBase],
        seeds: Sequence[int],
        steps: int | None = None,
        *,
        transform: Callable[[TensorDictBase], TensorDictBase] | None = None,
        record: Sequence[Any] = (),
        stop_when_all_succeeded: bool = False,
        on_step: Callable[[int, TensorDictBase], None] | None = None,
        progress: Any = None,
        slot_steps: Sequence[int] | None = None,
        skip_finished: bool = False,
    ) -> RolloutResult:
        """Run ``policy`` from ``seeds`` for ``steps`` steps (default: ``max_steps``).

        Args:
            policy: tensordict module reading the observation and writing ``action`` (E, 4).
            transform: applied to every observation before the policy (e.g. a frozen ``CLAREncode``).
            record: keys to keep per step (observation + ``action``), returned on the CPU.
            stop_when_all_succeeded: stop once every slot's outcome is fixed (it succeeded or reached
                its ``slot_steps`` horizon), and stop stepping each such slot (see :meth:`step`); the
                outcome is the same either way.
            on_step: ``on_step(t, td)`` after the policy acted at step t (e.g. a rerun logger).
            progress: a tqdm-like object whose ``update(1)`` is called per step.
            slot_steps: (E,) each slot's horizon (at most ``steps``): a success at a step ``t >=
                slot_steps[i]`` does not count; ``None``: ``steps`` for all.
            skip_finished: ``stop_when_all_succeeded``, and ``transform`` / ``policy`` see only the
                running slots' rows (with ``"slot"``, their slot indices), the finished ones step with
                a zero action and are not rendered. The same outcome for a policy whose rows do not
                interact, up to float rounding. Not with ``record`` or ``on_step``.
        """
        steps = self.max_steps if steps is None else int(steps)
        if not 1 <= steps <= self.max_steps:
            raise ValueError(f"steps must be in [1, {self.max_steps}] (the envs' max_steps), got {steps}")
        seeds = [int(s) for s in seeds]
        if slot_steps is None:
            horizon = torch.full((self.num_slots,), steps, dtype=torch.int64)
        else:
            horizon = torch.as_tensor([int(h) for h in slot_steps], dtype=torch.int64)
            if horizon.shape != (self.num_slots,) or bool((horizon < 1).any()) or bool((horizon > steps).any()):
                raise ValueError(f"slot_steps must give every slot ({self.num_slots}) a horizon in [1, {steps}], "
                                 f"got {list(slot_steps)}")
        if skip_finished and (record or on_step is not None):
            raise ValueError("skip_finished leaves finished slots out of the policy's batch: it takes neither "
                             "record nor on_step (they see every slot)")
        obs = self.reset(seeds)
        success = torch.zeros(self.num_slots, dtype=torch.bool)
        first = torch.full((self.num_slots,), -1, dtype=torch.int64)
        recs: dict[Any, list[torch.Tensor]] = {k: [] for k in record}
        done_steps = 0
        settle = stop_when_all_succeeded or skip_finished
        for t in range(steps):
            running = ~success & (horizon > t)  # the slots whose outcome can still change
            if settle and not bool(running.any()):
                break
            sub = obs
            if skip_finished:
                idx = running.nonzero().squeeze(1)
                sub = obs[idx.to(obs.device)] if obs.device is not None else obs[idx]
                sub.set("slot", idx.to(sub.device) if sub.device is not None else idx)
            if transform is not None:
                sub = transform(sub)
            sub = policy(sub)
            action = sub.get("action")
            if skip_finished:  # the finished slots step with a zero action
                full = action.new_zeros((self.num_slots, *action.shape[1:]))
                full[idx.to(action.device)] = action
                action = full
            for k in record:
                recs[k].append(sub.get(k).detach().cpu())
            if on_step is not None:
                on_step(t, sub)
            # with skip_finished, only the slots the next observation is for are rendered
            obs = self.step(action, running if settle else None,
                            render_slots=~success & (horizon > t + 1) if skip_finished else None)
            s = obs.get(keys.SUCCESS).reshape(self.num_slots).cpu() & (horizon > t)
            first[(s & ~success)] = t
            success |= s
            done_steps = t + 1
            if progress is not None:
                progress.update(1)
        return RolloutResult(
            tasks=list(self.tasks), seeds=seeds, success=success, first_success=first, steps=done_steps,
            records={k: torch.stack(v) for k, v in recs.items()},
        )
