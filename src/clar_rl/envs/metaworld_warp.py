"""MetaWorld v3 physics batched on mujoco-warp: N worlds of one task behind one TorchRL env.

:class:`MetaWorldWarpEnv` (``batch_size=[N]``) writes the same keys and specs as
:class:`~clar_rl.envs.MetaWorldEnv`, batched (``state (N, 39)``, ``robot_state (N, 4)``,
``success (N, 1)``, ``reward``, ``done/terminated/truncated (N, 1)``, ``render_state/* (N, ...)``),
as torch tensors on the env's device. Per step, everything stays on the device:

1. MetaWorld's action semantics, in one Warp kernel: ``mocap_pos += clip(a[:3], -1, 1) *
   action_scale``, clipped to the task's ``mocap_low/high``; ``ctrl = [a[3], -a[3]]`` (``a[3]``
   clipped to [-1, 1], as the CPU env clips the whole action);
2. ``frame_skip`` (5) ``mujoco_warp.step`` substeps, then kinematics + camera poses (MetaWorld's
   ``mj_forward`` after the step only refreshes positions for the observation; it does not change
   the dynamics);
3. the 39-D observation (hand, gripper opening, object poses padded to 14, previous frame, goal),
   clipped to MetaWorld's observation box like MetaWorld's ``step``, and MetaWorld's ``success``
   test of the task, in torch, from the device data (a per-task table:
   :mod:`clar_rl.envs.warp_tasks`).

On CUDA, 1-2 run as one captured CUDA graph (``graph=True``); if capture fails the env warns once
and launches the same kernels uncaptured.

Resets (every ``max_steps`` steps, or masked worlds through ``_reset``) run MetaWorld's own
``reset`` on one CPU MetaWorld instance, once per world being reset, with that world's own RNG, and
upload the result: ``qpos``, ``qvel``, ``mocap_pos/quat``, ``ctrl``, ``qacc_warmstart`` and the
reset-time model edits ``body_pos``/``site_pos`` (per-world model rows: ``put_model(batch_sizes=...)``).
The reset observation is MetaWorld's own (as in the CPU env). World ``i`` of an env seeded with
``s`` draws the same initial states as ``MetaWorldEnv(task, seed=s + i)``;
``set_world_seeds([s0, s1, ...])`` seeds every world on its own (world ``i`` then draws what
``MetaWorldEnv(task, seed=s_i)`` draws: per-episode seeds, as :class:`clar_rl.rollout.TaskPool`
uses them). With ``reset_workers``
(default on CUDA), worker processes compute every world's next reset while the device steps the
current episode (a world's next reset is the next draw of its own RNG), so a reset costs an upload.

Fast hand reset (``exact_reset=False``, the default): MetaWorld's ``reset`` simulates 2 x 50 env
steps to bring the hand home (27 ms per world measured here vs 2.7 ms fast: 4 minutes for 8192). The
result of that simulation from MuJoCo's reset state is computed once and replayed instead; the
random object/goal placement and every model edit still run MetaWorld's own code. It differs from
the exact reset only where the homing simulation moves objects: MetaWorld's ``reset`` runs
``reset_model`` twice, and the second homing runs with the fixtures where the first call's random
draw put them, so a free object resting against a fixture can settle differently (disassemble: the
nut's orientation, up to ~0.04 in quaternion components; box-close ~1e-3; the other 13 tasks
< 1e-4). The test
``test_fast_reset_matches_exact_reset`` bounds the difference. Where the homing fingers can touch a
fixture (door-lock, door-unlock: the lock), the replayed homing is simulated without contacts: it
then equals the exact homings that touch nothing (24 of 40 seeds); those that touch the lock end
with the hand up to ~3 cm away.

Not faithful to MetaWorld (documented limits):

* ``reward`` is 0 (MetaWorld's dense v2 rewards are not ported; ``success`` is);
* physics is mujoco-warp's float32 engine, not C MuJoCo's float64: trajectories from the same
  state and actions drift apart (bounded per task by the parity tests);
* MetaWorld's unstable-simulation fallback (``_did_see_sim_exception``) is not reproduced.

The ported tasks are those of :data:`clar_rl.envs.warp_tasks.WARP_TASKS`.
"""

from __future__ import annotations

import math
import os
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

from clar_rl import keys
from clar_rl.envs.actions import check_action
from clar_rl.envs.metaworld_env import METAWORLD_MAX_PATH_LENGTH, _build_metaworld_env
from clar_rl.envs.tasks import normalize_task
from clar_rl.envs.warp_tasks import WarpTaskSpec, warp_task_spec

__all__ = ["BOX_BOX_COLLIDERS", "MetaWorldWarpEnv", "default_warp_device", "matrix_to_quat_scipy", "shutdown_reset_workers"]

