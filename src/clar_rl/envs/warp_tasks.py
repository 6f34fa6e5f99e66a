"""Per-task tables of the batched MetaWorld env: observation sources, success tests, buffer sizes.

MetaWorld defines, per task class, ``_get_pos_objects`` / ``_get_quat_objects`` (what fills the 14
object slots of the 39-D observation) and ``evaluate_state`` (``info["success"]``). For the paper's
15 evaluation tasks (:data:`clar_rl.envs.EVAL_TASKS`) they reduce to a few patterns, written here
as one small table (:data:`WARP_TASKS`) instead of 15 classes; :mod:`clar_rl.envs.metaworld_warp`
evaluates the table in torch over a batch of worlds.

Object position sources (``WarpTaskSpec.positions``), each 3 numbers, world metres:

    ("body", name)          data.body(name).xpos (MetaWorld's ``get_body_com``)
    ("site", name)          data.site(name).xpos
    ("geom", name)          data.geom(name).xpos
    ("dial", body, joint)   body xpos + 0.05 * (sin q, -cos q, 0), q the joint's angle (dial-turn)
    ("site_offset", name, (dx, dy, dz))  data.site(name).xpos + (dx, dy, dz) (stick-push's thermos)

Object quaternion sources (``WarpTaskSpec.quats``), each 4 numbers:

    ("body", name)          data.body(name).xquat, MuJoCo order (w, x, y, z)
    ("geom_mat", name)      scipy ``Rotation.from_matrix(geom xmat).as_quat()``, order (x, y, z, w)
    ("body_mat", name)      scipy ``Rotation.from_matrix(body xmat).as_quat()``, order (x, y, z, w)
    ("zeros",)              four zeros

Success tests (``WarpTaskSpec.success``), with ``obj = obs[4:7]`` and ``target`` MetaWorld's
``_target_pos`` of the episode:

    ("obj_dist", thr, strict)    |obj - target| <= thr  (``<`` when strict)
    ("obj_dist_xy", thr)         |obj.xy - target.xy| <= thr  (sweep-into: target z := obj z)
    ("obj_dist_z", thr)          |obj.z - target.z| <= thr   (handle-pull)
    ("tcp_dist", thr)            |tcp_center - target| <= thr (reach; tcp = mean of the finger sites)
    ("joint_neg_near", joint, value, thr)  |-q - value| <= thr   (lever-pull: lever straight up)
    ("joint_above", joint, value)          q > value              (hammer: nail driven in)
    ("assembly", site)           target - site: |xy| < 0.02 and z > 0 (nut over the peg)
    ("obj_z_above_target",)      obj.z > target.z            (disassemble)
    ("obj2_dist_inserted", site, thr)  |obj2 - target| <= thr, site.x >= obj2.x, |site.y - obj2.y| <= 0.04
                                 and |site.z - obj2.z| <= 0.06, obj2 = obs[11:14] (stick-pull: the
                                 stick's end in the thermos handle, the handle near the goal)
    ("obj2_dist_grasped", thr, lift, attr)  |obj2 - target| <= thr and MetaWorld's grasp: both pads
                                 push on the main object (``touching_main_object``), obs[3] > 0 and
                                 obj.z - lift > attr[2] (stick-push: attr ``stick_init_pos``)

Success tests that read MetaWorld's ``touching_main_object`` (``obj2_dist_grasped``) get it as
``extra["touching"]`` (N,) bool: the summed ``efc_force`` of each gripper pad's contacts with the
task's main object geom (``objGeom``) is > 0 for both pads. MetaWorld evaluates it after its
``mj_forward`` at the step's final state, so for these tasks the env runs mujoco-warp's
``forward`` after the substeps (instead of kinematics only); ``forward`` leaves ``qacc_warmstart``
alone (as C MuJoCo's does), so the dynamics are unchanged.

Reset-time attributes (``WarpTaskSpec.reset_attrs``): names of MetaWorld env attributes that a
success test reads besides the observation and ``_target_pos`` (e.g. ``"obj_init_pos"``). They
are read after every reset of a world (MetaWorld's own value for that episode), kept per world
and passed to the success test as ``extra["reset_attrs"][name]`` (N, k) float32.

Buffer sizes (``nconmax``, ``njmax``): per-world contact and constraint-row budgets for
``mujoco_warp.make_data``, about 2x the most seen by C MuJoCo over expert episodes of the task
(mujoco-warp's defaults overflowed on assembly).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from clar_rl.envs.tasks import EVAL_TASKS, normalize_task

__all__ = ["WARP_TASKS", "WarpTaskSpec", "warp_task_spec"]


@dataclass(frozen=True)
class WarpTaskSpec:
    """How one MetaWorld task fills its observation and decides success (see module docstring)."""

    positions: tuple[tuple, ...]
    quats: tuple[tuple, ...]
    success: tuple
    nconmax: int = 48
    njmax: int = 256
    reset_attrs: tuple[str, ...] = ()


_OBJ = (("body", "obj"),)
_GEOM_OBJ = (("geom", "objGeom"),)
_GEOM_QUAT = (("geom_mat", "objGeom"),)

#: The 15 evaluation tasks.
WARP_TASKS: dict[str, WarpTaskSpec] = {
    "reach": WarpTaskSpec(_OBJ, _GEOM_QUAT, ("tcp_dist", 0.05)),
    "lever-pull": WarpTaskSpec(
        (("site", "leverStart"),), _GEOM_QUAT, ("joint_neg_near", "LeverAxis", math.pi / 2, math.pi / 24)
    ),
    "handle-pull": WarpTaskSpec((("site", "handleRight"),), (("zeros",),), ("obj_dist_z", 0.05)),
    "peg-unplug-side": WarpTaskSpec((("site", "pegEnd"),), (("body", "plug1"),), ("obj_dist", 0.07, False)),
    "dial-turn": WarpTaskSpec((("dial", "dial", "knob_Joint_1"),), (("body", "dial"),), ("obj_dist", 0.07, False)),
    "hammer": WarpTaskSpec(
        (("body", "hammer"), ("body", "nail_link")),
        (("body", "hammer"), ("body", "nail_link")),
        ("joint_above", "NailSlideJoint", 0.09),
    ),
    "sweep-into": WarpTaskSpec(_OBJ, _GEOM_QUAT, ("obj_dist_xy", 0.05)),
    "bin-picking": WarpTaskSpec(_OBJ, (("body", "obj"),), ("obj_dist", 0.05, False)),
    "push-wall": WarpTaskSpec(_GEOM_OBJ, _GEOM_QUAT, ("obj_dist", 0.07, False)),
    "box-close": WarpTaskSpec((("body", "top_link"),), (("body", "top_link"),), ("obj_dist", 0.08, True)),
    "assembly": WarpTaskSpec(
        (("site", "RoundNut-8"),), (("body", "RoundNut"),), ("assembly", "RoundNut")
    ),
    "hand-insert": WarpTaskSpec(_OBJ, (("body", "obj"),), ("obj_dist", 0.05, False)),
    "shelf-place": WarpTaskSpec(_OBJ, _GEOM_QUAT, ("obj_dist", 0.07, False)),
    "pick-place-wall": WarpTaskSpec(_GEOM_OBJ, _GEOM_QUAT, ("obj_dist", 0.07, False)),
    "disassemble": WarpTaskSpec(
        (("site", "RoundNut-8"),), (("body", "RoundNut"),), ("obj_z_above_target",)
    ),
}
_STICK_QUATS = (("body_mat", "stick"), ("zeros",))
#: Further MetaWorld tasks.
WARP_TASKS.update({
    "push": WarpTaskSpec(_OBJ, _GEOM_QUAT, ("obj_dist", 0.05, False)),
    "push-back": WarpTaskSpec(_GEOM_OBJ, _GEOM_QUAT, ("obj_dist", 0.07, False)),
    "reach-wall": WarpTaskSpec(_OBJ, _GEOM_QUAT, ("tcp_dist", 0.05)),
    # success: the unscaled distance (compute_reward's 4th value), not its x-scaled reward distance
    "soccer": WarpTaskSpec((("body", "soccer_ball"),), (("body_mat", "soccer_ball"),), ("obj_dist", 0.07, False)),
    "stick-pull": WarpTaskSpec(
        (("body", "stick"), ("site", "insertion")), _STICK_QUATS, ("obj2_dist_inserted", "stick_end", 0.12)
    ),
    "stick-push": WarpTaskSpec(
        (("body", "stick"), ("site_offset", "insertion", (0.0, 0.09, 0.0))), _STICK_QUATS,
        ("obj2_dist_grasped", 0.12, 0.01, "stick_init_pos"), reset_attrs=("stick_init_pos",),
    ),
    "sweep": WarpTaskSpec(_OBJ, (("body", "obj"),), ("obj_dist", 0.05, False)),
})
# (nconmax, njmax): C MuJoCo's maxima over 2 expert episodes x 200 steps (contacts, constraint
# rows) were reach 4/24, lever-pull 8/42, handle-pull 4/26, peg-unplug-side 24/80, dial-turn 16/73,
# hammer 25/88, sweep-into 36/152, bin-picking 19/83, push-wall 10/47, box-close 30/124,
# assembly 16/70, hand-insert 38/159, shelf-place 23/100, pick-place-wall 8/39, disassemble 21/78,
# push 7/35, push-back 16/71, reach-wall 4/24, soccer 14/61, stick-pull 40/167, stick-push 26/110,
# sweep 16/71;
# budgets: max(32, 2 x contacts), max(128, 2 x rows + 32), rounded up.
_BUFFERS = {
    "reach": (32, 128), "lever-pull": (32, 128), "handle-pull": (32, 128), "peg-unplug-side": (48, 192),
    "dial-turn": (32, 192), "hammer": (64, 224), "sweep-into": (80, 352), "bin-picking": (48, 224),
    "push-wall": (32, 128), "box-close": (64, 288), "assembly": (32, 192), "hand-insert": (80, 352),
    "shelf-place": (48, 256), "pick-place-wall": (32, 128), "disassemble": (48, 192),
    "push": (32, 128), "push-back": (32, 176), "reach-wall": (32, 128), "soccer": (32, 160),
    "stick-pull": (80, 368), "stick-push": (64, 256), "sweep": (32, 176),
}
WARP_TASKS = {
    t: dataclasses.replace(s, nconmax=_BUFFERS[t][0], njmax=_BUFFERS[t][1]) for t, s in WARP_TASKS.items()
}
assert set(EVAL_TASKS) <= set(WARP_TASKS)


def warp_task_spec(task: str) -> WarpTaskSpec:
    """The table row of ``task``; a task outside the table raises ``ValueError`` naming the valid ones."""
    name = normalize_task(task)
    if name not in WARP_TASKS:
        raise ValueError(
            f"task {name!r} is not ported to the batched mujoco-warp env yet; supported tasks: "
            + ", ".join(WARP_TASKS)
        )
    return WARP_TASKS[name]
