"""Tests of clar_rl.envs (MetaWorld on MuJoCo C physics, CPU). Small step counts: < 60 s on 2 cores."""

from __future__ import annotations

import functools
import warnings
from pathlib import Path

import mujoco
import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl._utils import seed_generator
from torchrl.collectors import Collector
from torchrl.envs import ParallelEnv, SerialEnv
from torchrl.envs.utils import check_env_specs

from clar_rl.core import keys
from clar_rl.envs import _compat as compat
from clar_rl.envs import (
    ALL_TASKS,
    EVAL_TASKS,
    EVAL_TASKS_BY_DIFFICULTY,
    PRETRAIN_TASKS,
    TASK_DESCRIPTIONS,
    MetaWorldEnv,
    make_metaworld_env,
    normalize_task,
    task_model,
)
from clar_rl.envs.experts import ScriptedExpert

RENDER_FIELDS = {
    keys.GEOM_XPOS: ("geom_xpos", "ngeom", (3,)),
    keys.GEOM_XMAT: ("geom_xmat", "ngeom", (3, 3)),
    keys.CAM_XPOS: ("cam_xpos", "ncam", (3,)),
    keys.CAM_XMAT: ("cam_xmat", "ncam", (3, 3)),
    keys.LIGHT_XPOS: ("light_xpos", "nlight", (3,)),
    keys.LIGHT_XDIR: ("light_xdir", "nlight", (3,)),
}


@pytest.fixture(scope="module")
def reach_env():
    env = make_metaworld_env("reach", seed=0, max_steps=200)
    yield env
    env.close()


def _expert_rollout(env: MetaWorldEnv, steps: int, seed: int) -> TensorDict:
    env.set_seed(seed)
    return env.rollout(steps, ScriptedExpert(env.task), break_when_any_done=False)


# ----------------------------------------------------------------------------- tasks


def test_task_lists_match_metaworld():
    from metaworld.env_dict import ENV_CLS_MAP
    from metaworld.policies import ENV_POLICY_MAP

    assert len(ALL_TASKS) == 50 == len(set(ALL_TASKS))
    assert {f"{t}-v3" for t in ALL_TASKS} == set(ENV_CLS_MAP) == set(ENV_POLICY_MAP)
    assert len(EVAL_TASKS) == 15 == len(set(EVAL_TASKS))
    assert EVAL_TASKS[:5] == ("reach", "lever-pull", "handle-pull", "peg-unplug-side", "dial-turn")
    assert set(EVAL_TASKS_BY_DIFFICULTY["hard"]) == {
        "assembly", "hand-insert", "shelf-place", "pick-place-wall", "disassemble"
    }
    assert len(PRETRAIN_TASKS) == 35
    assert set(PRETRAIN_TASKS) | set(EVAL_TASKS) == set(ALL_TASKS)
    assert not set(PRETRAIN_TASKS) & set(EVAL_TASKS)


def test_task_descriptions():
    assert set(TASK_DESCRIPTIONS) == set(ALL_TASKS)
    all_texts = []
    for task, texts in TASK_DESCRIPTIONS.items():
        assert isinstance(texts, list) and len(texts) == 3, task
        assert all(isinstance(t, str) and 2 <= len(t.split()) <= 16 for t in texts), task
        assert len(set(texts)) == 3, task
        all_texts += texts
    assert len(set(all_texts)) == len(all_texts)  # no instruction shared by two tasks


def test_task_instructions_six_for_the_language_experiments_and_all_exported():
    from clar_rl.envs import EXTRA_INSTRUCTIONS, task_instructions

    assert set(EXTRA_INSTRUCTIONS) == set(EVAL_TASKS) | {"button-press"}
    seen: dict[str, str] = {}
    for task in ALL_TASKS:
        texts = task_instructions(task + "-v3")
        assert texts[:3] == TASK_DESCRIPTIONS[task]  # the pre-training descriptions come first, unchanged
        assert len(texts) == (6 if task in EXTRA_INSTRUCTIONS else 3) and len(set(texts)) == len(texts), task
        for t in texts:
            assert 2 <= len(t.split()) <= 16 and seen.setdefault(t, task) == task, (t, task, seen.get(t))
    shipped = torch.load(Path(__file__).resolve().parents[1] / "assets/minilm_task_descriptions.pt", weights_only=True)
    assert set(seen) <= set(shipped["texts"])  # the precomputed text teacher knows every instruction
    assert shipped["features"].shape == (len(shipped["texts"]), 384)