#: Colliders of box-box geom pairs (``MetaWorldWarpEnv(box_box=...)``).
BOX_BOX_COLLIDERS = ("primitive", "convex")
_STATE_DIM = 39
_ACTION_DIM = 4
_HAND_LOW = (-0.525, 0.348, -0.0525)  # SawyerXYZEnv._HAND_SPACE
_HAND_HIGH = (0.525, 1.025, 0.7)
_FLUSH_MARGIN = 1e-6  # metres: margin removed from spec_row.flush_geoms, above float32 distance noise


def _warp():
    import warp as wp

    wp.config.quiet = True
    return wp


def default_warp_device() -> str:
    """``"cuda:0"`` when Warp sees a GPU, else ``"cpu"``."""
    return "cuda:0" if _warp().is_cuda_available() else "cpu"


def matrix_to_quat_scipy(mat: torch.Tensor) -> torch.Tensor:
    """``scipy.spatial.transform.Rotation.from_matrix(mat).as_quat()`` in torch.

    Same algorithm and sign convention as scipy (largest of the 4 Shepperd candidates, no
    canonical sign), order (x, y, z, w). ``mat`` (*B, 3, 3) -> (*B, 4).
    """
    m = mat
    tr = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    decision = torch.stack([m[..., 0, 0], m[..., 1, 1], m[..., 2, 2], tr], -1)
    choice = decision.argmax(-1)
    cands = []
    for i in range(3):
        j, k = (i + 1) % 3, (i + 2) % 3
        q = [None] * 4
        q[i] = 1 - tr + 2 * m[..., i, i]
        q[j] = m[..., j, i] + m[..., i, j]
        q[k] = m[..., k, i] + m[..., i, k]
        q[3] = m[..., k, j] - m[..., j, k]
        cands.append(torch.stack(q, -1))
    cands.append(
        torch.stack([m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1], 1 + tr], -1)
    )
    cands = torch.stack(cands, -2)  # (*B, 4, 4)
    q = torch.gather(cands, -2, choice[..., None, None].expand(*choice.shape, 1, 4)).squeeze(-2)
    return q / q.norm(dim=-1, keepdim=True)


def _bool_spec(n: int) -> Categorical:
    return Categorical(n=2, shape=(n, 1), dtype=torch.bool)


_KERNELS: dict[str, Any] = {}


def _apply_action_kernel():
    """Warp kernel: MetaWorld's ``set_xyz_action`` + ``do_simulation`` ctrl for every world."""
    if "apply" in _KERNELS:
        return _KERNELS["apply"]
    wp = _warp()

    @wp.kernel
    def apply_action(
        action: wp.array2d(dtype=wp.float32),
        scale: wp.float32,
        low: wp.vec3,
        high: wp.vec3,
        mocap_pos: wp.array2d(dtype=wp.vec3),
        ctrl: wp.array2d(dtype=wp.float32),
    ):
        w = wp.tid()
        a0 = wp.clamp(action[w, 0], -1.0, 1.0)
        a1 = wp.clamp(action[w, 1], -1.0, 1.0)
        a2 = wp.clamp(action[w, 2], -1.0, 1.0)
        g = wp.clamp(action[w, 3], -1.0, 1.0)
        p = mocap_pos[w, 0]
        mocap_pos[w, 0] = wp.vec3(
            wp.clamp(p[0] + a0 * scale, low[0], high[0]),
            wp.clamp(p[1] + a1 * scale, low[1], high[1]),
            wp.clamp(p[2] + a2 * scale, low[2], high[2]),
        )
        ctrl[w, 0] = g
        ctrl[w, 1] = -g

    _KERNELS["apply"] = apply_action
    return apply_action


#: Success kinds that read MetaWorld's ``touching_main_object`` (``extra["touching"]``).
_TOUCHING_KINDS = ("obj2_dist_grasped",)

_HAND_FIELDS = ("qpos", "qvel", "act", "ctrl", "mocap_pos", "mocap_quat", "qacc_warmstart", "time")
# geom_xpos/xmat: mujoco-warp computes the poses of geoms welded to the world only in make_data, so
# fixtures moved by MetaWorld's body_pos edits get their poses from the CPU reset.
_RESET_FIELDS = ("qpos", "qvel", "mocap_pos", "mocap_quat", "ctrl", "qacc_warmstart", "geom_xpos", "geom_xmat")


