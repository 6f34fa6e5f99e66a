"""MetaWorld's own resets for the batched warp env (:class:`~clar_rl.envs.warp.MetaWorldWarpEnv`):
:func:`install_fast_hand_reset`, :func:`metaworld_reset_records` (MetaWorld's ``reset`` once per
world RNG, stacked for upload) and the reset worker pool (spawned processes, one MetaWorld env each,
that compute the next resets while the device steps; shared by every env of a task and stopped by
:func:`shutdown_reset_workers`).

Fast hand reset (``exact_reset=False``, the default): MetaWorld's ``reset`` simulates 2 x 50 env
steps to bring the hand home, most of a reset's cost over thousands of worlds (figures in
bench/results/code_comment_figures.md). That simulation's result from MuJoCo's reset state is
computed once and replayed; the random object/goal placement and every model edit still run
MetaWorld's own code. It differs from the exact reset only where the homing moves objects: the
second of ``reset_model``'s two homings runs with the fixtures where the first call's random draw
put them, so a free object resting against a fixture can settle differently (disassemble: the nut's
orientation, up to ~0.04 in quaternion components; box-close ~1e-3; the other 13 tasks < 1e-4;
bounded by ``test_fast_reset_matches_exact_reset``). Where the homing fingers can touch a fixture
(door-lock, door-unlock: the lock), the replayed homing is simulated without contacts: it then
equals the exact homings that touch nothing (24 of 40 seeds); those that touch the lock end with the
hand up to ~3 cm away.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from typing import Any

import mujoco
import numpy as np

from clar_rl.envs._metaworld_env import _build_metaworld_env
from clar_rl.envs.warp._tasks import WARP_TASKS

__all__ = ["install_fast_hand_reset", "metaworld_reset_records", "shutdown_reset_workers"]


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
    mw = _build_metaworld_env(task)  # (applies the MetaWorld weld patch)
    if not exact:
        install_fast_hand_reset(mw, WARP_TASKS[task].contact_free_homing)
    _WORKER["mw"] = mw
    _WORKER["attrs"] = WARP_TASKS[task].reset_attrs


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