def test_normalize_task():
    assert normalize_task("reach") == "reach"
    assert normalize_task("reach-v3") == "reach"
    assert normalize_task(" Bin-Picking-v3 ") == "bin-picking"


@pytest.mark.parametrize(
    "factory",
    [normalize_task, task_model, ScriptedExpert, make_metaworld_env],
    ids=["normalize_task", "task_model", "ScriptedExpert", "make_metaworld_env"],
)
def test_unknown_task_raises_with_valid_names(factory):
    with pytest.raises(ValueError) as err:
        factory("reech-v3")
    msg = str(err.value)
    assert "reech-v3" in msg
    assert "Did you mean 'reach'" in msg
    for name in ("assembly", "bin-picking", "window-open", "shelf-place"):
        assert name in msg


# ----------------------------------------------------------------------------- compat


def test_weld_patch_applied_and_idempotent(reach_env):
    from metaworld.sawyer_xyz_env import SawyerMocapBase

    assert compat.is_patched()
    method = SawyerMocapBase.reset_mocap_welds
    compat.apply_metaworld_patch()
    assert SawyerMocapBase.reset_mocap_welds is method
    m = reach_env.mj_model
    welds = [i for i in range(m.neq) if m.eq_type[i] == mujoco.mjtEq.mjEQ_WELD]
    assert welds
    expected = np.zeros(mujoco.mjNEQDATA)
    expected[:11] = compat.METAWORLD_WELD_DATA
    for i in welds:
        np.testing.assert_array_equal(m.eq_data[i], expected)
    # the fix is needed: MetaWorld's own method fails on this MuJoCo's row length
    if mujoco.mjNEQDATA != 11:
        fresh = mujoco.MjModel.from_xml_path(reach_env.metaworld_env.model_name)

        class _Holder:
            model = fresh

        with pytest.raises(ValueError):
            compat.original_reset_mocap_welds()(_Holder())


def test_weld_flag_keeps_relpose_under_set_const(reach_env):
    # eq_data[11] == 0: mj_setConst must not recompute MetaWorld's zero-offset relpose from qpos0
    m = task_model("reach")
    d = mujoco.MjData(m)
    before = m.eq_data.copy()
    mujoco.mj_setConst(m, d)
    np.testing.assert_array_equal(m.eq_data, before)
    # and the hand follows the mocap body with (about) zero offset after a reset
    md = reach_env.mj_data
    reach_env.reset()
    mocap_pos = md.mocap_pos[0]
    assert np.linalg.norm(md.body("hand").xpos - mocap_pos) < 0.02


# ----------------------------------------------------------------------------- specs / TorchRL


def test_check_env_specs_single(reach_env):
    check_env_specs(reach_env)


def test_check_env_specs_serial():
    env = SerialEnv(2, functools.partial(make_metaworld_env, "reach", max_steps=10))
    try:
        check_env_specs(env)
    finally:
        env.close()


def test_specs_shapes(reach_env):
    m = reach_env.mj_model
    obs = reach_env.observation_spec
    assert obs[keys.STATE].shape == (39,) and obs[keys.STATE].dtype == torch.float32
    assert obs[keys.ROBOT_STATE].shape == (4,)
    assert obs[keys.SUCCESS].dtype == torch.bool and obs[keys.SUCCESS].shape == (1,)
    for key, (_, count, tail) in RENDER_FIELDS.items():
        spec = obs[keys.RENDER_STATE, key]
        assert spec.shape == (getattr(m, count), *tail) and spec.dtype == torch.float32
    act = reach_env.action_spec
    assert act.shape == (4,) and act.dtype == torch.float32
    assert torch.all(act.space.low == -1) and torch.all(act.space.high == 1)
    assert reach_env.reward_spec.shape == (1,) and reach_env.reward_spec.dtype == torch.float32
    assert reach_env.camera_names == tuple(m.camera(i).name for i in range(m.ncam))
    assert {"corner", "corner2"} <= set(reach_env.camera_names)
    assert reach_env.task == "reach"


def test_cameras_argument():
    env = make_metaworld_env("reach-v3", cameras=["corner", "corner2"])
    assert env.cameras == ("corner", "corner2") and env.task == "reach"
    with pytest.raises(ValueError, match="corner2"):
        make_metaworld_env("reach", cameras=["nope"])