def install_fast_hand_reset(mw: Any, contact_free: bool = False) -> None:
    """Replace ``mw._reset_hand`` (50 simulated env steps) by a replay of its result.

    The result is simulated once, from MuJoCo's reset state (``mj_resetData``), at the first call;
    with ``contact_free``, with contacts disabled (``WarpTaskSpec.contact_free_homing``).
    """
    original = mw._reset_hand
    cache: dict[str, Any] = {}

    def fast_reset_hand(steps: int = 50) -> None:
        if steps != 50:
            return original(steps)
        if not cache:
            mujoco.mj_resetData(mw.model, mw.data)
            flags = int(mw.model.opt.disableflags)
            if contact_free:
                mw.model.opt.disableflags = flags | int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
            try:
                original()
            finally:
                mw.model.opt.disableflags = flags
            cache.update({f: np.array(getattr(mw.data, f), copy=True) for f in _HAND_FIELDS})
            cache["init_tcp"] = np.array(mw.init_tcp, copy=True)
        for f in _HAND_FIELDS:
            if f == "time":
                mw.data.time = float(cache[f])
            else:
                getattr(mw.data, f)[...] = cache[f]
        mujoco.mj_forward(mw.model, mw.data)
        mw.init_tcp = cache["init_tcp"].copy()

    mw._reset_hand = fast_reset_hand


def metaworld_reset_records(mw: Any, rngs: list[np.random.Generator], attrs: Sequence[str] = ()) -> dict[str, np.ndarray]:
    """MetaWorld's ``reset`` once per generator (each world's own RNG, advanced in place).

    Returns stacked float32 arrays, one row per generator: the ``MjData`` fields of
    ``_RESET_FIELDS``, the model's ``body_pos``/``site_pos`` after the reset-time edits,
    MetaWorld's reset observation ``obs``, its ``target`` (``_target_pos``) and, for each name of
    ``attrs``, the env attribute after the reset as ``attr/<name>`` (flattened).
    """
    d = mw.data
    attr_keys = tuple(f"attr/{a}" for a in attrs)
    rows: dict[str, list[np.ndarray]] = {
        k: [] for k in _RESET_FIELDS + ("body_pos", "site_pos", "obs", "target") + attr_keys
    }
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for rng in rngs:
            mw.np_random = rng
            obs, _ = mw.reset()
            mujoco.mj_forward(mw.model, d)  # as the CPU env: x* fields reflect the final model edits
            for k in _RESET_FIELDS:
                rows[k].append(np.array(getattr(d, k), dtype=np.float32))
            rows["body_pos"].append(mw.model.body_pos.astype(np.float32))
            rows["site_pos"].append(mw.model.site_pos.astype(np.float32))
            rows["obs"].append(np.asarray(obs, dtype=np.float32))
            rows["target"].append(np.asarray(mw._target_pos, dtype=np.float32))
            for a, k in zip(attrs, attr_keys):
                rows[k].append(np.asarray(getattr(mw, a), dtype=np.float32).reshape(-1))
    return {k: np.stack(v) for k, v in rows.items()}


def _generator(state: dict) -> np.random.Generator:
    g = np.random.Generator(np.random.PCG64())
    g.bit_generator.state = state
    return g


_WORKER: dict[str, Any] = {}


def _worker_init(task: str, exact: bool) -> None:
    import clar_rl.envs  # noqa: F401  (applies the MetaWorld weld patch)

    mw = _build_metaworld_env(task)
    if not exact:
        install_fast_hand_reset(mw, warp_task_spec(task).contact_free_homing)
    _WORKER["mw"] = mw
    _WORKER["attrs"] = warp_task_spec(task).reset_attrs


_POOLS: dict[tuple, Any] = {}


def _reset_pool(task: str, exact: bool, workers: int):
    """A process pool of reset workers for ``task``, shared by every env of the same task.

    Sharing is safe: a worker's result depends only on the RNG states it is sent (its fast hand
    reset cache is deterministic). Spawned (not forked) processes: the parent may hold CUDA.
    """
    key = (task, bool(exact), int(workers))
    if key not in _POOLS:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        _POOLS[key] = ProcessPoolExecutor(
            workers, mp_context=mp.get_context("spawn"), initializer=_worker_init, initargs=(task, bool(exact))
        )
    return _POOLS[key]


def shutdown_reset_workers() -> None:
    """Stop every reset worker process started by :class:`MetaWorldWarpEnv` (they are reused)."""
    while _POOLS:
        _, pool = _POOLS.popitem()
        pool.shutdown(wait=True, cancel_futures=True)


def _worker_reset(ids: list[int], states: list[dict]):
    rngs = [_generator(s) for s in states]
    rec = metaworld_reset_records(_WORKER["mw"], rngs, _WORKER["attrs"])
    return ids, rec, [g.bit_generator.state for g in rngs]



