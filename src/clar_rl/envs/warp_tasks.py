"""Per-task tables of the batched MetaWorld env: observation sources, success tests, buffer sizes.

MetaWorld defines, per task class, ``_get_pos_objects`` / ``_get_quat_objects`` (what fills the 14
object slots of the 39-D observation) and ``evaluate_state`` (``info["success"]``). For all 50
MetaWorld v3 tasks (:data:`clar_rl.envs.ALL_TASKS`) they reduce to a few patterns, written here as
one small table (:data:`WARP_TASKS`) instead of 50 classes; :mod:`clar_rl.envs.metaworld_warp`
evaluates the table in torch over a batch of worlds.

Object position sources (``WarpTaskSpec.positions``), each 3 numbers, world metres:

    ("body", name)          data.body(name).xpos (MetaWorld's ``get_body_com``)
    ("site", name)          data.site(name).xpos
    ("geom", name)          data.geom(name).xpos
    ("dial", body, joint)   body xpos + 0.05 * (sin q, -cos q, 0), q the joint's angle (dial-turn)
    ("body_offset", name, (dx, dy, dz))   body xpos + a constant offset (drawers; button-press*:
                            MetaWorld adds a fixed 0.193 m to the button body's position)
    ("site_offset", name, (dx, dy, dz))   site xpos + a constant offset (faucets, stick-push's thermos)

Object quaternion sources (``WarpTaskSpec.quats``), each 4 numbers:

    ("body", name)          data.body(name).xquat, MuJoCo order (w, x, y, z)
    ("geom_mat", name)      scipy ``Rotation.from_matrix(geom xmat).as_quat()``, order (x, y, z, w)
    ("site_mat", name)      the same from the site's xmat (peg-insert-side)
    ("body_mat", name)      scipy ``Rotation.from_matrix(body xmat).as_quat()``, order (x, y, z, w)
    ("zeros",)              four zeros
    ("const", (w, x, y, z)) a constant quaternion (coffee-button: MetaWorld returns (1, 0, 0, 0))

Success tests (``WarpTaskSpec.success``), with ``obj = obs[4:7]`` and ``target`` MetaWorld's
``_target_pos`` of the episode:

    ("obj_dist", thr, strict)    |obj - target| <= thr  (``<`` when strict)
    ("obj_dist_xy", thr)         |obj.xy - target.xy| <= thr  (sweep-into: target z := obj z)
    ("obj_dist_z", thr)          |obj.z - target.z| <= thr   (handle-pull, door-lock)
    ("obj_dist_x", thr)          |obj.x - target.x| <= thr   (door-open, door-unlock, windows)
    ("obj_offset_dist", (dx, dy, dz), thr)  |obj + offset - target| <= thr  (faucet-open)
    ("obj_dist_y", thr)          |obj.y - target.y| <= thr   (button-press: pushed in along y)
    ("tcp_dist", thr)            |tcp_center - target| <= thr (reach; tcp = mean of the finger sites)
    ("joint_neg_near", joint, value, thr)  |-q - value| <= thr   (lever-pull: lever straight up)
    ("joint_above", joint, value)          q > value              (hammer: nail driven in)
    ("assembly", site)           target - site: |xy| < 0.02 and z > 0 (nut over the peg)
    ("obj_z_above_target",)      obj.z > target.z            (disassemble)
    ("obj_dist_scaled", scale, thr, z)     |(obj - (target.x, target.y, z)) * scale| <= thr
                                 (basketball: the ball over the hoop, z weighted twice)
    ("site_dist_scaled", site, scale, thr) |(site - target) * scale| <= thr
                                 (peg-insert-side: the peg's head in the hole, y and z weighted twice)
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

Contact-free homing (``WarpTaskSpec.contact_free_homing``): the fast reset's cached hand homing
(:func:`clar_rl.envs.metaworld_warp.install_fast_hand_reset`) is simulated with contacts disabled,
for tasks whose fingers would touch a fixture at its construction-time placement during that one
simulation (door-lock, door-unlock: the lock), which biased every fast reset's hand by ~9 mm.
Flush geoms (``WarpTaskSpec.flush_geoms``): geoms that C MuJoCo keeps exactly flush with another
surface (contact distance 0.0: within no margin, so no constraint), e.g. the plate-slide pucks,
whose slide joints hold them on the table top. In float32 that distance comes out ~ -1e-8, a
penetration, and the contact's friction then drags the sliding puck (plate-slide's puck lagged C's
by 4 cm after 50 expert steps). The env lowers these geoms' margin by 1e-6 m in the mujoco-warp
model only, so such a contact stays inactive as in C; real contacts shift by 1e-6 m.

Buffer sizes (``nconmax``, ``njmax``): per-world contact and constraint-row budgets for
``mujoco_warp.make_data``, about 2x the most seen by C MuJoCo over expert episodes of the task
(mujoco-warp's defaults overflowed on assembly).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from clar_rl.envs.tasks import ALL_TASKS, normalize_task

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
    contact_free_homing: bool = False
    flush_geoms: tuple[str, ...] = ()


_OBJ = (("body", "obj"),)
_GEOM_OBJ = (("geom", "objGeom"),)
_GEOM_QUAT = (("geom_mat", "objGeom"),)

#: Every MetaWorld v3 task: the paper's 15 evaluation tasks, then the other 35 by family.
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
    # group "doors": doors, locks, drawers, faucets, windows (articulated fixtures, one object slot)
    "door-close": WarpTaskSpec((("geom", "handle"),), (("geom_mat", "handle"),), ("obj_dist", 0.08, False)),
    "door-open": WarpTaskSpec((("geom", "handle"),), (("geom_mat", "handle"),), ("obj_dist_x", 0.08)),
    "door-lock": WarpTaskSpec(
        (("site", "lockStartLock"),), (("body", "door_link"),), ("obj_dist_z", 0.02), contact_free_homing=True
    ),
    "door-unlock": WarpTaskSpec(
        (("site", "lockStartUnlock"),), (("body", "door_link"),), ("obj_dist_x", 0.02), contact_free_homing=True
    ),
    # drawer-close: MetaWorld's TARGET_RADIUS (0.05) + 0.015, written as MetaWorld sums it
    "drawer-close": WarpTaskSpec(
        (("body_offset", "drawer_link", (0.0, -0.16, 0.05)),), (("zeros",),), ("obj_dist", 0.05 + 0.015, False)
    ),
    "drawer-open": WarpTaskSpec(
        (("body_offset", "drawer_link", (0.0, -0.16, 0.0)),), (("body", "drawer_link"),), ("obj_dist", 0.03, False)
    ),
    "faucet-close": WarpTaskSpec(
        (("site_offset", "handleStartClose", (0.0, 0.0, -0.01)),), (("body", "faucetBase"),),
        ("obj_dist", 0.07, False),
    ),
    "faucet-open": WarpTaskSpec(
        (("site_offset", "handleStartOpen", (0.0, 0.0, -0.01)),), (("body", "faucetBase"),),
        ("obj_offset_dist", (-0.04, 0.0, 0.03), 0.07),
    ),
    # windows: MetaWorld tests the handle site's x (the observation's obj.x) against TARGET_RADIUS
    "window-close": WarpTaskSpec((("site", "handleCloseStart"),), (("zeros",),), ("obj_dist_x", 0.05)),
    "window-open": WarpTaskSpec((("site", "handleOpenStart"),), (("zeros",),), ("obj_dist_x", 0.05)),
}
_PUCK = (("geom", "puck"),)
_PUCK_QUAT = (("geom_mat", "puck"),)
# Further MetaWorld v3 tasks. basketball's ``_target_pos`` is a view of the goal site's xpos: the
# static hoop's frame (C MuJoCo ignores that site's edited ``site_pos``: the site shares its body's
# frame; mujoco-warp adds it, but nothing reads that site here), so the target of the reset record
# (read after ``mj_forward``) holds for the whole episode.
WARP_TASKS.update({
    "basketball": WarpTaskSpec(
        (("body", "bsktball"),), (("body", "bsktball"),), ("obj_dist_scaled", (1.0, 1.0, 2.0), 0.08, 0.3)
    ),
    "peg-insert-side": WarpTaskSpec(
        (("site", "pegGrasp"),), (("site_mat", "pegGrasp"),), ("site_dist_scaled", "pegHead", (1.0, 2.0, 2.0), 0.07)
    ),
    "pick-out-of-hole": WarpTaskSpec(_OBJ, (("body", "obj"),), ("obj_dist", 0.07, False)),
    "pick-place": WarpTaskSpec(_OBJ, _GEOM_QUAT, ("obj_dist", 0.07, False)),
    "plate-slide": WarpTaskSpec(_PUCK, _PUCK_QUAT, ("obj_dist", 0.07, False), flush_geoms=("puck",)),
    "plate-slide-back": WarpTaskSpec(_PUCK, _PUCK_QUAT, ("obj_dist", 0.07, False), flush_geoms=("puck",)),
    "plate-slide-back-side": WarpTaskSpec(_PUCK, _PUCK_QUAT, ("obj_dist", 0.07, False), flush_geoms=("puck",)),
    "plate-slide-side": WarpTaskSpec(_PUCK, _PUCK_QUAT, ("obj_dist", 0.07, False), flush_geoms=("puck",)),
})
# Buttons and handles. Every target here is fixed at reset (a site of the moved fixture, or the
# sampled goal) and is the observation's goal; none of their success tests reads a reset attribute.
_BUTTON = (("body", "button"),)
WARP_TASKS.update({
    "button-press": WarpTaskSpec(
        (("body_offset", "button", (0.0, -0.193, 0.0)),), _BUTTON, ("obj_dist_y", 0.02)
    ),
    "button-press-topdown": WarpTaskSpec(
        (("body_offset", "button", (0.0, 0.0, 0.193)),), _BUTTON, ("obj_dist_z", 0.024)
    ),
    "button-press-topdown-wall": WarpTaskSpec(
        (("body_offset", "button", (0.0, 0.0, 0.193)),), _BUTTON, ("obj_dist_z", 0.024)
    ),
    "button-press-wall": WarpTaskSpec(
        (("body_offset", "button", (0.0, -0.193, 0.0)),), _BUTTON, ("obj_dist_y", 0.03)
    ),
    "coffee-button": WarpTaskSpec(
        (("site", "buttonStart"),), (("const", (1.0, 0.0, 0.0, 0.0)),), ("obj_dist_y", 0.02)
    ),
    "coffee-pull": WarpTaskSpec(_OBJ, (("geom_mat", "mug"),), ("obj_dist", 0.07, False)),
    "coffee-push": WarpTaskSpec(_OBJ, (("geom_mat", "mug"),), ("obj_dist", 0.07, False)),
    # handle-press(-side): MetaWorld's success reads _get_pos_objects() (the site), which is obs[4:7]
    "handle-press": WarpTaskSpec((("site", "handleStart"),), (("zeros",),), ("obj_dist_z", 0.02)),
    "handle-press-side": WarpTaskSpec((("site", "handleStart"),), (("zeros",),), ("obj_dist_z", 0.02)),
    "handle-pull-side": WarpTaskSpec((("site", "handleCenter"),), (("zeros",),), ("obj_dist", 0.08, False)),
})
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
# door-close 10/41, door-lock 10/49, door-open 12/52, door-unlock 5/24, drawer-close 12/50,
# drawer-open 4/25, faucet-close 16/72, faucet-open 11/52, window-close 7/31, window-open 10/43,
# basketball 10/48, peg-insert-side 40/168, pick-out-of-hole 22/95, pick-place 8/39, plate-slide 12/41,
# plate-slide-back 12/42, plate-slide-back-side 21/79, plate-slide-side 26/92,
# button-press 50/169, button-press-topdown 58/219, button-press-topdown-wall 35/129,
# button-press-wall 33/116, coffee-button 22/84, coffee-pull 20/82, coffee-push 12/51,
# handle-press 12/58, handle-press-side 24/106, handle-pull-side 18/79,
# push 7/35, push-back 16/71, reach-wall 4/24, soccer 14/61, stick-pull 40/167, stick-push 26/110,
# sweep 16/71 (soccer: 33/131 over the 20 parity seeds 1000-1019, so its budget uses those);
# budgets: max(32, 2 x contacts), max(128, 2 x rows + 32), rounded up.
_BUFFERS = {
    "reach": (32, 128), "lever-pull": (32, 128), "handle-pull": (32, 128), "peg-unplug-side": (48, 192),
    "dial-turn": (32, 192), "hammer": (64, 224), "sweep-into": (80, 352), "bin-picking": (48, 224),
    "push-wall": (32, 128), "box-close": (64, 288), "assembly": (32, 192), "hand-insert": (80, 352),
    "shelf-place": (48, 256), "pick-place-wall": (32, 128), "disassemble": (48, 192),
    "door-close": (32, 128), "door-lock": (32, 144), "door-open": (32, 144), "door-unlock": (32, 128),
    "drawer-close": (32, 144), "drawer-open": (32, 128), "faucet-close": (32, 176), "faucet-open": (32, 144),
    "window-close": (32, 128), "window-open": (32, 128),
    "basketball": (32, 128), "peg-insert-side": (80, 368), "pick-out-of-hole": (48, 224),
    "pick-place": (32, 128), "plate-slide": (32, 128), "plate-slide-back": (32, 128),
    "plate-slide-back-side": (48, 192), "plate-slide-side": (64, 224),
    "button-press": (112, 384), "button-press-topdown": (128, 480), "button-press-topdown-wall": (80, 304),
    "button-press-wall": (80, 272), "coffee-button": (48, 208), "coffee-pull": (48, 208),
    "coffee-push": (32, 144), "handle-press": (32, 160), "handle-press-side": (48, 256),
    "handle-pull-side": (48, 192),
    "push": (32, 128), "push-back": (32, 176), "reach-wall": (32, 128), "soccer": (80, 304),
    "stick-pull": (80, 368), "stick-push": (64, 256), "sweep": (32, 176),
}
WARP_TASKS = {
    t: dataclasses.replace(s, nconmax=_BUFFERS[t][0], njmax=_BUFFERS[t][1]) for t, s in WARP_TASKS.items()
}
assert set(WARP_TASKS) == set(ALL_TASKS)


def warp_task_spec(task: str) -> WarpTaskSpec:
    """The table row of ``task``; a task outside the table raises ``ValueError`` naming the valid ones."""
    name = normalize_task(task)
    if name not in WARP_TASKS:
        raise ValueError(
            f"task {name!r} is not ported to the batched mujoco-warp env yet; supported tasks: "
            + ", ".join(WARP_TASKS)
        )
    return WARP_TASKS[name]
