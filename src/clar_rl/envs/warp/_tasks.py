"""Per-task tables of the batched MetaWorld env: observation sources, success tests, buffer sizes.

MetaWorld defines, per task class, ``_get_pos_objects`` / ``_get_quat_objects`` (what fills the 14
object slots of the 39-D observation) and ``evaluate_state`` (``info["success"]``). For all 50
MetaWorld v3 tasks they reduce to a few patterns, written here as one table (:data:`WARP_TASKS`) of
small frozen dataclasses instead of 50 classes; :mod:`clar_rl.envs.warp._task_kinds` evaluates it in
torch over a batch of worlds. Each row (:class:`WarpTaskSpec`) names, per object slot, a position
source (3 numbers, world metres: :data:`POSITION_SOURCES`) and a quaternion source (4 numbers:
:data:`QUAT_SOURCES`), and one success test (:data:`SUCCESS_TESTS`); each type's docstring says what
it computes, with ``obj = obs[4:7]``, ``obj2 = obs[11:14]`` and ``target`` MetaWorld's
``_target_pos`` of the episode.

Success tests that read MetaWorld's ``touching_main_object`` (``Obj2Grasped``) get it as
``extra["touching"]`` (N,) bool: each gripper pad's summed ``efc_force`` with the task's main object
geom (``objGeom``) is > 0. MetaWorld evaluates it after its ``mj_forward`` at the step's final state,
so for these tasks the env runs mujoco-warp's ``forward`` after the substeps (it leaves
``qacc_warmstart`` alone, as C MuJoCo's does: the dynamics are unchanged).

Reset-time attributes (``WarpTaskSpec.reset_attrs``): MetaWorld env attributes a success test reads
besides the observation and ``_target_pos`` (e.g. ``"obj_init_pos"``), read after every reset of a
world and passed as ``extra["reset_attrs"][name]`` (N, k) float32.

Contact-free homing (``WarpTaskSpec.contact_free_homing``): the fast reset's cached hand homing is
simulated with contacts disabled, for tasks whose fingers would touch a fixture at its
construction-time placement (door-lock, door-unlock: the lock), which biased every fast reset's hand
by ~9 mm. Flush geoms (``WarpTaskSpec.flush_geoms``): geoms C MuJoCo keeps exactly flush with another
surface (contact distance 0.0: no constraint), e.g. the plate-slide pucks on the table top. In
float32 that distance comes out ~ -1e-8, a penetration whose friction drags the sliding puck
(plate-slide's puck lagged C's by 4 cm after 50 expert steps); the env lowers these geoms' margin by
1e-6 m in the mujoco-warp model only, so such a contact stays inactive as in C.

Buffer sizes (``nconmax``, ``njmax``): per-world contact and constraint-row budgets for
``mujoco_warp.make_data``, about 2x the most C MuJoCo saw over expert episodes of the task
(mujoco-warp's defaults overflowed on assembly).

Box-box collider (``WarpTaskSpec.box_box``, one of :data:`BOX_BOX_COLLIDERS`): ``"primitive"``
(every row: C MuJoCo's box-box routine, which the CPU env uses: the same contact points) or
``"convex"`` (mujoco-warp's default GJK/EPA multi-contact path; shelf-place's expert then never
drops the block and succeeds more often than on C MuJoCo: bench/results/expert_parity_h200.md).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from numbers import Real
from typing import Union

from clar_rl.envs._tasks import ALL_TASKS

__all__ = [
    "BOX_BOX_COLLIDERS", "POSITION_SOURCES", "QUAT_SOURCES", "SUCCESS_TESTS", "WARP_TASKS", "BodyMatQuat", "BodyQuat", "BodyRef",
    "ConstQuat", "DialRef", "GeomMatQuat", "GeomRef", "JointAbove", "JointNegNear", "NutOverPeg", "Obj2Grasped",
    "Obj2Inserted", "ObjAboveTarget", "ObjAxisDist", "ObjDist", "ObjDistScaled", "ObjDistXY", "ObjOffsetDist",
    "SiteDistScaled", "SiteMatQuat", "SiteRef", "TcpDist", "WarpTaskSpec", "check_task_table",
]


def _name(value: object) -> str | None:
    return None if isinstance(value, str) and value else "must be a non-empty MuJoCo name (str)"


def _number(value: object) -> str | None:
    return None if isinstance(value, Real) and not isinstance(value, bool) else "must be a number"


def _vector(n: int):
    def check(value: object) -> str | None:
        ok = isinstance(value, tuple) and len(value) == n and all(_number(x) is None for x in value)
        return None if ok else f"must be a tuple of {n} numbers"
    return check


_AXES = ("x", "y", "z")
# Each field of the table's types is checked by its annotation (a string: postponed annotations).
_FIELD_CHECKS = {
    "str": _name,
    "float": _number,
    "bool": lambda v: None if isinstance(v, bool) else "must be True or False",
    "Axis": lambda v: None if v in _AXES else f"must be one of {_AXES}",
    "Vec3": _vector(3),
    "Vec3 | None": lambda v: None if v is None else _vector(3)(v),
    "Quat": _vector(4),
}
Axis = str  # "x", "y" or "z"
Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]


class _Checked:
    """Refuses a bad field value at construction, naming the type, the field and the value."""

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            problem = _FIELD_CHECKS[f.type](value)
            if problem:
                raise ValueError(f"{type(self).__name__}.{f.name} {problem}, got {value!r}")


@dataclass(frozen=True)
class _Named(_Checked):
    # the subclasses below only name what ``name`` refers to: same fields, distinct types (a
    # dataclass compares equal only to its own class)
    name: str


@dataclass(frozen=True)
class _Offset(_Checked):
    name: str
    offset: Vec3 | None = None


@dataclass(frozen=True)
class _Threshold(_Checked):
    threshold: float


# ---------------------------------------------------------------- object position sources (3 numbers)
class BodyRef(_Offset):
    """A body's world position ``xpos`` (+ ``offset``, metres, when given)."""


