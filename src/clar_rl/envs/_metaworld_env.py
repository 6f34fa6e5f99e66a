"""MetaWorld v3 tasks as TorchRL environments (MuJoCo C physics on the CPU).

One :class:`MetaWorldEnv` wraps one MetaWorld goal-observable task env. It writes, after every reset
and step, the MetaWorld state vector, the 4-D robot state, the task's ``success`` flag and the
world-frame poses a batched renderer needs (``render_state``), all read from the env's live
``MjData`` after MetaWorld's own ``mj_forward``::

    state                     (39,)          float32  MetaWorld observation (hand xyz, gripper,
                                                      object poses, previous frame, goal xyz)
    robot_state               (4,)           float32  hand xyz (metres, world) + clip(finger gap / 0.1, 0, 1)
    success                   (1,)           bool     MetaWorld's info["success"] of this step
                                                      (False after a reset)
    reward                    (1,)           float32  MetaWorld's dense reward (v2 reward functions, 0..10)
    done/terminated/truncated (1,)           bool
    render_state/geom_xpos    (ngeom, 3)     float32  world metres
    render_state/geom_xmat    (ngeom, 3, 3)  float32  world-from-geom rotation
    render_state/cam_xpos     (ncam, 3)      float32  world metres
    render_state/cam_xmat     (ncam, 3, 3)   float32  world-from-camera rotation (MuJoCo camera
                                                      frame: -z forward, +x right, +y up)
    render_state/light_xpos   (nlight, 3)    float32  world metres
    render_state/light_xdir   (nlight, 3)    float32  unit direction, world
    render_state/site_xpos    (nsite, 3)     float32  world metres (sites are drawn as MuJoCo draws them)
    render_state/site_xmat    (nsite, 3, 3)  float32  world-from-site rotation
    action                    (4,)           float32  in [-1, 1]: hand dxyz (x 1 cm, MetaWorld's
                                                      action_scale) and gripper effort

Seeding (MetaWorld issues #350, #446: ``reset(seed)`` is ignored and initial object/goal positions
come from the global numpy RNG unless ``seeded_rand_vec`` is on): the wrapped env draws a fresh
random vector at every reset from its own ``np_random``, which :meth:`MetaWorldEnv.set_seed`
re-seeds: ``set_seed(s)`` then resets give the same initial states for the same ``s`` whatever
happened before, never touching the global numpy RNG. ``ParallelEnv``/collectors seed each worker
with its own seed (TorchRL chains ``seed_generator``), so workers differ.

Episodes: ``terminated`` is always False unless ``terminate_on_success=True`` (MetaWorld itself never
terminates); ``truncated`` becomes True at ``max_steps`` (default 200, at most MetaWorld's 500-step
limit; stepping further without a reset raises).
"""

from __future__ import annotations

import functools
import secrets
import warnings
from collections.abc import Sequence
from typing import Any

import mujoco
import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from clar_rl.core import keys
from clar_rl.envs.actions import check_action
from clar_rl.envs._compat import apply_metaworld_patch, fix_weld_eq_data
from clar_rl.envs._scene import (RENDER_KEYS, camera_names, normalize_cameras, pose_shape, render_state_from_data,
                                 resolve_cameras)
from clar_rl.envs.sites import register_model_source
from clar_rl.envs._tasks import metaworld_name, normalize_task

__all__ = ["METAWORLD_MAX_PATH_LENGTH", "MetaWorldEnv", "make_metaworld_env", "task_model"]

#: MetaWorld's own episode limit: its ``step`` raises past this many steps.
METAWORLD_MAX_PATH_LENGTH = 500

_STATE_DIM = 39
_ROBOT_STATE_DIM = 4
_ACTION_DIM = 4
_CONSTRUCTION_SEED = 0  # only seeds MetaWorld's construction-time reset (global RNG restored)


def _build_metaworld_env(task: str) -> Any:
    """MetaWorld's goal-observable env of ``task``, built without touching the global numpy RNG: a
    seeded construction restores the global state afterwards (unseeded, it would advance it), and
    its construction-time reset is discarded (our seeding replaces the random vector)."""
    apply_metaworld_patch()
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE

    env = ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE[f"{metaworld_name(task)}-goal-observable"](seed=_CONSTRUCTION_SEED)
    # Draw a fresh random vector at every reset, from env.np_random (not the global RNG).
    env._freeze_rand_vec = False
    env.seeded_rand_vec = True
    register_model_source(env.model, env.model_name)  # so a WarpScene of env.model can draw its sites
    return env


def _check_max_steps(max_steps: int) -> int:
    if not 1 <= int(max_steps) <= METAWORLD_MAX_PATH_LENGTH:
        raise ValueError(f"max_steps must be in [1, {METAWORLD_MAX_PATH_LENGTH}] (MetaWorld raises past its "
                         f"{METAWORLD_MAX_PATH_LENGTH}-step limit), got {max_steps}")
    return int(max_steps)


