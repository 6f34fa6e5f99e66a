"""The interpreter of the batched MetaWorld env's task table (:mod:`clar_rl.envs.warp._tasks`, whose
types say what each source and test computes): :func:`compile_task` resolves a row's names to one
model's ids; :func:`object_poses`, :func:`success_test` and :func:`touching_main_object` evaluate it
in torch over a batch of mujoco-warp worlds, once per step of ``MetaWorldWarpEnv``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch

import clar_rl.envs.warp._tasks as wt

__all__ = ["TOUCHING_KINDS", "CompiledTask", "compile_task", "matrix_to_quat_scipy", "object_poses", "success_test", "touching_main_object"]

#: Success tests that read MetaWorld's ``touching_main_object`` (``extra["touching"]``).
TOUCHING_KINDS = (wt.Obj2Grasped,)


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


@dataclass(frozen=True)
class CompiledTask:
    """A task-table row with its names resolved to one model's ids.

    ``positions`` / ``quats``: one tuple per object slot, ``(kind, id[, extra])`` (offsets and
    constants as tensors on the env's device; ids so that a step indexes tensors, never looks up
    names); ``success``: the row's success test (a :data:`~clar_rl.envs.warp.SUCCESS_TESTS`
    instance); ``qpos_adr``: the success joint's qpos address (``Joint*`` tests), ``site``: the
    success site's id (tests with a ``site``), else ``None``; ``needs_touching``: the test reads
    ``extra["touching"]``.
    """

    positions: list[tuple]
    quats: list[tuple]
    success: wt.SuccessTest
    qpos_adr: int | None
    site: int | None
    needs_touching: bool


def compile_task(m: Any, spec_row: wt.WarpTaskSpec, device: torch.device | str) -> CompiledTask:
    """Resolve ``spec_row`` (a row :func:`~clar_rl.envs.warp.check_task_table` passed) against the
    MuJoCo model ``m``."""

    def offset(value: tuple | None) -> torch.Tensor | None:
        return None if value is None else torch.tensor(value, dtype=torch.float32, device=device)

    positions: list[tuple] = []  # (device view, id, offset tensor or None) or ("dial", body id, qpos adr)
    for src in spec_row.positions:
        match src:
            case wt.BodyRef(name=name, offset=off):
                positions.append(("xpos", m.body(name).id, offset(off)))
            case wt.SiteRef(name=name, offset=off):
                positions.append(("site_xpos", m.site(name).id, offset(off)))
            case wt.GeomRef(name=name):
                positions.append(("geom_xpos", m.geom(name).id, None))
            case wt.DialRef(name=name, joint=joint):
                positions.append(("dial", m.body(name).id, int(m.jnt_qposadr[m.joint(joint).id])))
    quats: list[tuple] = []  # ("xquat", id), (a rotation field, id), ("zeros",) or ("const", wxyz tensor)
    for src in spec_row.quats:
        match src:
            case wt.BodyQuat(name=name):
                quats.append(("xquat", m.body(name).id))
            case wt.GeomMatQuat(name=name):
                quats.append(("geom_xmat", m.geom(name).id))
            case wt.SiteMatQuat(name=name):
                quats.append(("site_xmat", m.site(name).id))
            case wt.BodyMatQuat(name=name):
                quats.append(("xmat", m.body(name).id))
            case wt.ZeroQuat():
                quats.append(("zeros",))
            case wt.ConstQuat(wxyz=wxyz):
                quats.append(("const", torch.tensor(wxyz, device=device)))
    s = spec_row.success
    qpos_adr = int(m.jnt_qposadr[m.joint(s.joint).id]) if isinstance(s, (wt.JointNegNear, wt.JointAbove)) else None
    site = m.site(s.site).id if isinstance(s, (wt.NutOverPeg, wt.SiteDistScaled, wt.Obj2Inserted)) else None
    return CompiledTask(positions, quats, s, qpos_adr, site, isinstance(s, TOUCHING_KINDS))


def object_poses(task: CompiledTask, v: dict[str, torch.Tensor], num_worlds: int, device: torch.device | str) -> list[torch.Tensor]:
    """``[pos (N, 3), quat (N, 4)]`` per object slot of ``task`` from the device views ``v``
    (``xpos``, ``xquat``, ``xmat``, ``site_xpos``, ``site_xmat``, ``geom_xpos``, ``geom_xmat``,
    ``qpos``)."""
    parts: list[torch.Tensor] = []
    for (field, i, extra), quat in zip(task.positions, task.quats):
        if field == "dial":  # centre + 0.05 * (sin q, -cos q, 0)
            q = v["qpos"][:, extra]
            p = v["xpos"][:, i] + 0.05 * torch.stack([torch.sin(q), -torch.cos(q), torch.zeros_like(q)], -1)
        else:
            p = v[field][:, i] if extra is None else v[field][:, i] + extra
        if quat[0] == "xquat":
            r = v["xquat"][:, quat[1]]
        elif quat[0] == "const":
            r = quat[1].expand(num_worlds, 4)
        elif quat[0] == "zeros":
            r = torch.zeros(num_worlds, 4, device=device)
        else:
            r = matrix_to_quat_scipy(v[quat[0]][:, quat[1]])
        parts += [p, r]
    return parts


def success_test(task: CompiledTask, state: torch.Tensor, target: torch.Tensor, extra: dict[str, torch.Tensor]) -> torch.Tensor:
    """MetaWorld's ``info["success"]`` of ``task``: (N,) bool. ``state`` (N, 39) clipped
    observation, ``target`` (N, 3) ``_target_pos``, ``extra`` as
    :meth:`~clar_rl.envs.warp.MetaWorldWarpEnv.success_from` documents."""
    obj = state[:, 4:7]
    obj2 = state[:, 11:14]
    match task.success:
        case wt.ObjDist(threshold=thr, strict=strict):
            dist = (obj - target).norm(dim=-1)
            return dist < thr if strict else dist <= thr
        case wt.ObjDistXY(threshold=thr):
            return (obj[:, :2] - target[:, :2]).norm(dim=-1) <= thr
        case wt.ObjAxisDist(axis=axis, threshold=thr):
            i = "xyz".index(axis)
            return (target[:, i] - obj[:, i]).abs() <= thr
        case wt.ObjOffsetDist(offset=offset, threshold=thr):
            return (obj + obj.new_tensor(offset) - target).norm(dim=-1) <= thr
        case wt.TcpDist(threshold=thr):
            return (extra["tcp"] - target).norm(dim=-1) <= thr
        case wt.JointNegNear(value=value, threshold=thr):
            return (-extra["qpos"][:, task.qpos_adr] - value).abs() <= thr
        case wt.JointAbove(value=value):
            return extra["qpos"][:, task.qpos_adr] > value
        case wt.NutOverPeg():
            err = target - extra["site_xpos"][:, task.site]
            return (err[:, :2].norm(dim=-1) < 0.02) & (err[:, 2] > 0.0)
        case wt.ObjAboveTarget():
            return obj[:, 2] > target[:, 2]
        case wt.ObjDistScaled(scale=scale, threshold=thr, z=z):
            goal = torch.cat([target[:, :2], torch.full_like(target[:, 2:], z)], -1)
            return ((obj - goal) * obj.new_tensor(scale)).norm(dim=-1) <= thr
        case wt.SiteDistScaled(scale=scale, threshold=thr):
            site = extra["site_xpos"][:, task.site]
            return ((site - target) * site.new_tensor(scale)).norm(dim=-1) <= thr
        case wt.Obj2Inserted(threshold=thr):  # stick-pull: _stick_is_inserted(handle, stick end)
            end = extra["site_xpos"][:, task.site]
            inserted = ((end[:, 0] >= obj2[:, 0]) & ((end[:, 1] - obj2[:, 1]).abs() <= 0.04)
                        & ((end[:, 2] - obj2[:, 2]).abs() <= 0.06))
            return ((obj2 - target).norm(dim=-1) <= thr) & inserted
        case wt.Obj2Grasped(threshold=thr, lift=lift, init_attr=attr):  # stick-push: grasp_success, container near the goal
            lifted = obj[:, 2] - lift > extra["reset_attrs"][attr][:, 2]
            grasped = extra["touching"] & (state[:, 3] > 0) & lifted
            return ((obj2 - target).norm(dim=-1) <= thr) & grasped
    raise ValueError(f"unknown success test {task.success!r}; valid: {wt._names(wt.SUCCESS_TESTS)}")


def touching_main_object(contact: dict[str, torch.Tensor], geoms: tuple[int, int, int], num_worlds: int,
                         device: torch.device | str) -> torch.Tensor:
    """(N,) bool: MetaWorld's ``touching_main_object`` from the last step's contacts.

    Both gripper pads' summed ``efc_force`` at their contacts' first constraint row
    (``efc_address``) with the main object geom is > 0. Contacts not in the constraint set
    (``efc_address`` -1) count 0 (MetaWorld's numpy indexing would read the last row instead;
    MetaWorld's geoms have no gap, so every contact has rows).

    ``contact``: torch views of mujoco-warp's ``contact.geom``, ``contact.efc_address``,
    ``contact.worldid``, ``nacon`` and ``efc.force``; ``geoms``: the (left pad, right pad, main
    object) geom ids.
    """
    c = contact
    geom, adr = c["geom"], c["efc_address"][:, 0].long()
    active = (torch.arange(geom.shape[0], device=device) < c["nacon"][0]) & (adr >= 0)
    world = torch.where(active, c["worldid"].long(), 0)  # rows past nacon hold stale values
    f = torch.where(active, c["efc_force"][world, torch.where(active, adr, 0)], 0.0)
    left, right, obj = geoms
    with_obj = (geom[:, 0] == obj) | (geom[:, 1] == obj)
    sums = []
    for pad in (left, right):
        hit = with_obj & ((geom[:, 0] == pad) | (geom[:, 1] == pad))
        sums.append(torch.zeros(num_worlds, device=device, dtype=f.dtype)
                    .index_add_(0, world, torch.where(hit, f, 0.0)))
    return (sums[0] > 0) & (sums[1] > 0)
