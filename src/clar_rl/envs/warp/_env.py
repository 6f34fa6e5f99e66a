"""MetaWorld v3 physics batched on mujoco-warp: N worlds of one task behind one TorchRL env.

:class:`MetaWorldWarpEnv` (``batch_size=[N]``) writes the same keys and specs as
:class:`~clar_rl.envs.MetaWorldEnv`, batched (``state (N, 39)``, ``robot_state (N, 4)``,
``success (N, 1)``, ``reward``, ``done/terminated/truncated (N, 1)``, ``render_state/* (N, ...)``),
as torch tensors on the env's device. Per step, everything stays on the device: MetaWorld's action
semantics in one Warp kernel (:func:`~clar_rl.envs.actions.apply_action_kernel`); ``frame_skip`` (5)
``mujoco_warp.step`` substeps, then kinematics and camera poses (MetaWorld's post-step ``mj_forward``
only refreshes positions for the observation); the 39-D observation, clipped to MetaWorld's
observation box, and the task's ``success`` test, in torch from the device data (a per-task table:
:mod:`clar_rl.envs.warp._tasks`). On CUDA, action and substeps run as one captured CUDA graph; if
capture fails the env warns once and launches the same kernels uncaptured.

Resets (every ``max_steps`` steps, or masked worlds through ``_reset``) run MetaWorld's own
``reset`` on a CPU MetaWorld instance with the world's own RNG and upload the result, the reset-time
model edits ``body_pos``/``site_pos`` included (per-world model rows); the reset observation is
MetaWorld's own. Seeding: :meth:`MetaWorldWarpEnv.set_world_seeds`; reset workers and the fast hand
reset (``exact_reset=False``): :mod:`clar_rl.envs.warp._resets`.

Not faithful to MetaWorld (documented limits):

* ``reward`` is 0 (MetaWorld's dense v2 rewards are not ported; ``success`` is);
* physics is mujoco-warp's float32 engine, not C MuJoCo's float64: trajectories from the same
  state and actions drift apart (bounded per task by the parity tests);
* MetaWorld's unstable-simulation fallback (``_did_see_sim_exception``) is not reproduced.

Every MetaWorld v3 task is ported: :data:`clar_rl.envs.warp.WARP_TASKS` has a row for each.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs import EnvBase

from clar_rl.core import keys
from clar_rl.envs.actions import apply_action_kernel, check_action
from clar_rl.envs._metaworld_env import (_ACTION_DIM, _STATE_DIM, _build_metaworld_env, _check_max_steps,
                                         _close_quietly, _seed_or_entropy, _set_specs)
from clar_rl.envs._scene import RENDER_KEYS, _torch_device, _warp, default_render_device
from clar_rl.envs._tasks import normalize_task
from clar_rl.envs.warp._resets import (
    _RESET_FIELDS,
    _reset_pool,
    _worker_reset,
    install_fast_hand_reset,
    metaworld_reset_records,
)
from clar_rl.envs.warp._task_kinds import compile_task, object_poses, success_test, touching_main_object
from clar_rl.envs.warp._tasks import WARP_TASKS, WarpTaskSpec

__all__ = ["MetaWorldWarpEnv"]

_FLUSH_MARGIN = 1e-6  # metres: margin removed from spec_row.flush_geoms, above float32 distance noise


class MetaWorldWarpEnv(EnvBase):
    """``num_worlds`` worlds of one MetaWorld v3 task stepped together on mujoco-warp.

    Args:
        task: a MetaWorld v3 task (:data:`clar_rl.envs.warp.WARP_TASKS`), with or without ``-v3``.
        num_worlds: N, the batch size.
        device: ``"cuda"``, ``"cuda:N"``, ``"cpu"`` (Warp's CPU device) or ``None`` (GPU if Warp
            sees one). Outputs are torch tensors on it.
        seed: world ``i`` is seeded with ``seed + i`` (``None``: drawn from OS entropy).
        max_steps: ``truncated`` becomes True after this many steps (1..500).
        render_state: write ``render_state`` (world poses for the point-cloud transforms); off
            saves one device copy of every geom pose per step.
        exact_reset: run MetaWorld's full reset, hand-homing simulation included (slow: 100 C
            physics steps per world); default: the cached hand homing (:mod:`clar_rl.envs.warp._resets`).
        terminate_on_success: ``terminated`` (and ``done``) at the first successful step.
        reset_workers: processes that compute MetaWorld resets (each with its own CPU MetaWorld
            instance), prefetching every world's next reset while the device steps. ``None``: 0
            on the CPU device, ``min(16, cores - 1)`` on CUDA. 0: resets run in this process.
        check_actions: refuse a non-finite action naming the world and step (one host sync per step
            on a GPU); off only where the caller checked the batch (``TaskPool``). The shape is
            always checked.

    Contact / constraint budgets and the box-box collider are the task table's
    (:class:`~clar_rl.envs.warp.WarpTaskSpec` ``nconmax``, ``njmax``, ``box_box``).

    Raises:
        ValueError: unknown task (the message lists the valid ones), bad sizes.
    """

    def __init__(
        self,
        task: str,
        num_worlds: int,
        device: str | torch.device | None = None,
        seed: int | None = None,
        max_steps: int = 200,
        *,
        render_state: bool = True,
        exact_reset: bool = False,
        terminate_on_success: bool = False,
        reset_workers: int | None = None,
        check_actions: bool = True,
    ) -> None:
        wp = _warp()
        import mujoco_warp as mjw

        task = normalize_task(task)
        self.spec_row: WarpTaskSpec = WARP_TASKS[task]
        num_worlds = int(num_worlds)
        if num_worlds < 1:
            raise ValueError(f"num_worlds must be >= 1, got {num_worlds}")
        max_steps = _check_max_steps(max_steps)
        wp_device = wp.get_device(str(device) if device is not None else default_render_device())
        super().__init__(device=_torch_device(wp_device), batch_size=torch.Size([num_worlds]))
        self.task = task
        self.num_worlds = num_worlds
        self.max_steps = max_steps
        self.write_render_state = bool(render_state)
        self.exact_reset = bool(exact_reset)
        self.terminate_on_success = bool(terminate_on_success)
        self.check_actions = bool(check_actions)
        self._wp_device = wp_device

        # One CPU MetaWorld instance does the in-process resets (MetaWorld's own randomisation code).
        self._mw = mw = _build_metaworld_env(task)
        self.mj_model = mjm = mw.model
        self.substeps = int(mw.frame_skip)
        if not self.exact_reset:
            install_fast_hand_reset(mw, self.spec_row.contact_free_homing)

        with wp.ScopedDevice(wp_device):
            self._m = mjw.put_model(mjm, batch_sizes={"body_pos": num_worlds, "site_pos": num_worlds})
            if self.spec_row.box_box == "primitive":
                # C MuJoCo collides box pairs with its dedicated box-box routine (up to 8 contacts);
                # mujoco-warp's default sends them through its convex GJK/EPA path, whose contact
                # manifold differs (2 instead of 4 points per gripper-pad/block pair in
                # shelf-place's grasp) and makes grasps hold where C MuJoCo's slip. mujoco-warp's
                # NATIVECCD disable bit does one thing only: it selects the primitive box-box path.
                self._m.opt.disableflags = int(self._m.opt.disableflags) | int(mjw.DisableBit.NATIVECCD)
            if self.spec_row.flush_geoms:
                # float32 puts geoms flush in C (distance 0.0) a hair inside: keep that contact off
                # (see clar_rl.envs.warp._tasks, "Flush geoms")
                margin = self._m.geom_margin.numpy()
                for name in self.spec_row.flush_geoms:
                    margin[:, mjm.geom(name).id] -= _FLUSH_MARGIN
                self._m.geom_margin = wp.array(margin, dtype=self._m.geom_margin.dtype)
            self._d = mjw.make_data(mjm, nworld=num_worlds, nconmax=self.spec_row.nconmax,
                                    njmax=self.spec_row.njmax)
            self._action_wp = wp.zeros((num_worlds, _ACTION_DIM), dtype=wp.float32)
        t = wp.to_torch
        d, m = self._d, self._m
        # (cvel, cdof_dot: velocity terms reset with each world, see _reset_worlds)
        self._v = {name: t(getattr(d, name)) for name in (
            "qpos", "qvel", "mocap_pos", "mocap_quat", "ctrl", "qacc_warmstart", "xpos", "xquat", "xmat", "nefc",
            "cvel", "cdof_dot", *RENDER_KEYS)}
        self._v.update(body_pos=t(m.body_pos), site_pos=t(m.site_pos))
        self._action_t = t(self._action_wp)

        self._build_tables()
        n, dev = num_worlds, self.device
        self._target = torch.zeros(n, 3, device=dev)
        self._reset_attrs: dict[str, torch.Tensor] = {}  # spec_row.reset_attrs, (N, k) per name
        self._prev = torch.zeros(n, 18, device=dev)
        self._state = torch.zeros(n, _STATE_DIM, device=dev)
        self._success = torch.zeros(n, 1, dtype=torch.bool, device=dev)
        self._steps = torch.zeros(n, dtype=torch.int64, device=dev)
        self._rngs: list[np.random.Generator] = []
        self._seeds: list[int] = []
        _set_specs(self, mjm, (n,), self.write_render_state)
        self._ready: dict[int, tuple[dict[str, np.ndarray], dict]] = {}
        self._future_of: dict[int, Any] = {}
        if reset_workers is None:
            reset_workers = min(16, (os.cpu_count() or 1) - 1) if wp_device.is_cuda else 0
        self._reset_workers = max(0, int(reset_workers))
        self._pool = _reset_pool(task, self.exact_reset, self._reset_workers) if self._reset_workers else None
        self._graph = None
        self._graph_tried = not wp_device.is_cuda
        self._sync_mode: str | None = None
        self.graph_error: str | None = None
        self.set_seed(seed)

    # ------------------------------------------------------------------ setup
    def _build_tables(self) -> None:
        m, mw, dev = self.mj_model, self._mw, self.device
        self._hand_id, self._rclaw_id, self._lclaw_id = (m.body(b).id for b in ("hand", "rightclaw", "leftclaw"))
        self._tcp_sites = [m.site("rightEndEffector").id, m.site("leftEndEffector").id]
        # the task table's sources and success test, resolved to this model (warp_task_kinds)
        self._task = compile_task(m, self.spec_row, dev)
        if self._task.needs_touching:  # MetaWorld's touching_main_object reads contact forces
            self._touch_geoms = (m.geom("leftpad_geom").id, m.geom("rightpad_geom").id, m.geom("objGeom").id)
            t, d = _warp().to_torch, self._d
            self._contact_v = {"geom": t(d.contact.geom), "efc_address": t(d.contact.efc_address),
                               "worldid": t(d.contact.worldid), "nacon": t(d.nacon), "efc_force": t(d.efc.force)}
        box = mw.sawyer_observation_space  # what MetaWorld clips its observation to
        self._obs_low = torch.tensor(box.low, dtype=torch.float32, device=dev)
        self._obs_high = torch.tensor(box.high, dtype=torch.float32, device=dev)
        wp = _warp()
        self._mocap_low = wp.vec3(*[float(x) for x in mw.mocap_low])
        self._mocap_high = wp.vec3(*[float(x) for x in mw.mocap_high])
        self._action_scale = float(mw.action_scale)

    # ------------------------------------------------------------------ properties
    @property
    def warp_data(self):
        """The mujoco-warp ``Data`` of all worlds."""
        return self._d

    @property
    def seeds(self) -> list[int]:
        """Per-world seeds given by the last :meth:`set_seed` or :meth:`set_world_seeds`."""
        return list(self._seeds)

    @property
    def step_count(self) -> torch.Tensor:
        """(N,) int64: steps since each world's last reset."""
        return self._steps

    def render_in_place(self, scene) -> TensorDict:
        """Images of every world rendered by ``scene`` (a :class:`~clar_rl.envs.WarpScene` of this
        task's model on this env's device) from this env's mujoco-warp data, read where it lies:
        no copy of poses, ordered after the last step on the device. Returns ``(N,)`` images as
        :meth:`WarpScene.render <clar_rl.envs.WarpScene.render>` does."""
        return scene.render_data(self._m, self._d, self.num_worlds, run=self._run)

    # ------------------------------------------------------------------ physics
    def _physics(self) -> None:
        wp = _warp()
        import mujoco_warp as mjw

        wp.launch(
            apply_action_kernel(),
            dim=self.num_worlds,
            inputs=[self._action_wp, self._action_scale, self._mocap_low, self._mocap_high,
                    self._d.mocap_pos, self._d.ctrl],
        )
        for _ in range(self.substeps):
            mjw.step(self._m, self._d)
        self._after_step()

    def _after_step(self) -> None:
        """Kinematics and camera poses, or, where success reads contact forces, a full forward:
        contacts and constraint forces at the step's final state, as after MetaWorld's
        ``mj_forward`` (it leaves ``qacc_warmstart`` alone, so the next step is the same)."""
        import mujoco_warp as mjw

        if self._task.needs_touching:
            mjw.forward(self._m, self._d)
        else:
            self._kinematics()

    def _kinematics(self) -> None:
        import mujoco_warp as mjw

        mjw.kinematics(self._m, self._d)
        mjw.com_pos(self._m, self._d)
        mjw.camlight(self._m, self._d)

    def _run(self, fn) -> None:
        """Run warp work on the env's device, ordered after and before torch's current stream.

        On CUDA, Warp launches on its own stream of the device (where the graph is captured);
        torch's current stream and that stream wait for each other around ``fn`` (stream waits,
        no host sync). If that fails, the env falls back to full device synchronisation.
        """
        wp = _warp()
        with wp.ScopedDevice(self._wp_device):
            if not self._wp_device.is_cuda:
                fn(None)
                return
            if self._sync_mode is None:
                try:
                    self._wp_stream = wp.get_stream(self._wp_device)
                    self._wp_stream_t = wp.stream_to_torch(self._wp_stream)
                    self._sync_mode = "streams"
                except Exception as err:  # noqa: BLE001
                    warnings.warn(f"MetaWorldWarpEnv: stream interop unavailable ({err}); synchronising",
                                  RuntimeWarning, stacklevel=3)
                    self._sync_mode = "sync"
            if self._sync_mode == "streams":
                current = torch.cuda.current_stream(self.device)
                self._wp_stream_t.wait_stream(current)
                fn(self._wp_stream)
                current.wait_stream(self._wp_stream_t)
            else:
                torch.cuda.synchronize(self.device)
                fn(None)
                wp.synchronize_device(self._wp_device)

    def _try_capture(self) -> None:
        """Capture ``_physics`` as a CUDA graph once (after one uncaptured warm-up step)."""
        wp = _warp()
        self._graph_tried = True
        try:
            with wp.ScopedDevice(self._wp_device):
                torch.cuda.synchronize(self.device)
                with wp.ScopedCapture(device=self._wp_device) as capture:
                    self._physics()
                self._graph = capture.graph
        except Exception as err:  # noqa: BLE001 - any capture failure falls back to plain launches
            self._graph = None
            self.graph_error = f"{type(err).__name__}: {err}"
            warnings.warn(
                f"MetaWorldWarpEnv: CUDA graph capture failed ({self.graph_error}); stepping uncaptured",
                RuntimeWarning,
                stacklevel=3,
            )

    def _step_physics(self) -> None:
        wp = _warp()
        if self._graph is not None:
            self._run(lambda stream: wp.capture_launch(self._graph, stream=stream))
            return
        self._run(lambda stream: self._physics())
        if not self._graph_tried:
            # the state after this (warm-up) step is the real next state; capture for later steps
            # re-runs nothing: capture only records, it does not execute.
            state = {k: self._v[k].clone() for k in ("qpos", "qvel", "mocap_pos", "ctrl", "qacc_warmstart")}
            self._try_capture()
            for k, v in state.items():
                self._v[k].copy_(v)
            self._run(lambda stream: self._after_step())

    # ------------------------------------------------------------------ observation / success
    def _current_obs(self) -> torch.Tensor:
        """(N, 18): hand xyz, gripper opening, 14 padded object slots (MetaWorld's current frame)."""
        cur = torch.cat([self._robot_state(), *object_poses(self._task, self._v, self.num_worlds, self.device)], -1)
        return torch.nn.functional.pad(cur, (0, 18 - cur.shape[-1]))

    def success_from(self, state: torch.Tensor, target: torch.Tensor, extra: dict[str, torch.Tensor]) -> torch.Tensor:
        """MetaWorld's ``info["success"]`` of the task. ``state`` (N, 39) clipped observation,
        ``target`` (N, 3) ``_target_pos``, ``extra``: ``tcp`` (N, 3), ``qpos`` (N, nq),
        ``site_xpos`` (N, nsite, 3), ``reset_attrs`` ({name: (N, k)}, the task's
        ``spec_row.reset_attrs``), ``touching`` ((N,) bool, MetaWorld's ``touching_main_object``)
        as needed by the task. Returns (N,) bool."""
        return success_test(self._task, state, target, extra)

    def _success_now(self, state: torch.Tensor) -> torch.Tensor:
        v = self._v
        tcp = v["site_xpos"][:, self._tcp_sites].mean(dim=1)
        extra = {"tcp": tcp, "qpos": v["qpos"], "site_xpos": v["site_xpos"], "reset_attrs": self._reset_attrs}
        if self._task.needs_touching:
            extra["touching"] = touching_main_object(self._contact_v, self._touch_geoms, self.num_worlds, self.device)
        return self.success_from(state, self._target, extra)

    def _output(self, reward: torch.Tensor | None, done_flags: tuple[torch.Tensor, torch.Tensor]) -> TensorDict:
        terminated, truncated = done_flags
        out = {
            keys.STATE: self._state.clone(),
            keys.ROBOT_STATE: self._robot_state(),
            keys.SUCCESS: self._success.clone(),
            "done": terminated | truncated,
            "terminated": terminated,
            "truncated": truncated,
        }
        if reward is not None:
            out["reward"] = reward
        if self.write_render_state:
            out[keys.RENDER_STATE] = TensorDict({k: self._v[k].clone() for k in RENDER_KEYS},
                                                batch_size=self.batch_size, device=self.device)
        return TensorDict(out, batch_size=self.batch_size, device=self.device)

    def _robot_state(self) -> torch.Tensor:
        """(N, 4): hand body xpos + clip(finger gap / 0.1, 0, 1), unclipped to the observation box."""
        xpos = self._v["xpos"]
        gap = (xpos[:, self._rclaw_id] - xpos[:, self._lclaw_id]).norm(dim=-1, keepdim=True)
        return torch.cat([xpos[:, self._hand_id], (gap / 0.1).clamp(0.0, 1.0)], -1)

    # ------------------------------------------------------------------ resets
    def _reset_worlds(self, idx: list[int]) -> None:
        """MetaWorld's reset for the worlds ``idx`` (host), then one upload of their states."""
        if not idx:
            return
        if self._pool is None:
            rec = metaworld_reset_records(self._mw, [self._rngs[i] for i in idx], self.spec_row.reset_attrs)
        else:
            rec = self._gather(idx)
        ids = torch.as_tensor(idx, dtype=torch.long, device=self.device)
        up = {k: torch.from_numpy(v).to(self.device) for k, v in rec.items()}
        for k in _RESET_FIELDS + ("body_pos", "site_pos"):
            dst = self._v[k]
            dst[ids] = up[k].reshape(dst[ids].shape)
        self._target[ids] = up["target"]
        for name in self.spec_row.reset_attrs:
            vals = up[f"attr/{name}"]
            if name not in self._reset_attrs:
                self._reset_attrs[name] = torch.zeros(self.num_worlds, vals.shape[1], device=self.device)
            self._reset_attrs[name][ids] = vals
        self._state[ids] = up["obs"]
        self._prev[ids] = up["obs"][:, :18]
        self._success[ids] = False
        self._steps[ids] = 0
        # mujoco-warp's equality constraints (the mocap weld) read cvel/cdof_dot before a step
        # recomputes them: zero them as in a fresh env, so an episode depends on its seed and actions only.
        self._v["cvel"][ids] = 0.0
        self._v["cdof_dot"][ids] = 0.0
        self._run(lambda stream: self._kinematics())
        if self._pool is not None:
            self._submit(idx)  # prefetch these worlds' next resets while the device steps

    # -- reset workers: each world's next reset is the next draw of its own RNG, so it can be
    # computed ahead, in worker processes, while the device steps the current episode.
    def _submit(self, idx: list[int]) -> None:
        k = max(1, min(self._reset_workers, len(idx)))
        bounds = [round(j * len(idx) / k) for j in range(k + 1)]
        for j in range(k):
            chunk = idx[bounds[j] : bounds[j + 1]]
            fut = self._pool.submit(_worker_reset, chunk, [self._rngs[i].bit_generator.state for i in chunk])
            for i in chunk:
                self._future_of[i] = fut

    def _gather(self, idx: list[int]) -> dict[str, np.ndarray]:
        missing = [i for i in idx if i not in self._ready and i not in self._future_of]
        if missing:
            self._submit(missing)
        for fut in {id(self._future_of[i]): self._future_of[i] for i in idx if i in self._future_of}.values():
            ids, rec, states = fut.result()
            for j, i in enumerate(ids):
                if self._future_of.get(i) is fut:
                    del self._future_of[i]
                    self._ready[i] = ({k: v[j] for k, v in rec.items()}, states[j])
        rows = [self._ready.pop(i) for i in idx]
        for i, (_, state) in zip(idx, rows):
            self._rngs[i].bit_generator.state = state
        return {k: np.stack([r[k] for r, _ in rows]) for k in rows[0][0]}

    def _check_overflow(self) -> None:
        """Warn when the contact or constraint budget was used up (host sync: at resets only)."""
        nefc, njmax = int(self._v["nefc"].max()), self.spec_row.njmax
        nacon = int(self._d.nacon.numpy()[0])
        if nefc >= njmax or nacon >= self._d.naconmax:
            warnings.warn(
                f"MetaWorldWarpEnv({self.task!r}): constraint rows {nefc}/{njmax} per world, contacts "
                f"{nacon}/{self._d.naconmax} in all; raise the task table's njmax/nconmax (the excess is dropped)",
                RuntimeWarning,
                stacklevel=3,
            )

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDict:
        mask = None if tensordict is None else tensordict.get("_reset", None)
        if mask is None:
            idx = list(range(self.num_worlds))
        else:
            mask = mask.reshape(self.num_worlds, -1).any(-1)
            idx = mask.nonzero().flatten().tolist()
        if self._steps.max().item() > 0:
            self._check_overflow()
        self._reset_worlds(idx)
        false = torch.zeros(self.num_worlds, 1, dtype=torch.bool, device=self.device)
        return self._output(None, (false, false.clone()))

    # ------------------------------------------------------------------ step
    def _step(self, tensordict: TensorDictBase) -> TensorDict:
        action = tensordict.get("action").detach()
        action = check_action(action, (self.num_worlds, _ACTION_DIM), env=f"MetaWorldWarpEnv({self.task!r})",
                              steps=self._steps, label=lambda w: f"seed {self._seeds[w]}" if self._seeds else None,
                              finite=self.check_actions)
        self._action_t.copy_(action.to(torch.float32))
        self._step_physics()
        cur = self._current_obs()
        obs = torch.cat([cur, self._prev, self._target], -1)
        self._prev = cur
        self._state = torch.maximum(torch.minimum(obs, self._obs_high), self._obs_low)
        self._success = self._success_now(self._state)[:, None]
        self._steps += 1
        truncated = (self._steps >= self.max_steps)[:, None]
        terminated = self._success.clone() if self.terminate_on_success else torch.zeros_like(truncated)
        reward = torch.zeros(self.num_worlds, 1, device=self.device)
        return self._output(reward, (terminated, truncated))

    def _set_seed(self, seed: int | None) -> None:
        """World ``i`` gets ``seed + i`` (MetaWorld's ``env.seed``: gymnasium's ``np_random``)."""
        seed = _seed_or_entropy(seed, 31)
        self.set_world_seeds([seed + i for i in range(self.num_worlds)])

    def set_world_seeds(self, seeds: Sequence[int]) -> None:
        """World ``i``'s next resets draw what ``MetaWorldEnv(task, seed=seeds[i])`` draws, whatever it
        drew before (``seeds``: ``num_worlds`` integers >= 0, else ``ValueError``). Resets the reset
        workers prefetched from the old RNG states are dropped (cancelled where not started)."""
        from gymnasium.utils import seeding

        seeds = [int(s) for s in seeds]
        if len(seeds) != self.num_worlds:
            raise ValueError(f"set_world_seeds needs one seed per world ({self.num_worlds}), got {len(seeds)}")
        negative = [s for s in seeds if s < 0]
        if negative:
            raise ValueError(f"seeds must be >= 0, got {negative}")
        self._drop_prefetched()
        self._seeds = seeds
        self._rngs = [seeding.np_random(s)[0] for s in seeds]

    def _drop_prefetched(self) -> None:
        """Forget (and cancel, where not started) every prefetched reset: they drew from old RNG states."""
        for fut in set(self.__dict__.get("_future_of", {}).values()):
            fut.cancel()  # the pool itself is shared by every env of the task (shutdown_reset_workers)
        self._ready, self._future_of = {}, {}

    def close(self, *, raise_if_closed: bool = True) -> None:
        self.is_closed = True
        self._drop_prefetched()
        self._pool = None
        _close_quietly(self.__dict__.get("_mw"))

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(task={self.task!r}, num_worlds={self.num_worlds}, "
            f"max_steps={self.max_steps}, device={self.device}, graph={self._graph is not None})"
        )