def _seed_or_entropy(seed: int | None, bits: int) -> int:
    """``seed`` (``ValueError`` below 0), or ``bits`` bits of OS entropy for ``None`` (never the global RNG)."""
    seed = secrets.randbits(bits) if seed is None else int(seed)
    if seed < 0:
        raise ValueError(f"seed must be >= 0, got {seed}")
    return seed


def _close_quietly(env: Any) -> None:
    """Close a MetaWorld env (if built) without its warnings."""
    if env is not None:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            env.close()


@functools.lru_cache(maxsize=None)
def _task_model_cached(task: str) -> mujoco.MjModel:
    env = _build_metaworld_env(task)
    model = mujoco.MjModel.from_xml_path(env.model_name)
    fix_weld_eq_data(model)
    register_model_source(model, env.model_name)  # so a WarpScene can draw its sites
    env.close()
    return model


def task_model(task: str) -> mujoco.MjModel:
    """The task's ``MjModel``, compiled once per process (cached; treat it as read-only).

    For a renderer in a process that holds no env (e.g. the parent of a ``ParallelEnv``). It is
    the model as compiled from MetaWorld's XML (with the weld fix of :mod:`clar_rl.envs._compat`),
    so it lacks MetaWorld's reset-time ``body_pos``/``site_pos`` edits: render it from the
    ``render_state`` poses the env writes (which include those edits), never from ``qpos`` alone.

    Raises:
        ValueError: unknown task (the message lists the valid names).
    """
    return _task_model_cached(normalize_task(task))


def _set_specs(env: EnvBase, m: mujoco.MjModel, batch: tuple[int, ...], render_state: bool = True) -> None:
    """The specs of both MetaWorld envs (this one, ``batch=()``, and the batched warp env's)."""
    f32 = torch.float32

    def flag() -> Categorical:
        return Categorical(n=2, shape=(*batch, 1), dtype=torch.bool)

    obs = {keys.STATE: Unbounded((*batch, _STATE_DIM), dtype=f32),
           keys.ROBOT_STATE: Unbounded((*batch, _ROBOT_STATE_DIM), dtype=f32), keys.SUCCESS: flag()}
    if render_state:
        obs[keys.RENDER_STATE] = Composite(
            {k: Unbounded((*batch, getattr(m, "n" + k.split("_")[0]), *pose_shape(k)), dtype=f32) for k in RENDER_KEYS},
            shape=batch)
    env.observation_spec = Composite(obs, shape=batch)
    env.action_spec = Bounded(-1.0, 1.0, shape=(*batch, _ACTION_DIM), dtype=f32)
    env.reward_spec = Unbounded((*batch, 1), dtype=f32)
    env.done_spec = Composite(done=flag(), terminated=flag(), truncated=flag(), shape=batch)