class SiteRef(_Offset):
    """A site's world position ``site_xpos`` (+ ``offset``, metres, when given)."""


class GeomRef(_Named):
    """A geom's world position ``geom_xpos``."""


@dataclass(frozen=True)
class DialRef(_Checked):
    """dial-turn's knob tip: body ``name``'s xpos + 0.05 * (sin q, -cos q, 0), q = ``joint``'s angle
    (MetaWorld's ``get_body_com`` is a body's xpos)."""

    name: str
    joint: str


# ---------------------------------------------------------------- object quaternion sources (4 numbers)
class BodyQuat(_Named):
    """A body's ``xquat``, MuJoCo order (w, x, y, z)."""


class GeomMatQuat(_Named):
    """scipy's ``Rotation.from_matrix(xmat).as_quat()`` of a geom, order (x, y, z, w)."""


class SiteMatQuat(_Named):
    """scipy's quaternion of a site's ``xmat``, order (x, y, z, w)."""


class BodyMatQuat(_Named):
    """scipy's quaternion of a body's ``xmat``, order (x, y, z, w)."""


@dataclass(frozen=True)
class ZeroQuat:
    """Four zeros (MetaWorld's quaternion of an object slot it leaves empty)."""


@dataclass(frozen=True)
class ConstQuat(_Checked):
    """A constant quaternion ``wxyz``, as MetaWorld returns it."""

    wxyz: Quat


# ---------------------------------------------------------------- success tests (module docstring)
@dataclass(frozen=True)
class ObjDist(_Checked):
    """|obj - target| <= threshold (``<`` when ``strict``)."""

    threshold: float
    strict: bool = False


class ObjDistXY(_Threshold):
    """|obj.xy - target.xy| <= threshold (sweep-into: target z := obj z)."""


@dataclass(frozen=True)
class ObjAxisDist(_Checked):
    """|obj[axis] - target[axis]| <= threshold, ``axis`` one of "x", "y", "z"."""

    axis: Axis
    threshold: float