def test_task_model_cached_and_matches(reach_env):
    m = task_model("reach")
    assert task_model("reach-v3") is m
    em = reach_env.mj_model
    assert (m.ngeom, m.ncam, m.nlight, m.nbody) == (em.ngeom, em.ncam, em.nlight, em.nbody)
    np.testing.assert_array_equal(m.geom_size, em.geom_size)
    np.testing.assert_array_equal(m.eq_data, em.eq_data)


# ----------------------------------------------------------------------------- seeding


def test_seeding_deterministic_and_global_rng_independent():
    a = make_metaworld_env("reach", seed=7)
    b = make_metaworld_env("reach", seed=123)
    rng_state = np.random.get_state()

    np.random.seed(1)
    ra = _expert_rollout(a, 20, seed=7)
    np.random.seed(2)
    rb = _expert_rollout(b, 20, seed=7)
    assert ra.shape == rb.shape == (20,)
    for key in [keys.STATE, keys.ROBOT_STATE, (keys.RENDER_STATE, keys.GEOM_XPOS)]:
        assert torch.equal(ra[key], rb[key]), key
        assert torch.equal(ra["next", key], rb["next", key]), key
    assert torch.equal(ra["action"], rb["action"])
    assert torch.equal(ra["next", "reward"], rb["next", "reward"])
    # the hand actually moved (a rollout that does nothing would pass the equalities above)
    assert (ra["next", keys.ROBOT_STATE][-1, :3] - ra[keys.ROBOT_STATE][0, :3]).norm() > 0.02

    # a different seed gives different initial object / goal positions
    b.set_seed(8)
    s8 = b.reset()[keys.STATE]
    s7 = ra[keys.STATE][0]
    assert not torch.allclose(s8[4:7], s7[4:7]) and not torch.allclose(s8[-3:], s7[-3:])

    # the global numpy RNG is neither read nor advanced by construction, seeding, reset, step
    np.random.set_state(rng_state)
    c = make_metaworld_env("reach", seed=3)
    c.rollout(3)
    after = np.random.get_state()
    assert after[0] == rng_state[0] and np.array_equal(after[1], rng_state[1])
    assert after[2] == rng_state[2]
    for env in (a, b, c):
        env.close()


def test_seed_independent_of_history():
    env = make_metaworld_env("reach", seed=5)
    first = env.reset()[keys.STATE]
    second = env.reset()[keys.STATE]
    assert not torch.equal(first[-3:], second[-3:])  # every reset draws a new goal
    env.rollout(7)
    env.set_seed(5)
    again = env.reset()[keys.STATE]
    assert torch.equal(again, first)
    assert torch.equal(env.reset()[keys.STATE], second)
    assert env.current_seed == 5
    env.close()


def test_parallel_env_rollout_and_worker_seeds():
    penv = ParallelEnv(2, functools.partial(make_metaworld_env, "reach", max_steps=20))
    try:
        next_seed = penv.set_seed(11)
        rollout = penv.rollout(5, ScriptedExpert("reach"))
    finally:
        penv.close()
    assert rollout.shape == (2, 5)
    assert rollout[keys.STATE].shape == (2, 5, 39)
    assert rollout["next", keys.SUCCESS].shape == (2, 5, 1)
    ngeom = task_model("reach").ngeom
    assert rollout["next", keys.RENDER_STATE, keys.GEOM_XMAT].shape == (2, 5, ngeom, 3, 3)
    # TorchRL seeds worker i with the i-th element of the seed_generator chain from 11
    seeds = [11, seed_generator(11)]
    assert next_seed == seed_generator(seeds[1])
    init = rollout[keys.STATE][:, 0]
    assert not torch.equal(init[0], init[1])  # the two workers got different seeds
    for i, s in enumerate(seeds):
        single = make_metaworld_env("reach", seed=s)
        assert torch.equal(single.reset()[keys.STATE], init[i])
        single.close()


def test_collector_with_expert():
    env = make_metaworld_env("reach", seed=0, max_steps=60)
    collector = Collector(
        env,
        ScriptedExpert("reach"),
        frames_per_batch=60,
        total_frames=60,
        auto_register_policy_transforms=False,
    )
    try:
        batches = list(collector)
    finally:
        collector.shutdown()
    assert len(batches) == 1
    batch = batches[0]
    assert batch.shape == (60,)
    success = batch["next", keys.SUCCESS]
    assert success.dtype == torch.bool and success.shape == (60, 1)
    assert success.any()  # reach is solved in ~45 steps
    assert batch["next", "truncated"][-1].item()
    assert batch["action"].abs().max() <= 1.0


