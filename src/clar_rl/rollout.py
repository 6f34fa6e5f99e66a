"""Batched rollouts of any tensordict policy over MetaWorld envs with the point-cloud chain.

One implementation serves demonstration collection (``clar_rl.data.demos``), behaviour-cloning
evaluation (``clar_rl.bc``) and ``recipes/demo.py``::

    pool = TaskPool(["reach"] * 25, cameras=["corner"], num_workers=8)
    result = pool.rollout(policy, seeds=eval_seeds("reach", 25), steps=200)
    result.success          # (25,) bool: success at ANY step of the episode

Design:
- CPU physics runs in ``ParallelEnv`` workers (a ``SerialEnv`` of several envs each; everything
  in-process through one ``SerialEnv`` when ``num_workers <= 1``). The workers write
  ``render_state``; the parent renders every env of a task with ONE batched call of that task's
  :func:`~clar_rl.transforms.point_cloud_transforms` chain (used as a module, as it is).
- Several tasks can share one pool (an evaluation of 15 tasks x 25 rollouts is one batch). Their
  ``render_state`` arrays differ in length (ngeom, ncam, nlight), so each worker env pads them to the
  pool's maximum (:class:`PadRenderState`) and the parent slices each task's rows back before
  rendering.
- Every episode is started from an explicit seed (``reset(episode_seed=...)`` re-seeds the env's
  own RNG first), so an episode's initial state depends on its seed only, never on its slot in the
  batch or on earlier episodes: a batch of seeds gives the same episodes as the seeds one by one.
- Success counts at ANY step (Lift3D's protocol: ``info["success"]`` at any step within 200 steps).

Seeds: demonstrations and evaluations draw from disjoint ranges, defined here only
(:data:`DEMO_SEED_RANGE`, :data:`EVAL_SEED_RANGE`, :func:`demo_seeds`, :func:`eval_seeds`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import partial
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Composite, Unbounded
from torchrl.envs import ParallelEnv, SerialEnv, Transform, TransformedEnv

from clar_rl import keys
from clar_rl.envs import EVAL_TASKS, MetaWorldEnv, normalize_task, task_model
from clar_rl.envs.tasks import ALL_TASKS

__all__ = [
    "DEMO_SEED_RANGE",
    "EVAL_SEED_RANGE",
    "SEEDS_PER_TASK",
    "demo_seeds",
    "eval_seeds",
    "SeededMetaWorldEnv",
    "PadRenderState",
    "TaskPool",
    "RolloutResult",
]

# ----------------------------------------------------------------------------------------------
# Seeds: ONE place. Task t's demo seeds are DEMO_SEED_RANGE.start + t*SEEDS_PER_TASK + i, its
# evaluation seeds EVAL_SEED_RANGE.start + t*SEEDS_PER_TASK + i, with t the task's index in
# ALL_TASKS. The two ranges do not overlap, so no evaluation episode starts from a demo's seed.
# ----------------------------------------------------------------------------------------------
SEEDS_PER_TASK = 10_000
DEMO_SEED_RANGE = range(0, len(ALL_TASKS) * SEEDS_PER_TASK)
EVAL_SEED_RANGE = range(10_000_000, 10_000_000 + len(ALL_TASKS) * SEEDS_PER_TASK)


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


# ----------------------------------------------------------------------------------------------
# Worker-side envs
# ----------------------------------------------------------------------------------------------
class SeededMetaWorldEnv(MetaWorldEnv):
    """:class:`~clar_rl.envs.MetaWorldEnv` whose ``reset(episode_seed=s)`` re-seeds the env first.

    The initial state of that episode is then a function of ``s`` alone (the env draws it from its
    own RNG right after seeding). Batched envs pass per-env seeds as
    ``reset(list_of_kwargs=[{"episode_seed": s0}, ...])``.
    """

    def _reset(self, tensordict: TensorDictBase | None = None, episode_seed: int | None = None, **kwargs: Any):
        if episode_seed is not None:
            self.set_seed(int(episode_seed))
        return super()._reset(tensordict, **kwargs)


def _render_state_counts(task: str) -> dict[str, int]:
    m = task_model(task)
    return {"geom": m.ngeom, "cam": m.ncam, "light": m.nlight}


def _leaf_kind(name: str) -> str:
    for kind in ("geom", "cam", "light"):
        if name.startswith(kind + "_"):
            return kind
    raise KeyError(f"render_state entry {name!r} is not a geom_*/cam_*/light_* array; PadRenderState cannot size it")


class PadRenderState(Transform):
    """Zero-pad every ``render_state`` array along its element axis to fixed counts.

    ``counts = {"geom": G, "cam": C, "light": L}``. Lets envs of different tasks (different ngeom)
    share one batched env; :meth:`TaskPool.observe` slices each task's rows back before rendering.
    Operates on unbatched env outputs (``(n, ...)`` arrays, element axis first).
    """

    def __init__(self, counts: dict[str, int]):
        super().__init__(in_keys=[], out_keys=[])
        self.counts = dict(counts)

    def _pad(self, td: TensorDictBase) -> TensorDictBase:
        rs = td.get(keys.RENDER_STATE)
        nb = td.batch_dims
        for name, x in list(rs.items()):
            n = self.counts[_leaf_kind(name)]
            have = x.shape[nb]
            if have < n:
                pad = x.new_zeros((*x.shape[:nb], n - have, *x.shape[nb + 1 :]))
                rs.set(name, torch.cat([x, pad], dim=nb))
        return td

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._pad(next_tensordict)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._pad(tensordict_reset)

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
    if counts is None:
        return env
    return TransformedEnv(env, PadRenderState(counts))


# ----------------------------------------------------------------------------------------------
# The pool
# ----------------------------------------------------------------------------------------------
@dataclass
class RolloutResult:
    """Per-episode outcome of :meth:`TaskPool.rollout` (E episodes, in slot order).

    success: (E,) bool, success at any step; first_success: (E,) int64 step index (0-based, of the
    step whose outcome succeeded) or -1; steps: steps actually run; records: key -> (steps, E, ...)
    CPU tensors of the observations/actions asked for (the observation the action was taken on).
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