@dataclass(frozen=True)
class ObjOffsetDist(_Checked):
    """|obj + offset - target| <= threshold."""

    offset: Vec3
    threshold: float


class TcpDist(_Threshold):
    """|tcp_center - target| <= threshold."""


@dataclass(frozen=True)
class JointNegNear(_Checked):
    """|-q - value| <= threshold, q the angle of ``joint``."""

    joint: str
    value: float
    threshold: float


@dataclass(frozen=True)
class JointAbove(_Checked):
    """q > value, q the position of ``joint``."""

    joint: str
    value: float


@dataclass(frozen=True)
class NutOverPeg(_Checked):
    """target - site: |xy| < 0.02 and z > 0 (MetaWorld's assembly)."""

    site: str


@dataclass(frozen=True)
class ObjAboveTarget:
    """obj.z > target.z."""


@dataclass(frozen=True)
class ObjDistScaled(_Checked):
    """|(obj - (target.x, target.y, z)) * scale| <= threshold."""

    scale: Vec3
    threshold: float
    z: float


@dataclass(frozen=True)
class SiteDistScaled(_Checked):
    """|(site - target) * scale| <= threshold."""

    site: str
    scale: Vec3
    threshold: float


@dataclass(frozen=True)
class Obj2Inserted(_Checked):
    """stick-pull: |obj2 - target| <= threshold and ``site`` (the stick's end) inside obj2's handle:
    site.x >= obj2.x, |site.y - obj2.y| <= 0.04 and |site.z - obj2.z| <= 0.06."""

    site: str
    threshold: float


@dataclass(frozen=True)
class Obj2Grasped(_Checked):
    """stick-push: |obj2 - target| <= threshold and MetaWorld's grasp: both pads push on the main
    object (``touching_main_object``), obs[3] > 0 and obj.z - lift > the reset attribute ``init_attr``'s z."""

    threshold: float
    lift: float
    init_attr: str


#: Colliders of box-box geom pairs (``WarpTaskSpec.box_box``, module docstring).
BOX_BOX_COLLIDERS = ("primitive", "convex")
#: The types each field of :class:`WarpTaskSpec` accepts (what :func:`check_task_table` enforces).
POSITION_SOURCES = (BodyRef, SiteRef, GeomRef, DialRef)
QUAT_SOURCES = (BodyQuat, GeomMatQuat, SiteMatQuat, BodyMatQuat, ZeroQuat, ConstQuat)
SUCCESS_TESTS = (ObjDist, ObjDistXY, ObjAxisDist, ObjOffsetDist, TcpDist, JointNegNear, JointAbove, NutOverPeg,
                 ObjAboveTarget, ObjDistScaled, SiteDistScaled, Obj2Inserted, Obj2Grasped)
PositionSource = Union[POSITION_SOURCES]
QuatSource = Union[QUAT_SOURCES]
SuccessTest = Union[SUCCESS_TESTS]


@dataclass(frozen=True)
class WarpTaskSpec:
    """How one MetaWorld task fills its observation and decides success (see module docstring).

    ``positions[i]`` and ``quats[i]`` fill object slot ``i`` of the observation."""

    positions: tuple[PositionSource, ...]
    quats: tuple[QuatSource, ...]
    success: SuccessTest
    nconmax: int = 48
    njmax: int = 256
    reset_attrs: tuple[str, ...] = ()
    contact_free_homing: bool = False
    flush_geoms: tuple[str, ...] = ()
    box_box: str = "primitive"

    def __post_init__(self) -> None:
        if self.box_box not in BOX_BOX_COLLIDERS:
            raise ValueError(f"box_box must be one of {BOX_BOX_COLLIDERS}, got {self.box_box!r}")


def _names(types: tuple[type, ...]) -> str:
    return ", ".join(t.__name__ for t in types)