class MetaWorldWarpEnv(EnvBase):
    """``num_worlds`` worlds of one MetaWorld v3 task stepped together on mujoco-warp.

    Args:
        task: one of the ported tasks (:data:`clar_rl.envs.warp_tasks.WARP_TASKS`), with or
            without ``-v3``.
        num_worlds: N, the batch size.
        device: ``"cuda"``, ``"cuda:N"``, ``"cpu"`` (Warp's CPU device) or ``None`` (GPU if Warp
            sees one). Outputs are torch tensors on it.
        seed: world ``i`` is seeded with ``seed + i`` (``None``: drawn from OS entropy).
        max_steps: ``truncated`` becomes True after this many steps (1..500).
        render_state: write ``render_state`` (world poses for the point-cloud transforms); off
            saves one device copy of every geom pose per step.
        nconmax, njmax: per-world contact / constraint budgets (default: the task table's).
        graph: capture the physics step as a CUDA graph (CUDA only; falls back with a warning).
        exact_reset: run MetaWorld's full reset, hand-homing simulation included (slow: ~27 ms per
            world); default replays the cached hand homing (see the module docstring).
        terminate_on_success: ``terminated`` (and ``done``) at the first successful step.
        box_box: collider of box-box geom pairs: ``"primitive"`` (default; C MuJoCo's box-box
            routine, which the CPU env uses: the same contact points) or ``"convex"``
            (mujoco-warp's default GJK/EPA multi-contact path; shelf-place's expert then never
            drops the block, 100 % success against C MuJoCo's 85 % measured on an H200).
        reset_workers: processes that compute MetaWorld resets (each with its own CPU MetaWorld
            instance), prefetching every world's next reset while the device steps. ``None``: 0
            on the CPU device, ``min(16, cores - 1)`` on CUDA. 0: resets run in this process.

    Raises:
        ValueError: task not ported (the message lists the supported ones), bad sizes.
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
        nconmax: int | None = None,
        njmax: int | None = None,
        graph: bool = True,
        exact_reset: bool = False,
        terminate_on_success: bool = False,
        reset_workers: int | None = None,
        box_box: str = "primitive",
    ) -> None:
        wp = _warp()
        import mujoco_warp as mjw

        task = normalize_task(task)
        self.spec_row: WarpTaskSpec = warp_task_spec(task)
        num_worlds = int(num_worlds)
        if num_worlds < 1:
            raise ValueError(f"num_worlds must be >= 1, got {num_worlds}")
        max_steps = int(max_steps)
        if not 1 <= max_steps <= METAWORLD_MAX_PATH_LENGTH:
            raise ValueError(f"max_steps must be in [1, {METAWORLD_MAX_PATH_LENGTH}], got {max_steps}")
        wp_device = wp.get_device(str(device) if device is not None else default_warp_device())
        torch_device = torch.device("cuda", wp_device.ordinal) if wp_device.is_cuda else torch.device("cpu")
        super().__init__(device=torch_device, batch_size=torch.Size([num_worlds]))
        self.task = task
        self.num_worlds = num_worlds
        self.max_steps = max_steps
        self.write_render_state = bool(render_state)
        self.exact_reset = bool(exact_reset)
        self.terminate_on_success = bool(terminate_on_success)
        self._wp_device = wp_device

        # One CPU MetaWorld instance does every reset (MetaWorld's own randomisation code).
        self._mw = _build_metaworld_env(task)
        mw = self._mw
        mjm = mw.model
        self.mj_model = mjm
        self.substeps = int(mw.frame_skip)
        self.camera_names = tuple(mjm.camera(i).name for i in range(mjm.ncam))
        if not self.exact_reset:
            install_fast_hand_reset(mw, self.spec_row.contact_free_homing)

        self.nconmax = int(nconmax or self.spec_row.nconmax)
        self.njmax = int(njmax or self.spec_row.njmax)
        if box_box not in BOX_BOX_COLLIDERS:
            raise ValueError(f"box_box must be one of {BOX_BOX_COLLIDERS}, got {box_box!r}")
        self.box_box = box_box
        with wp.ScopedDevice(wp_device):
            self._m = mjw.put_model(mjm, batch_sizes={"body_pos": num_worlds, "site_pos": num_worlds})
            if box_box == "primitive":
                # C MuJoCo collides box pairs with its dedicated box-box routine (up to 8 contacts);
                # mujoco-warp's default sends them through its convex GJK/EPA path, whose contact
                # manifold differs (2 instead of 4 points per gripper-pad/block pair in
                # shelf-place's grasp) and makes grasps hold where C MuJoCo's slip. mujoco-warp's
                # NATIVECCD disable bit does one thing only: it selects the primitive box-box path.
                self._m.opt.disableflags = int(self._m.opt.disableflags) | int(mjw.DisableBit.NATIVECCD)
            if self.spec_row.flush_geoms:
                # float32 puts geoms flush in C (distance 0.0) a hair inside: keep that contact off
                # (see clar_rl.envs.warp_tasks, "Flush geoms")
                margin = self._m.geom_margin.numpy()
                for name in self.spec_row.flush_geoms:
                    margin[:, mjm.geom(name).id] -= _FLUSH_MARGIN
                self._m.geom_margin = wp.array(margin, dtype=self._m.geom_margin.dtype)
            self._d = mjw.make_data(mjm, nworld=num_worlds, nconmax=self.nconmax, njmax=self.njmax)
            self._action_wp = wp.zeros((num_worlds, _ACTION_DIM), dtype=wp.float32)
        t = wp.to_torch
        d, m = self._d, self._m
        self._v = {
            name: t(getattr(d, name))
            for name in ("qpos", "qvel", "mocap_pos", "mocap_quat", "ctrl", "qacc_warmstart", "xpos", "xquat",
                         "site_xpos", "site_xmat", "geom_xpos", "geom_xmat", "cam_xpos", "cam_xmat", "light_xpos",
                         "light_xdir", "nefc", "xmat")
        }
        self._v["body_pos"] = t(m.body_pos)
        self._v["site_pos"] = t(m.site_pos)
        # velocity terms reset with each world (see _reset_worlds)
        self._v["cvel"] = t(d.cvel)
        self._v["cdof_dot"] = t(d.cdof_dot)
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
        self._make_specs()
        self._ready: dict[int, tuple[dict[str, np.ndarray], dict]] = {}
        self._future_of: dict[int, Any] = {}
        if reset_workers is None:
            reset_workers = min(16, (os.cpu_count() or 1) - 1) if wp_device.is_cuda else 0
        self._reset_workers = max(0, int(reset_workers))
        self._pool = _reset_pool(task, self.exact_reset, self._reset_workers) if self._reset_workers else None
        self._graph = None
        self._graph_tried = not (graph and wp_device.is_cuda)
        self._sync_mode: str | None = None
        self.graph_error: str | None = None
        self.set_seed(seed)

    # ------------------------------------------------------------------ setup
    def _build_tables(self) -> None:
        m, mw, dev = self.mj_model, self._mw, self.device
        body = lambda name: m.body(name).id  # noqa: E731
        self._hand_id = body("hand")
        self._rclaw_id = body("rightclaw")
        self._lclaw_id = body("leftclaw")
        self._tcp_sites = [m.site("rightEndEffector").id, m.site("leftEndEffector").id]
        self._pos_src = []
        for src in self.spec_row.positions:
            kind = src[0]
            if kind == "body":
                self._pos_src.append(("body", body(src[1])))
            elif kind == "site":
                self._pos_src.append(("site", m.site(src[1]).id))
            elif kind == "geom":
                self._pos_src.append(("geom", m.geom(src[1]).id))
            elif kind == "dial":
                self._pos_src.append(("dial", body(src[1]), int(m.jnt_qposadr[m.joint(src[2]).id])))
            elif kind in ("body_offset", "site_offset"):
                idx = body(src[1]) if kind == "body_offset" else m.site(src[1]).id
                self._pos_src.append((kind, idx, torch.tensor(src[2], dtype=torch.float32, device=dev)))
            else:
                raise ValueError(f"unknown position source {src}")
        self._quat_src = []
        for src in self.spec_row.quats:
            if src[0] == "body":
                self._quat_src.append(("body", body(src[1])))
            elif src[0] == "geom_mat":
                self._quat_src.append(("geom_mat", m.geom(src[1]).id))
            elif src[0] == "site_mat":
                self._quat_src.append(("site_mat", m.site(src[1]).id))
            elif src[0] == "body_mat":
                self._quat_src.append(("body_mat", body(src[1])))
            elif src[0] == "zeros":
                self._quat_src.append(("zeros",))
            elif src[0] == "const":
                self._quat_src.append(("const", torch.tensor(src[1], device=dev)))
            else:
                raise ValueError(f"unknown quaternion source {src}")
        s = self.spec_row.success
        self._succ_kind = s[0]
        if s[0] in ("joint_neg_near", "joint_above"):
            self._succ_qadr = int(m.jnt_qposadr[m.joint(s[1]).id])
        if s[0] in ("assembly", "site_dist_scaled", "obj2_dist_inserted"):
            self._succ_site = m.site(s[1]).id
        # MetaWorld's touching_main_object reads contact forces after its post-step mj_forward
        self._needs_touching = s[0] in _TOUCHING_KINDS
        if self._needs_touching:
            self._touch_geoms = (m.geom("leftpad_geom").id, m.geom("rightpad_geom").id, m.geom("objGeom").id)
            t, d = _warp().to_torch, self._d
            self._contact_v = {"geom": t(d.contact.geom), "efc_address": t(d.contact.efc_address),
                               "worldid": t(d.contact.worldid), "nacon": t(d.nacon), "efc_force": t(d.efc.force)}
        goal_low, goal_high = mw.goal_space.low, mw.goal_space.high
        inf = math.inf
        low = list(_HAND_LOW) + [-1.0] + [-inf] * 14 + list(_HAND_LOW) + [-1.0] + [-inf] * 14 + list(goal_low)
        high = list(_HAND_HIGH) + [1.0] + [inf] * 14 + list(_HAND_HIGH) + [1.0] + [inf] * 14 + list(goal_high)
        self._obs_low = torch.tensor(low, dtype=torch.float32, device=dev)
        self._obs_high = torch.tensor(high, dtype=torch.float32, device=dev)
        wp = _warp()
        self._mocap_low = wp.vec3(*[float(x) for x in mw.mocap_low])
        self._mocap_high = wp.vec3(*[float(x) for x in mw.mocap_high])
        self._action_scale = float(mw.action_scale)

    def _make_specs(self) -> None:
        m, n, f32 = self.mj_model, self.num_worlds, torch.float32
        render = Composite(
            {
                keys.GEOM_XPOS: Unbounded((n, m.ngeom, 3), dtype=f32),
                keys.GEOM_XMAT: Unbounded((n, m.ngeom, 3, 3), dtype=f32),
                keys.CAM_XPOS: Unbounded((n, m.ncam, 3), dtype=f32),
                keys.CAM_XMAT: Unbounded((n, m.ncam, 3, 3), dtype=f32),
                keys.LIGHT_XPOS: Unbounded((n, m.nlight, 3), dtype=f32),
                keys.LIGHT_XDIR: Unbounded((n, m.nlight, 3), dtype=f32),
                keys.SITE_XPOS: Unbounded((n, m.nsite, 3), dtype=f32),
                keys.SITE_XMAT: Unbounded((n, m.nsite, 3, 3), dtype=f32),
            },
            shape=(n,),
        )
        obs = {
            keys.STATE: Unbounded((n, _STATE_DIM), dtype=f32),
            keys.ROBOT_STATE: Unbounded((n, 4), dtype=f32),
            keys.SUCCESS: _bool_spec(n),
        }
        if self.write_render_state:
            obs[keys.RENDER_STATE] = render
        self.observation_spec = Composite(obs, shape=(n,))
        self.action_spec = Bounded(-1.0, 1.0, shape=(n, _ACTION_DIM), dtype=f32)
        self.reward_spec = Unbounded((n, 1), dtype=f32)
        self.done_spec = Composite(done=_bool_spec(n), terminated=_bool_spec(n), truncated=_bool_spec(n), shape=(n,))

    # ------------------------------------------------------------------ properties
    @property
    def warp_model(self):
        """The mujoco-warp ``Model`` (``body_pos``/``site_pos`` batched per world)."""
        return self._m

    @property
    def warp_data(self):
        """The mujoco-warp ``Data`` of all worlds."""
        return self._d

    @property
    def metaworld_env(self) -> Any:
        """The CPU MetaWorld instance that performs resets."""
        return self._mw

    @property
    def seeds(self) -> list[int]:
        """Per-world seeds given by the last :meth:`set_seed` or :meth:`set_world_seeds`."""
        return list(self._seeds)

    @property
    def step_count(self) -> torch.Tensor:
        """(N,) int64: steps since each world's last reset."""
        return self._steps

    @property
    def target_pos(self) -> torch.Tensor:
        """(N, 3): MetaWorld's ``_target_pos`` of each world's episode."""
        return self._target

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
            _apply_action_kernel(),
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

        if self._needs_touching:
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
        v = self._v
        xpos = v["xpos"]
        hand = xpos[:, self._hand_id]
        gap = (xpos[:, self._rclaw_id] - xpos[:, self._lclaw_id]).norm(dim=-1, keepdim=True)
        parts = [hand, (gap / 0.1).clamp(0.0, 1.0)]
        for pos, quat in zip(self._pos_src, self._quat_src):
            kind = pos[0]
            if kind == "body":
                p = xpos[:, pos[1]]
            elif kind == "site":
                p = v["site_xpos"][:, pos[1]]
            elif kind == "geom":
                p = v["geom_xpos"][:, pos[1]]
            elif kind == "body_offset":
                p = xpos[:, pos[1]] + pos[2]
            elif kind == "site_offset":
                p = v["site_xpos"][:, pos[1]] + pos[2]
            else:  # dial: centre + 0.05 * (sin q, -cos q, 0)
                q = v["qpos"][:, pos[2]]
                p = xpos[:, pos[1]] + 0.05 * torch.stack([torch.sin(q), -torch.cos(q), torch.zeros_like(q)], -1)
            if quat[0] == "body":
                r = v["xquat"][:, quat[1]]
            elif quat[0] == "geom_mat":
                r = matrix_to_quat_scipy(v["geom_xmat"][:, quat[1]])
            elif quat[0] == "site_mat":
                r = matrix_to_quat_scipy(v["site_xmat"][:, quat[1]])
            elif quat[0] == "const":
                r = quat[1].expand(self.num_worlds, 4)
            elif quat[0] == "body_mat":
                r = matrix_to_quat_scipy(v["xmat"][:, quat[1]])
            else:
                r = torch.zeros(self.num_worlds, 4, device=self.device)
            parts += [p, r]
        cur = torch.cat(parts, -1)
        pad = 18 - cur.shape[-1]
        if pad:
            cur = torch.cat([cur, cur.new_zeros(self.num_worlds, pad)], -1)
        return cur

    def success_from(self, state: torch.Tensor, target: torch.Tensor, extra: dict[str, torch.Tensor]) -> torch.Tensor:
        """MetaWorld's ``info["success"]`` of the task. ``state`` (N, 39) clipped observation,
        ``target`` (N, 3) ``_target_pos``, ``extra``: ``tcp`` (N, 3), ``qpos`` (N, nq),
        ``site_xpos`` (N, nsite, 3), ``reset_attrs`` ({name: (N, k)}, the task's
        ``spec_row.reset_attrs``), ``touching`` ((N,) bool, MetaWorld's ``touching_main_object``)
        as needed by the task. Returns (N,) bool."""
        s = self.spec_row.success
        obj = state[:, 4:7]
        kind = s[0]
        if kind == "obj_dist":
            dist = (obj - target).norm(dim=-1)
            return dist < s[1] if s[2] else dist <= s[1]
        if kind == "obj_dist_xy":
            return (obj[:, :2] - target[:, :2]).norm(dim=-1) <= s[1]
        if kind == "obj_dist_z":
            return (target[:, 2] - obj[:, 2]).abs() <= s[1]
        if kind == "obj_dist_x":
            return (target[:, 0] - obj[:, 0]).abs() <= s[1]
        if kind == "obj_offset_dist":
            return (obj + obj.new_tensor(s[1]) - target).norm(dim=-1) <= s[2]
        if kind == "obj_dist_y":
            return (target[:, 1] - obj[:, 1]).abs() <= s[1]
        if kind == "tcp_dist":
            return (extra["tcp"] - target).norm(dim=-1) <= s[1]
        if kind == "joint_neg_near":
            return (-extra["qpos"][:, self._succ_qadr] - s[2]).abs() <= s[3]
        if kind == "joint_above":
            return extra["qpos"][:, self._succ_qadr] > s[2]
        if kind == "assembly":
            err = target - extra["site_xpos"][:, self._succ_site]
            return (err[:, :2].norm(dim=-1) < 0.02) & (err[:, 2] > 0.0)
        if kind == "obj_z_above_target":
            return obj[:, 2] > target[:, 2]
        if kind == "obj_dist_scaled":
            goal = torch.cat([target[:, :2], torch.full_like(target[:, 2:], s[3])], -1)
            return ((obj - goal) * obj.new_tensor(s[1])).norm(dim=-1) <= s[2]
        if kind == "site_dist_scaled":
            site = extra["site_xpos"][:, self._succ_site]
            return ((site - target) * site.new_tensor(s[2])).norm(dim=-1) <= s[3]
        obj2 = state[:, 11:14]
        if kind == "obj2_dist_inserted":  # stick-pull: _stick_is_inserted(handle, stick end)
            end = extra["site_xpos"][:, self._succ_site]
            inserted = ((end[:, 0] >= obj2[:, 0]) & ((end[:, 1] - obj2[:, 1]).abs() <= 0.04)
                        & ((end[:, 2] - obj2[:, 2]).abs() <= 0.06))
            return ((obj2 - target).norm(dim=-1) <= s[2]) & inserted
        if kind == "obj2_dist_grasped":  # stick-push: grasp_success and container near the goal
            lifted = obj[:, 2] - s[2] > extra["reset_attrs"][s[3]][:, 2]
            grasped = extra["touching"] & (state[:, 3] > 0) & lifted
            return ((obj2 - target).norm(dim=-1) <= s[1]) & grasped
        raise ValueError(f"unknown success test {s}")

    def _success_now(self, state: torch.Tensor) -> torch.Tensor:
        v = self._v
        tcp = v["site_xpos"][:, self._tcp_sites].mean(dim=1)
        extra = {"tcp": tcp, "qpos": v["qpos"], "site_xpos": v["site_xpos"], "reset_attrs": self._reset_attrs}
        if self._needs_touching:
            extra["touching"] = self._touching()
        return self.success_from(state, self._target, extra)

    def _touching(self) -> torch.Tensor:
        """(N,) bool: MetaWorld's ``touching_main_object`` from the last step's contacts.

        Both gripper pads' summed ``efc_force`` at their contacts' first constraint row
        (``efc_address``) with the main object geom is > 0. Contacts not in the constraint set
        (``efc_address`` -1) count 0 (MetaWorld's numpy indexing would read the last row instead;
        MetaWorld's geoms have no gap, so every contact has rows).
        """
        c = self._contact_v
        geom, adr = c["geom"], c["efc_address"][:, 0].long()
        active = (torch.arange(geom.shape[0], device=self.device) < c["nacon"][0]) & (adr >= 0)
        world = torch.where(active, c["worldid"].long(), 0)  # rows past nacon hold stale values
        f = torch.where(active, c["efc_force"][world, torch.where(active, adr, 0)], 0.0)
        left, right, obj = self._touch_geoms
        with_obj = (geom[:, 0] == obj) | (geom[:, 1] == obj)
        sums = []
        for pad in (left, right):
            hit = with_obj & ((geom[:, 0] == pad) | (geom[:, 1] == pad))
            sums.append(torch.zeros(self.num_worlds, device=self.device, dtype=f.dtype)
                        .index_add_(0, world, torch.where(hit, f, 0.0)))
        return (sums[0] > 0) & (sums[1] > 0)

    def _render_state(self) -> TensorDict:
        v, n = self._v, self.num_worlds
        return TensorDict(
            {
                keys.GEOM_XPOS: v["geom_xpos"].clone(),
                keys.GEOM_XMAT: v["geom_xmat"].clone(),
                keys.CAM_XPOS: v["cam_xpos"].clone(),
                keys.CAM_XMAT: v["cam_xmat"].clone(),
                keys.LIGHT_XPOS: v["light_xpos"].clone(),
                keys.LIGHT_XDIR: v["light_xdir"].clone(),
                keys.SITE_XPOS: v["site_xpos"].clone(),
                keys.SITE_XMAT: v["site_xmat"].clone(),
            },
            batch_size=[n],
            device=self.device,
        )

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
            out[keys.RENDER_STATE] = self._render_state()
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
        # recomputes them: left from the world's previous episode, they made an episode depend on
        # the one before (1e-5 after one step). Zero, as in a fresh env: an episode is a function of
        # its seed and actions alone, whatever ran before it or beside it.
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
        nefc = int(self._v["nefc"].max())
        nacon = int(self._d.nacon.numpy()[0])
        if nefc >= self.njmax or nacon >= self._d.naconmax:
            warnings.warn(
                f"MetaWorldWarpEnv({self.task!r}): constraint rows {nefc}/{self.njmax} per world, contacts "
                f"{nacon}/{self._d.naconmax} in all; pass larger njmax/nconmax (the excess is dropped)",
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
        action = check_action(tensordict.get("action").detach(), (self.num_worlds, _ACTION_DIM),
                              env=f"MetaWorldWarpEnv({self.task!r})", steps=self._steps,
                              label=lambda w: f"seed {self._seeds[w]}" if self._seeds else None)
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
        if seed is None:
            seed = secrets.randbits(31)
        seed = int(seed)
        if seed < 0:
            raise ValueError(f"seed must be >= 0, got {seed}")
        self.set_world_seeds([seed + i for i in range(self.num_worlds)])

    def set_world_seeds(self, seeds: Sequence[int]) -> None:
        """Seed every world's RNG with its own seed: world ``i`` gets ``seeds[i]``.

        The next reset of world ``i`` (and every later one) draws what ``MetaWorldEnv(task,
        seed=seeds[i])`` draws (MetaWorld's ``env.seed``: gymnasium's ``np_random``), whatever the
        world drew before; ``set_seed(s)`` is ``set_world_seeds([s, s + 1, ...])``. Resets already
        prefetched by the reset workers came from the old RNG states: they are dropped (and
        cancelled where they have not started), so the next reset computes the new seeds' states.

        Args:
            seeds: ``num_worlds`` integers ``>= 0``.

        Raises:
            ValueError: not one seed per world, or a negative seed.
        """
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
        mw = self.__dict__.get("_mw")
        if mw is not None:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                mw.close()

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(task={self.task!r}, num_worlds={self.num_worlds}, "
            f"max_steps={self.max_steps}, device={self.device}, graph={self._graph is not None})"
        )