# ----------------------------------------------------------------------------- episodes / expert


def test_expert_solves_reach(reach_env):
    rollout = _expert_rollout(reach_env, 200, seed=0)
    success = rollout["next", keys.SUCCESS].squeeze(-1)
    assert success.any()
    assert not rollout[keys.SUCCESS][0].item()  # not successful at reset
    first = int(success.float().argmax())
    assert 10 < first < 200


def test_truncation_at_max_steps():
    env = make_metaworld_env("reach", seed=0, max_steps=5)
    rollout = env.rollout(50, break_when_any_done=True)
    assert rollout.shape == (5,)
    truncated = rollout["next", "truncated"].squeeze(-1)
    assert truncated.tolist() == [False] * 4 + [True]
    assert rollout["next", "done"].squeeze(-1).tolist() == [False] * 4 + [True]
    assert not rollout["next", "terminated"].any()
    td = rollout[-1]["next"].clone()
    td["action"] = torch.zeros(4)
    with pytest.raises(RuntimeError, match="max_steps"):
        env.step(td)
    env.close()
    for bad in (0, 501):
        with pytest.raises(ValueError, match="max_steps"):
            make_metaworld_env("reach", max_steps=bad)


def test_terminate_on_success():
    env = make_metaworld_env("reach", seed=0, max_steps=200, terminate_on_success=True)
    rollout = env.rollout(200, ScriptedExpert("reach"), break_when_any_done=True)
    assert len(rollout) < 200
    assert rollout["next", "terminated"][-1].item() and rollout["next", keys.SUCCESS][-1].item()
    assert not rollout["next", "truncated"].any()
    assert not rollout["next", keys.SUCCESS][:-1].any()
    env.close()


def test_action_is_clipped(reach_env):
    reach_env.set_seed(0)
    td = reach_env.reset()
    start = reach_env.mj_data.mocap_pos[0].copy()
    td["action"] = torch.tensor([50.0, 0.0, 0.0, -7.0])
    reach_env.step(td)
    moved = reach_env.mj_data.mocap_pos[0] - start
    # one step of a clipped action moves the mocap by action_scale (1 cm) at most
    np.testing.assert_allclose(moved[0], reach_env.metaworld_env.action_scale, rtol=1e-6)
    # the gripper effort is clipped too (MetaWorld passes it to ctrl unclipped)
    np.testing.assert_array_equal(reach_env.mj_data.ctrl, [-1.0, 1.0])


def test_expert_batch_shapes():
    expert = ScriptedExpert("reach-v3")
    env = make_metaworld_env("reach", seed=0)
    states = torch.stack([env.reset()[keys.STATE] for _ in range(6)]).reshape(2, 3, 39)
    out = expert(TensorDict({keys.STATE: states}, batch_size=(2, 3)))
    action = out["action"]
    assert action.shape == (2, 3, 4) and action.dtype == torch.float32
    assert action.device == states.device
    assert action.abs().max() <= 1.0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        raw = expert.policy.get_action(states[1, 2].double().numpy())
    np.testing.assert_allclose(action[1, 2].numpy(), np.clip(raw, -1, 1), rtol=1e-6)
    assert np.abs(raw).max() > 1.0  # the raw expert exceeds [-1, 1] at this distance
    env.close()


def test_expert_leaves_float64_states_untouched():
    """door-open's MetaWorld policy edits its observation in place; float64 states (which numpy
    and torch hand over without a copy) must come back unchanged, and the actions stay the same."""
    env = make_metaworld_env("door-open", seed=0)
    state = env.reset()[keys.STATE].double()
    env.close()
    expert = ScriptedExpert("door-open")
    before = state.clone()
    first = expert(TensorDict({keys.STATE: state}, batch_size=()))["action"]
    assert torch.equal(state, before)
    array = before.numpy().copy()
    again = expert.act(array)
    np.testing.assert_array_equal(array, before.numpy())
    np.testing.assert_array_equal(again, first.numpy())


# ----------------------------------------------------------------------------- render state