def check_task_table(table: dict[str, WarpTaskSpec]) -> None:
    """Raise ``ValueError`` naming the task and the field where a row of ``table`` is not built
    from this module's types (a stray tuple, a success test in the wrong field, a slot without
    its quaternion); also checks every ``Obj2Grasped.init_attr`` is read at reset."""
    for task, row in table.items():
        where = f"task table row {task!r}"
        if not isinstance(row, WarpTaskSpec):
            raise ValueError(f"{where}: expected a WarpTaskSpec, got {row!r}")
        for field, items, types in (("positions", row.positions, POSITION_SOURCES), ("quats", row.quats, QUAT_SOURCES)):
            if not isinstance(items, tuple) or not items:
                raise ValueError(f"{where}: {field} must be a non-empty tuple, got {items!r}")
            for i, item in enumerate(items):
                if not isinstance(item, types):
                    raise ValueError(f"{where}: {field}[{i}] = {item!r} is not one of {_names(types)}")
        if len(row.positions) != len(row.quats):
            raise ValueError(f"{where}: {len(row.positions)} positions but {len(row.quats)} quats (one of each per object slot)")
        if not isinstance(row.success, SUCCESS_TESTS):
            raise ValueError(f"{where}: success = {row.success!r} is not one of {_names(SUCCESS_TESTS)}")
        if isinstance(row.success, Obj2Grasped) and row.success.init_attr not in row.reset_attrs:
            raise ValueError(f"{where}: success reads {row.success.init_attr!r}, which is not in reset_attrs {row.reset_attrs}")


_OBJ = (BodyRef("obj"),)
_OBJ_QUAT = (BodyQuat("obj"),)
_GEOM_OBJ = (GeomRef("objGeom"),)
_GEOM_QUAT = (GeomMatQuat("objGeom"),)
_PUCK = (GeomRef("puck"),)
_PUCK_QUAT = (GeomMatQuat("puck"),)
_BUTTON_QUAT = (BodyQuat("button"),)
_STICK_QUATS = (BodyMatQuat("stick"), ZeroQuat())

