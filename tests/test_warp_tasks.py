"""The batched env's task table (clar_rl.envs.warp._tasks) and its interpreter's checks.

Fast: no MetaWorld env and no Warp; the table's behaviour against MetaWorld is
tests/test_metaworld_warp.py's.
"""

from __future__ import annotations

import dataclasses

import mujoco
import pytest
import torch

import clar_rl.envs.warp._tasks as wt
from clar_rl.envs import ALL_TASKS
from clar_rl.envs.warp import CompiledTask, compile_task, object_poses, success_test


def test_every_row_is_built_from_the_table_types():
    """A guard against a stray tuple: every source and test of every row is one of the table's
    frozen dataclasses, in its own field, one quaternion per position; and every type is used
    (a type no task uses is dead code)."""
    assert set(wt.WARP_TASKS) == set(ALL_TASKS)
    used = set()
    for task, row in wt.WARP_TASKS.items():
        assert isinstance(row, wt.WarpTaskSpec), task
        assert len(row.positions) == len(row.quats) >= 1, task
        for item, types in [(p, wt.POSITION_SOURCES) for p in row.positions] + \
                           [(q, wt.QUAT_SOURCES) for q in row.quats] + [(row.success, wt.SUCCESS_TESTS)]:
            assert type(item) in types, (task, item)
            assert dataclasses.is_dataclass(item) and type(item).__dataclass_params__.frozen, (task, item)
            used.add(type(item))
    assert used == set(wt.POSITION_SOURCES + wt.QUAT_SOURCES + wt.SUCCESS_TESTS)


@pytest.mark.parametrize("bad, match", [
    (dict(positions=(("body", "obj"),)), r"row 'reach': positions\[0\] = \('body', 'obj'\) is not one of BodyRef"),
    (dict(quats=(wt.BodyRef("obj"),)), r"row 'reach': quats\[0\] = BodyRef.* is not one of BodyQuat"),
    (dict(success=("tcp_dist", 0.05)), r"row 'reach': success = \('tcp_dist', 0.05\) is not one of ObjDist"),
    (dict(quats=(wt.ZeroQuat(), wt.ZeroQuat())), r"row 'reach': 1 positions but 2 quats"),
    (dict(success=wt.Obj2Grasped(0.1, lift=0.01, init_attr="stick_init_pos")),
     r"row 'reach': success reads 'stick_init_pos', which is not in reset_attrs \(\)"),
])
def test_a_bad_row_is_refused_naming_the_task(bad, match):
    table = dict(wt.WARP_TASKS)
    table["reach"] = dataclasses.replace(table["reach"], **bad)
    with pytest.raises(ValueError, match=match):
        wt.check_task_table(table)
    wt.check_task_table(wt.WARP_TASKS)  # the shipped table passes


@pytest.mark.parametrize("make, match", [
    (lambda: wt.ObjAxisDist("w", 0.05), r"ObjAxisDist.axis must be one of \('x', 'y', 'z'\), got 'w'"),
    (lambda: wt.BodyRef("drawer_link", offset=(0.0, -0.16)), r"BodyRef.offset must be a tuple of 3 numbers"),
    (lambda: wt.SiteRef(""), r"SiteRef.name must be a non-empty MuJoCo name"),
    (lambda: wt.ObjDist("0.07"), r"ObjDist.threshold must be a number, got '0.07'"),
    (lambda: wt.ObjDist(0.07, strict=1), r"ObjDist.strict must be True or False, got 1"),
    (lambda: wt.ConstQuat((1.0, 0.0, 0.0)), r"ConstQuat.wxyz must be a tuple of 4 numbers"),
    (lambda: wt.DialRef("dial", joint=None), r"DialRef.joint must be a non-empty MuJoCo name"),
])
def test_bad_field_values_are_refused_at_construction(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_rows_are_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError):
        wt.WARP_TASKS["reach"].success.threshold = 1.0