class TaskPool:
    """A fixed batch of env slots (``tasks[i]`` is slot i's task) with the point-cloud chains.

    Args:
        tasks: one task name per slot (E slots), any mix of MetaWorld tasks.
        cameras, height, width, num_points, crop, colors, fps_backend: the point-cloud chain
            (:func:`~clar_rl.transforms.point_cloud_transforms`), one chain per distinct task.
        num_workers: ``ParallelEnv`` worker processes (each steps ``ceil(E / num_workers)`` envs
            in a ``SerialEnv``); ``<= 1``: every env in this process (``SerialEnv``).
        max_steps: episode length of the envs (rollouts run at most this many steps).
        device: render device (``None``: GPU if Warp sees one); clouds come out there.
        keep_images: keep per-camera images in the observations (for rerun logging).

    Call :meth:`close` (or use as a context manager) to stop the workers.
    """

    def __init__(
        self,
        tasks: Sequence[str],
        *,
        cameras: Sequence[str] = ("corner",),
        height: int = 128,
        width: int = 128,
        num_points: int = 1024,
        crop: dict | None = None,
        colors: bool = False,
        fps_backend: str = "auto",
        num_workers: int = 1,
        max_steps: int = 200,
        device: str | None = None,
        keep_images: bool = False,
    ) -> None:
        from clar_rl.transforms import point_cloud_transforms

        self.tasks = [normalize_task(t) for t in tasks]
        if not self.tasks:
            raise ValueError("TaskPool needs at least one slot")
        self.num_slots = len(self.tasks)
        self.max_steps = int(max_steps)
        self.task_names = list(dict.fromkeys(self.tasks))
        self.task_index = torch.tensor([self.task_names.index(t) for t in self.tasks])
        self.groups = {t: torch.tensor([i for i, s in enumerate(self.tasks) if s == t]) for t in self.task_names}
        counts = {t: _render_state_counts(t) for t in self.task_names}
        self.counts = counts
        pad = None
        if len(self.task_names) > 1:
            pad = {k: max(c[k] for c in counts.values()) for k in ("geom", "cam", "light")}
        # slots beyond E (to fill the last worker) run copies of the last task and are ignored
        workers = max(1, min(int(num_workers), self.num_slots))
        per_worker = math.ceil(self.num_slots / workers)
        slots = self.tasks + [self.tasks[-1]] * (workers * per_worker - self.num_slots)
        self._total = len(slots)
        fns = [partial(_make_worker_env, t, self.max_steps, pad) for t in slots]
        if workers == 1:
            self.env = SerialEnv(len(fns), fns)
            self._nested = False
        else:
            self.env = ParallelEnv(
                workers, [partial(SerialEnv, per_worker, fns[w * per_worker:(w + 1) * per_worker]) for w in range(workers)]
            )
            self._nested = True
        self._per_worker = per_worker
        self.chains = {
            t: point_cloud_transforms(
                t, list(cameras), height=height, width=width, num_points=num_points, colors=colors,
                crop=crop, keep_images=keep_images, device=device, fps_backend=fps_backend,
            )
            for t in self.task_names
        }
        self.keep_images = keep_images

    # ------------------------------------------------------------------ plumbing
    def __enter__(self) -> "TaskPool":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if not self.env.is_closed:
            self.env.close()

    def _reset_kwargs(self, seeds: Sequence[int]) -> dict[str, Any]:
        seeds = [int(s) for s in seeds] + [int(seeds[-1])] * (self._total - len(seeds))
        per_env = [{"episode_seed": s} for s in seeds]
        if not self._nested:
            return {"list_of_kwargs": per_env}
        k = self._per_worker
        return {"list_of_kwargs": [{"list_of_kwargs": per_env[w * k:(w + 1) * k]} for w in range(len(per_env) // k)]}

    def observe(self, raw: TensorDictBase) -> TensorDict:
        """Env output (``(E_total,)``, with ``render_state``) -> observation of the E slots.

        Returns ``point_cloud`` (E, N, 3|6) on the render device, ``point_cloud_num_valid``,
        ``robot_state``, ``state``, ``success`` (E, 1), ``task_id`` (E,) int64 (index into
        :attr:`task_names`) and, with ``keep_images``, ``cameras``. All on the render device.
        """
        raw = raw.reshape(-1)[: self.num_slots]
        clouds: dict[str, TensorDictBase] = {}
        for task, idx in self.groups.items():
            # no device on the sub-tensordict: the chain's outputs stay where it renders (the GPU),
            # instead of being copied back to the workers' CPU device
            sub = raw[idx].select(keys.RENDER_STATE).clone().clear_device_()
            rs = sub.get(keys.RENDER_STATE)
            c = self.counts[task]
            for name, x in list(rs.items()):
                rs.set(name, x[:, : c[_leaf_kind(name)]].contiguous())
            clouds[task] = self.chains[task](sub).exclude(keys.RENDER_STATE)
        first = next(iter(clouds.values()))
        device = first.get(keys.POINT_CLOUD).device
        out = TensorDict(
            {
                keys.STATE: raw.get(keys.STATE),
                keys.ROBOT_STATE: raw.get(keys.ROBOT_STATE),
                keys.SUCCESS: raw.get(keys.SUCCESS),
                keys.TASK_ID: self.task_index.clone(),
            },
            batch_size=[self.num_slots],
        ).to(device)
        for task, idx in self.groups.items():
            part = clouds[task]
            for key in part.keys(True, True):
                v = part.get(key)
                if key not in out.keys(True, True):
                    out.set(key, v.new_zeros((self.num_slots, *v.shape[1:])))
                out.get(key)[idx.to(device)] = v
        return out

    def reset(self, seeds: Sequence[int]) -> TensorDict:
        """Reset every slot, slot i from ``seeds[i]``; returns :meth:`observe` of the reset."""
        if len(seeds) != self.num_slots:
            raise ValueError(f"need one seed per slot ({self.num_slots}), got {len(seeds)}")
        return self.observe(self.env.reset(**self._reset_kwargs(seeds)))

    def step(self, action: torch.Tensor) -> TensorDict:
        """Step every slot with ``action`` (E, 4); returns :meth:`observe` of the next state."""
        a = action.detach().to("cpu", torch.float32)
        if a.shape[0] < self._total:
            a = torch.cat([a, a.new_zeros(self._total - a.shape[0], *a.shape[1:])])
        a = a.reshape(*self.env.batch_size, *a.shape[1:])
        out = self.env.step(TensorDict({"action": a}, batch_size=self.env.batch_size))
        return self.observe(out.get("next"))

    # ------------------------------------------------------------------ rollout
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
    ) -> RolloutResult:
        """Run ``policy`` from ``seeds`` for ``steps`` steps (default: ``max_steps``).

        Args:
            policy: tensordict module reading the observation (see :meth:`observe`, plus what
                ``transform`` adds) and writing ``action`` (E, 4).
            transform: applied to every observation before the policy (e.g. a frozen
                ``CLAREncode``: one encoder call per step for the whole batch).
            record: keys to keep per step (observation + ``action``), returned on the CPU.
            stop_when_all_succeeded: stop once every slot has succeeded (the outcome cannot
                change any more); for evaluations, not for demonstrations.
            on_step: ``on_step(t, td)`` after the policy acted at step t (e.g. a rerun logger).
            progress: a tqdm-like object whose ``update(1)`` is called per step.
        """
        steps = self.max_steps if steps is None else int(steps)
        if not 1 <= steps <= self.max_steps:
            raise ValueError(f"steps must be in [1, {self.max_steps}] (the envs' max_steps), got {steps}")
        seeds = [int(s) for s in seeds]
        obs = self.reset(seeds)
        success = torch.zeros(self.num_slots, dtype=torch.bool)
        first = torch.full((self.num_slots,), -1, dtype=torch.int64)
        recs: dict[Any, list[torch.Tensor]] = {k: [] for k in record}
        done_steps = 0
        for t in range(steps):
            if transform is not None:
                obs = transform(obs)
            obs = policy(obs)
            for k in record:
                recs[k].append(obs.get(k).detach().cpu())
            if on_step is not None:
                on_step(t, obs)
            obs = self.step(obs.get("action"))
            s = obs.get(keys.SUCCESS).reshape(self.num_slots).cpu()
            first[(s & ~success)] = t
            success |= s
            done_steps = t + 1
            if progress is not None:
                progress.update(1)
            if stop_when_all_succeeded and bool(success.all()):
                break
        return RolloutResult(
            tasks=list(self.tasks), seeds=seeds, success=success, first_success=first, steps=done_steps,
            records={k: torch.stack(v) for k, v in recs.items()},
        )


def default_eval_tasks() -> tuple[str, ...]:
    """The paper's 15 evaluation tasks (``clar_rl.envs.EVAL_TASKS``)."""
    return tuple(EVAL_TASKS)