#: Every MetaWorld v3 task: the paper's 15 evaluation tasks, then the other 35 by family.
WARP_TASKS: dict[str, WarpTaskSpec] = {
    "reach": WarpTaskSpec(_OBJ, _GEOM_QUAT, TcpDist(0.05)),
    "lever-pull": WarpTaskSpec(
        (SiteRef("leverStart"),), _GEOM_QUAT, JointNegNear("LeverAxis", value=math.pi / 2, threshold=math.pi / 24)
    ),
    "handle-pull": WarpTaskSpec((SiteRef("handleRight"),), (ZeroQuat(),), ObjAxisDist("z", 0.05)),
    "peg-unplug-side": WarpTaskSpec((SiteRef("pegEnd"),), (BodyQuat("plug1"),), ObjDist(0.07)),
    "dial-turn": WarpTaskSpec((DialRef("dial", joint="knob_Joint_1"),), (BodyQuat("dial"),), ObjDist(0.07)),
    "hammer": WarpTaskSpec(
        (BodyRef("hammer"), BodyRef("nail_link")),
        (BodyQuat("hammer"), BodyQuat("nail_link")),
        JointAbove("NailSlideJoint", value=0.09),
    ),
    "sweep-into": WarpTaskSpec(_OBJ, _GEOM_QUAT, ObjDistXY(0.05)),
    "bin-picking": WarpTaskSpec(_OBJ, _OBJ_QUAT, ObjDist(0.05)),
    "push-wall": WarpTaskSpec(_GEOM_OBJ, _GEOM_QUAT, ObjDist(0.07)),
    "box-close": WarpTaskSpec((BodyRef("top_link"),), (BodyQuat("top_link"),), ObjDist(0.08, strict=True)),
    "assembly": WarpTaskSpec(
        (SiteRef("RoundNut-8"),), (BodyQuat("RoundNut"),), NutOverPeg("RoundNut")
    ),
    "hand-insert": WarpTaskSpec(_OBJ, _OBJ_QUAT, ObjDist(0.05)),
    "shelf-place": WarpTaskSpec(_OBJ, _GEOM_QUAT, ObjDist(0.07)),
    "pick-place-wall": WarpTaskSpec(_GEOM_OBJ, _GEOM_QUAT, ObjDist(0.07)),
    "disassemble": WarpTaskSpec(
        (SiteRef("RoundNut-8"),), (BodyQuat("RoundNut"),), ObjAboveTarget()
    ),
    # group "doors": doors, locks, drawers, faucets, windows (articulated fixtures, one object slot)
    "door-close": WarpTaskSpec((GeomRef("handle"),), (GeomMatQuat("handle"),), ObjDist(0.08)),
    "door-open": WarpTaskSpec((GeomRef("handle"),), (GeomMatQuat("handle"),), ObjAxisDist("x", 0.08)),
    "door-lock": WarpTaskSpec(
        (SiteRef("lockStartLock"),), (BodyQuat("door_link"),), ObjAxisDist("z", 0.02), contact_free_homing=True
    ),
    "door-unlock": WarpTaskSpec(
        (SiteRef("lockStartUnlock"),), (BodyQuat("door_link"),), ObjAxisDist("x", 0.02), contact_free_homing=True
    ),
    # drawer-close: MetaWorld's TARGET_RADIUS (0.05) + 0.015, written as MetaWorld sums it
    "drawer-close": WarpTaskSpec(
        (BodyRef("drawer_link", offset=(0.0, -0.16, 0.05)),), (ZeroQuat(),), ObjDist(0.05 + 0.015)
    ),
    "drawer-open": WarpTaskSpec(
        (BodyRef("drawer_link", offset=(0.0, -0.16, 0.0)),), (BodyQuat("drawer_link"),), ObjDist(0.03)
    ),
    "faucet-close": WarpTaskSpec(
        (SiteRef("handleStartClose", offset=(0.0, 0.0, -0.01)),), (BodyQuat("faucetBase"),),
        ObjDist(0.07),
    ),
    "faucet-open": WarpTaskSpec(
        (SiteRef("handleStartOpen", offset=(0.0, 0.0, -0.01)),), (BodyQuat("faucetBase"),),
        ObjOffsetDist((-0.04, 0.0, 0.03), 0.07),
    ),
    # windows: MetaWorld tests the handle site's x (the observation's obj.x) against TARGET_RADIUS
    "window-close": WarpTaskSpec((SiteRef("handleCloseStart"),), (ZeroQuat(),), ObjAxisDist("x", 0.05)),
    "window-open": WarpTaskSpec((SiteRef("handleOpenStart"),), (ZeroQuat(),), ObjAxisDist("x", 0.05)),
    # Further MetaWorld v3 tasks. basketball's ``_target_pos`` is a view of the goal site's xpos: the
    # static hoop's frame (C MuJoCo ignores that site's edited ``site_pos``: the site shares its body's
    # frame; mujoco-warp adds it, but nothing reads that site here), so the target of the reset record
    # (read after ``mj_forward``) holds for the whole episode.
    "basketball": WarpTaskSpec(
        (BodyRef("bsktball"),), (BodyQuat("bsktball"),), ObjDistScaled((1.0, 1.0, 2.0), 0.08, z=0.3)
    ),
    "peg-insert-side": WarpTaskSpec(
        (SiteRef("pegGrasp"),), (SiteMatQuat("pegGrasp"),), SiteDistScaled("pegHead", (1.0, 2.0, 2.0), 0.07)
    ),
    "pick-out-of-hole": WarpTaskSpec(_OBJ, _OBJ_QUAT, ObjDist(0.07)),
    "pick-place": WarpTaskSpec(_OBJ, _GEOM_QUAT, ObjDist(0.07)),
    "plate-slide": WarpTaskSpec(_PUCK, _PUCK_QUAT, ObjDist(0.07), flush_geoms=("puck",)),
    "plate-slide-back": WarpTaskSpec(_PUCK, _PUCK_QUAT, ObjDist(0.07), flush_geoms=("puck",)),
    "plate-slide-back-side": WarpTaskSpec(_PUCK, _PUCK_QUAT, ObjDist(0.07), flush_geoms=("puck",)),
    "plate-slide-side": WarpTaskSpec(_PUCK, _PUCK_QUAT, ObjDist(0.07), flush_geoms=("puck",)),
    # Buttons and handles. Every target here is fixed at reset (a site of the moved fixture, or the
    # sampled goal) and is the observation's goal; none of their success tests reads a reset attribute.
    "button-press": WarpTaskSpec(
        (BodyRef("button", offset=(0.0, -0.193, 0.0)),), _BUTTON_QUAT, ObjAxisDist("y", 0.02)
    ),
    "button-press-topdown": WarpTaskSpec(
        (BodyRef("button", offset=(0.0, 0.0, 0.193)),), _BUTTON_QUAT, ObjAxisDist("z", 0.024)
    ),
    "button-press-topdown-wall": WarpTaskSpec(
        (BodyRef("button", offset=(0.0, 0.0, 0.193)),), _BUTTON_QUAT, ObjAxisDist("z", 0.024)
    ),
    "button-press-wall": WarpTaskSpec(
        (BodyRef("button", offset=(0.0, -0.193, 0.0)),), _BUTTON_QUAT, ObjAxisDist("y", 0.03)
    ),
    "coffee-button": WarpTaskSpec(
        (SiteRef("buttonStart"),), (ConstQuat((1.0, 0.0, 0.0, 0.0)),), ObjAxisDist("y", 0.02)
    ),
    "coffee-pull": WarpTaskSpec(_OBJ, (GeomMatQuat("mug"),), ObjDist(0.07)),
    "coffee-push": WarpTaskSpec(_OBJ, (GeomMatQuat("mug"),), ObjDist(0.07)),
    # handle-press(-side): MetaWorld's success reads _get_pos_objects() (the site), which is obs[4:7]
    "handle-press": WarpTaskSpec((SiteRef("handleStart"),), (ZeroQuat(),), ObjAxisDist("z", 0.02)),
    "handle-press-side": WarpTaskSpec((SiteRef("handleStart"),), (ZeroQuat(),), ObjAxisDist("z", 0.02)),
    "handle-pull-side": WarpTaskSpec((SiteRef("handleCenter"),), (ZeroQuat(),), ObjDist(0.08)),
    # further MetaWorld tasks
    "push": WarpTaskSpec(_OBJ, _GEOM_QUAT, ObjDist(0.05)),
    "push-back": WarpTaskSpec(_GEOM_OBJ, _GEOM_QUAT, ObjDist(0.07)),
    "reach-wall": WarpTaskSpec(_OBJ, _GEOM_QUAT, TcpDist(0.05)),
    # success: the unscaled distance (compute_reward's 4th value), not its x-scaled reward distance
    "soccer": WarpTaskSpec((BodyRef("soccer_ball"),), (BodyMatQuat("soccer_ball"),), ObjDist(0.07)),
    "stick-pull": WarpTaskSpec(
        (BodyRef("stick"), SiteRef("insertion")), _STICK_QUATS, Obj2Inserted("stick_end", 0.12)
    ),
    "stick-push": WarpTaskSpec(
        (BodyRef("stick"), SiteRef("insertion", offset=(0.0, 0.09, 0.0))), _STICK_QUATS,
        Obj2Grasped(0.12, lift=0.01, init_attr="stick_init_pos"), reset_attrs=("stick_init_pos",),
    ),
    "sweep": WarpTaskSpec(_OBJ, _OBJ_QUAT, ObjDist(0.05)),
}
# (nconmax, njmax): max(32, 2 x contacts), max(128, 2 x constraint rows + 32), rounded up, of C
# MuJoCo's maxima over 2 expert episodes x 200 steps (soccer: over the 20 parity seeds 1000-1019);
# the maxima are listed in bench/results/code_comment_figures.md.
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
check_task_table(WARP_TASKS)