_XML = """<mujoco><worldbody>
  <body name="b" pos="1 2 3"><joint name="j" type="hinge"/><geom name="g" size="0.1"/><site name="s" pos="0 0 1"/></body>
</worldbody></mujoco>"""


def test_compile_task_resolves_names_and_object_poses_reads_them():
    m = mujoco.MjModel.from_xml_string(_XML)
    row = wt.WarpTaskSpec(
        (wt.BodyRef("b", offset=(0.5, 0.0, 0.0)), wt.DialRef("b", joint="j"), wt.SiteRef("s")),
        (wt.ConstQuat((1.0, 0.0, 0.0, 0.0)), wt.BodyQuat("b"), wt.ZeroQuat()),
        wt.JointAbove("j", value=0.1),
    )
    task = compile_task(m, row, "cpu")
    b, s = m.body("b").id, m.site("s").id
    assert task.qpos_adr == 0 and task.site is None and not task.needs_touching
    n, q = 2, torch.tensor([0.0, torch.pi / 2])
    xpos = torch.zeros(n, m.nbody, 3)
    xpos[:, b] = torch.tensor([1.0, 2.0, 3.0])
    xquat = torch.zeros(n, m.nbody, 4)
    xquat[:, b] = torch.tensor([0.0, 1.0, 0.0, 0.0])
    site_xpos = torch.zeros(n, m.nsite, 3)
    site_xpos[:, s] = torch.tensor([7.0, 8.0, 9.0])
    v = {"xpos": xpos, "xquat": xquat, "site_xpos": site_xpos, "qpos": q[:, None]}
    p0, r0, p1, r1, p2, r2 = object_poses(task, v, n, "cpu")
    torch.testing.assert_close(p0, torch.tensor([[1.5, 2.0, 3.0]] * 2))
    torch.testing.assert_close(p1, torch.tensor([[1.0, 1.95, 3.0], [1.05, 2.0, 3.0]]))  # + 0.05 (sin q, -cos q, 0)
    torch.testing.assert_close(p2, torch.tensor([[7.0, 8.0, 9.0]] * 2))
    torch.testing.assert_close(r0, torch.tensor([[1.0, 0.0, 0.0, 0.0]] * 2))
    torch.testing.assert_close(r1, torch.tensor([[0.0, 1.0, 0.0, 0.0]] * 2))
    assert torch.equal(r2, torch.zeros(2, 4))
    extra = {"qpos": torch.tensor([[0.1], [0.2]])}
    assert success_test(task, torch.zeros(2, 39), torch.zeros(2, 3), extra).tolist() == [False, True]  # q > 0.1


@pytest.mark.parametrize("test, expected", [
    (wt.ObjDist(0.5), [True, True, False]),
    (wt.ObjDist(0.5, strict=True), [True, False, False]),  # exactly at the threshold: only <= holds
    (wt.ObjAxisDist("x", 0.5), [True, True, False]),
    (wt.ObjAxisDist("y", 0.5), [True, True, True]),  # the objects are off along x only
    (wt.ObjDistXY(0.25), [True, False, False]),
    (wt.ObjOffsetDist((-0.25, 0.0, 0.0), 0.25), [True, True, False]),  # obj - 0.25 m along x
    (wt.ObjAboveTarget(), [False, False, False]),  # obj.z == target.z is not above
])
def test_success_tests_on_hand_made_states(test, expected):
    """obj = obs[4:7] at 0.25, 0.5 and 1.0 m along x from the target (exact in float32)."""
    state = torch.zeros(3, 39)
    state[:, 4] = torch.tensor([0.25, 0.5, 1.0])
    target = torch.zeros(3, 3)
    task = CompiledTask([], [], test, None, None, False)
    assert success_test(task, state, target, {}).tolist() == expected
    if isinstance(test, wt.ObjAboveTarget):
        state[1, 6] = 1e-3
        assert success_test(task, state, target, {}).tolist() == [False, True, False]