class MetaWorldEnv(EnvBase):
    """One MetaWorld v3 task (goal observable) as a TorchRL env, batch_size ``()``.

    Args:
        task: task name, with or without ``-v3`` (``"reach"``, ``"bin-picking-v3"``).
        seed: seed of the env's own RNG (initial object/goal positions). ``None``: a seed drawn
            from OS entropy (not from the global numpy RNG); call :meth:`set_seed` to fix it.
        max_steps: episode length: ``truncated`` is True after this many steps (1..500).
        cameras: camera names, checked against the model's and kept for a renderer (``self.cameras``).
        device: device of the output tensors.
        frame_skip: MuJoCo substeps per env step; ``None`` keeps MetaWorld's (5, i.e. 12.5 ms of
            2.5 ms steps). Other values change the dynamics the scripted experts were tuned for.
        terminate_on_success: ``terminated`` (and ``done``) at the first step with ``success`` (default
            off: MetaWorld never terminates; the paper counts success at any step of a rollout).

    Attributes:
        task: canonical task name (no ``-v3``).
        camera_names: names of the model's cameras, in MuJoCo id order (``render_state`` row
            order of ``cam_xpos``/``cam_xmat``).

    Raises:
        ValueError: unknown task (the message lists the valid names), bad ``max_steps``,
            unknown camera name.
    """

    def __init__(
        self,
        task: str,
        *,
        seed: int | None = None,
        max_steps: int = 200,
        cameras: Sequence[str] | None = None,
        device: torch.device | str = "cpu",
        frame_skip: int | None = None,
        terminate_on_success: bool = False,
    ) -> None:
        task = normalize_task(task)
        max_steps = _check_max_steps(max_steps)
        super().__init__(device=device, batch_size=torch.Size([]))
        self.task = task
        self.max_steps = max_steps
        self.terminate_on_success = bool(terminate_on_success)
        self._env = _build_metaworld_env(task)
        if frame_skip is not None:
            if int(frame_skip) < 1:
                raise ValueError(f"frame_skip must be >= 1, got {frame_skip}")
            self._env.frame_skip = int(frame_skip)
        model = self._env.model
        self.camera_names: tuple[str, ...] = tuple(camera_names(model))
        self.cameras: tuple[str, ...] | None = None if cameras is None else normalize_cameras(cameras)
        if self.cameras is not None:
            resolve_cameras(model, self.cameras)  # an unknown name raises, listing the model's cameras
        self._hand_id, self._rclaw_id, self._lclaw_id = (model.body(b).id for b in ("hand", "rightclaw", "leftclaw"))
        self._step_count = 0
        self._seed: int | None = None
        _set_specs(self, model, ())
        self.set_seed(seed)

    # ------------------------------------------------------------------ properties
    @property
    def mj_model(self) -> mujoco.MjModel:
        """The env's ``MjModel`` (MetaWorld edits ``body_pos``/``site_pos`` of it at reset)."""
        return self._env.model

    @property
    def mj_data(self) -> mujoco.MjData:
        """The env's live ``MjData`` (same process only)."""
        return self._env.data

    @property
    def metaworld_env(self) -> Any:
        """The wrapped MetaWorld env (``SawyerXYZEnv`` subclass)."""
        return self._env

    @property
    def current_seed(self) -> int | None:
        """The seed last given to :meth:`set_seed` (after ``None`` was replaced by entropy)."""
        return self._seed

    # ------------------------------------------------------------------ readers
    def _robot_state(self) -> np.ndarray:
        """(4,) float64: hand body xpos (world metres) + clip(|rightclaw - leftclaw| / 0.1, 0, 1), from
        the live ``MjData``: MetaWorld's ``obs[:4]`` without its clip to the hand observation box."""
        d = self._env.data
        gap = np.linalg.norm(d.xpos[self._rclaw_id] - d.xpos[self._lclaw_id])
        return np.concatenate([d.xpos[self._hand_id], [np.clip(gap / 0.1, 0.0, 1.0)]])

    def _output(self, obs: np.ndarray, success: bool, terminated: bool, truncated: bool,
                reward: float | None) -> TensorDict:
        out: dict[str, Any] = {
            keys.STATE: torch.from_numpy(np.asarray(obs, dtype=np.float32)),
            keys.ROBOT_STATE: torch.from_numpy(self._robot_state().astype(np.float32)),
            keys.SUCCESS: torch.tensor([success]),
            keys.RENDER_STATE: render_state_from_data(self._env.data),
            "done": torch.tensor([terminated or truncated]),
            "terminated": torch.tensor([terminated]),
            "truncated": torch.tensor([truncated]),
        }
        if reward is not None:
            out["reward"] = torch.tensor([reward], dtype=torch.float32)
        td = TensorDict(out, batch_size=self.batch_size)
        if self.device is not None and self.device.type != "cpu":
            td = td.to(self.device, non_blocking=True)
        return td

    # ------------------------------------------------------------------ EnvBase API
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDict:
        obs, _ = self._env.reset()
        # MetaWorld's reset ends with its own set_state/mj_forward, but some tasks edit model
        # poses (goal sites) afterwards; one more forward makes every x* field of MjData reflect
        # the final model. It does not change qpos/qvel or the dynamics of the next step.
        mujoco.mj_forward(self._env.model, self._env.data)
        self._step_count = 0
        return self._output(obs, False, False, False, None)

    def _step(self, tensordict: TensorDictBase) -> TensorDict:
        if self._step_count >= self.max_steps:
            raise RuntimeError(
                f"MetaWorldEnv({self.task!r}) stepped past max_steps={self.max_steps}: "
                "reset it first (truncated was True)"
            )
        action = check_action(tensordict.get("action").detach(), (_ACTION_DIM,), env=f"MetaWorldEnv({self.task!r})",
                              steps=[self._step_count], label=lambda _: f"seed {self._seed}")
        action = np.clip(action.to("cpu", torch.float32).numpy(), -1.0, 1.0)
        obs, reward, _, _, info = self._env.step(action)
        self._step_count += 1
        success = bool(float(info.get("success", 0.0)) > 0.5)
        truncated = self._step_count >= self.max_steps
        terminated = self.terminate_on_success and success
        return self._output(obs, success, terminated, truncated, float(reward))

    def _set_seed(self, seed: int | None) -> None:
        """Seed the env's own RNG (``None``: from OS entropy); the next reset draws from it."""
        seed = _seed_or_entropy(seed, 32)
        self._env.seed(seed)
        self._seed = seed

    def close(self, *, raise_if_closed: bool = True) -> None:
        self.is_closed = True
        _close_quietly(self.__dict__.get("_env"))

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(task={self.task!r}, max_steps={self.max_steps}, "
            f"seed={self._seed}, device={self.device})"
        )


def make_metaworld_env(task: str, **kwargs: Any) -> MetaWorldEnv:
    """``MetaWorldEnv(task, **kwargs)``, e.g. for ``ParallelEnv(4, functools.partial(make_metaworld_env, "reach"))``."""
    return MetaWorldEnv(task, **kwargs)