def _assert_render_state_matches(td: TensorDict, model: mujoco.MjModel, data: mujoco.MjData):
    for key, (field, count, tail) in RENDER_FIELDS.items():
        expected = np.asarray(getattr(data, field), dtype=np.float32).reshape(
            getattr(model, count), *tail
        )
        np.testing.assert_array_equal(td[keys.RENDER_STATE, key].numpy(), expected, err_msg=key)


def test_render_state_equals_mj_data(reach_env):
    reach_env.set_seed(1)
    td = reach_env.reset()
    m, d = reach_env.mj_model, reach_env.mj_data
    _assert_render_state_matches(td, m, d)
    td["action"] = torch.tensor([0.5, -0.5, 0.5, 1.0])
    out = reach_env.step(td)["next"]
    _assert_render_state_matches(out, m, d)
    assert not torch.equal(
        out[keys.RENDER_STATE, keys.GEOM_XPOS], td[keys.RENDER_STATE, keys.GEOM_XPOS]
    )


def test_render_state_object_moves_with_seed(reach_env):
    gid = reach_env.mj_model.geom("objGeom").id
    reach_env.set_seed(0)
    p0 = reach_env.reset()[keys.RENDER_STATE, keys.GEOM_XPOS][gid]
    reach_env.set_seed(1)
    p1 = reach_env.reset()[keys.RENDER_STATE, keys.GEOM_XPOS][gid]
    assert (p0 - p1).norm() > 1e-3
    # the puck geom sits where the state vector says the object is
    state = reach_env.reset()[keys.STATE]
    np.testing.assert_allclose(
        reach_env.mj_data.geom_xpos[gid][:2], state[4:6].numpy(), atol=1e-4
    )


def test_render_state_reflects_reset_model_edits():
    """shelf-place moves the shelf by editing model.body_pos at reset (not qpos)."""
    env = make_metaworld_env("shelf-place", seed=0)
    m = env.mj_model
    shelf = m.body("shelf").id
    geoms = [g for g in range(m.ngeom) if m.body_rootid[m.geom_bodyid[g]] == shelf]
    assert geoms
    td0 = env.reset()
    env.set_seed(1)
    td1 = env.reset()
    xpos0 = td0[keys.RENDER_STATE, keys.GEOM_XPOS][geoms]
    xpos1 = td1[keys.RENDER_STATE, keys.GEOM_XPOS][geoms]
    assert (xpos0 - xpos1).norm(dim=-1).min() > 1e-3
    # fresh kinematics of the (edited) model at the same qpos reproduce the render state
    fresh = mujoco.MjData(m)
    fresh.qpos[:] = env.mj_data.qpos
    fresh.mocap_pos[:] = env.mj_data.mocap_pos
    fresh.mocap_quat[:] = env.mj_data.mocap_quat
    mujoco.mj_forward(m, fresh)
    np.testing.assert_allclose(
        td1[keys.RENDER_STATE, keys.GEOM_XPOS].numpy(), fresh.geom_xpos, atol=1e-6
    )
    np.testing.assert_allclose(
        td1[keys.RENDER_STATE, keys.CAM_XPOS].numpy(), fresh.cam_xpos, atol=1e-6
    )
    env.close()


def test_robot_state_is_hand_and_gripper(reach_env):
    reach_env.set_seed(2)
    td = reach_env.reset()
    for _ in range(8):  # close the gripper while moving
        td["action"] = torch.tensor([0.3, 0.2, -0.2, 1.0])
        td = reach_env.step(td)["next"]
    d = reach_env.mj_data
    robot = td[keys.ROBOT_STATE].numpy()
    np.testing.assert_array_equal(robot[:3], d.body("hand").xpos.astype(np.float32))
    gap = np.linalg.norm(d.body("rightclaw").xpos - d.body("leftclaw").xpos) / 0.1
    np.testing.assert_allclose(robot[3], np.clip(gap, 0, 1), rtol=1e-6)
    assert robot[3] < 0.95  # the gripper closed: a constant 1.0 would not pass
    np.testing.assert_allclose(robot, td[keys.STATE][:4].numpy(), atol=1e-6)


def test_frame_skip_argument():
    env = make_metaworld_env("reach", seed=0, frame_skip=2)
    assert env.metaworld_env.frame_skip == 2
    assert make_metaworld_env("reach").metaworld_env.frame_skip == 5
