"""The interpreter of the batched MetaWorld env's task table (:data:`clar_rl.envs.warp_tasks.WARP_TASKS`).

:mod:`clar_rl.envs.warp_tasks` writes each task's object-observation sources and success test as
data (the kinds and their meaning are listed there); this module gives them meaning on a batch
of mujoco-warp worlds, in torch:

- :func:`compile_task`: a table row -> :class:`CompiledTask`, its names resolved to the ids of one
  MuJoCo model (an unknown kind raises, naming it);
- :func:`object_poses`: the object slots of MetaWorld's current-frame observation;
- :func:`success_test`: MetaWorld's ``info["success"]`` of the task, and
  :func:`touching_main_object`, the grasp test its ``TOUCHING_KINDS`` read.

:class:`~clar_rl.envs.metaworld_warp.MetaWorldWarpEnv` calls these once per build / step.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch

__all__ = ["TOUCHING_KINDS", "CompiledTask", "compile_task", "matrix_to_quat_scipy", "object_poses", "success_test", "touching_main_object"]

#: Success kinds that read MetaWorld's ``touching_main_object`` (``extra["touching"]``).
TOUCHING_KINDS = ("obj2_dist_grasped",)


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
    constants as tensors on the env's device); ``success``: the row's success test as written;
    ``qpos_adr``: the success joint's qpos address (``joint_*`` kinds), ``site``: the success
    site's id (site kinds), else ``None``; ``needs_touching``: the test reads ``extra["touching"]``.
    """

    positions: list[tuple]
    quats: list[tuple]
    success: Any
    qpos_adr: int | None
    site: int | None
    needs_touching: bool


def compile_task(m: Any, spec_row: Any, device: torch.device | str) -> CompiledTask:
    """Resolve ``spec_row`` (a :class:`~clar_rl.envs.warp_tasks.WarpTaskSpec`) against the MuJoCo
    model ``m``. Raises ValueError on an unknown position, quaternion or (later) success kind."""
    dev = device
    body = lambda name: m.body(name).id  # noqa: E731
    positions: list[tuple] = []
    for src in spec_row.positions:
        kind = src[0]
        if kind == "body":
            positions.append(("body", body(src[1])))
        elif kind == "site":
            positions.append(("site", m.site(src[1]).id))
        elif kind == "geom":
            positions.append(("geom", m.geom(src[1]).id))
        elif kind == "dial":
            positions.append(("dial", body(src[1]), int(m.jnt_qposadr[m.joint(src[2]).id])))
        elif kind in ("body_offset", "site_offset"):
            idx = body(src[1]) if kind == "body_offset" else m.site(src[1]).id
            positions.append((kind, idx, torch.tensor(src[2], dtype=torch.float32, device=dev)))
        else:
            raise ValueError(f"unknown position source {src}")
    quats: list[tuple] = []
    for src in spec_row.quats:
        if src[0] == "body":
            quats.append(("body", body(src[1])))
        elif src[0] == "geom_mat":
            quats.append(("geom_mat", m.geom(src[1]).id))
        elif src[0] == "site_mat":
            quats.append(("site_mat", m.site(src[1]).id))
        elif src[0] == "body_mat":
            quats.append(("body_mat", body(src[1])))
        elif src[0] == "zeros":
            quats.append(("zeros",))
        elif src[0] == "const":
            quats.append(("const", torch.tensor(src[1], device=dev)))
        else:
            raise ValueError(f"unknown quaternion source {src}")
    s = spec_row.success
    qpos_adr = site = None
    if s[0] in ("joint_neg_near", "joint_above"):
        qpos_adr = int(m.jnt_qposadr[m.joint(s[1]).id])
    if s[0] in ("assembly", "site_dist_scaled", "obj2_dist_inserted"):
        site = m.site(s[1]).id
    return CompiledTask(positions, quats, s, qpos_adr, site, s[0] in TOUCHING_KINDS)


def object_poses(task: CompiledTask, v: dict[str, torch.Tensor], num_worlds: int, device: torch.device | str) -> list[torch.Tensor]:
    """``[pos (N, 3), quat (N, 4)]`` per object slot of ``task`` from the device views ``v``
    (``xpos``, ``xquat``, ``xmat``, ``site_xpos``, ``site_xmat``, ``geom_xpos``, ``geom_xmat``,
    ``qpos``)."""
    xpos = v["xpos"]
    parts: list[torch.Tensor] = []
    for pos, quat in zip(task.positions, task.quats):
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
            r = quat[1].expand(num_worlds, 4)
        elif quat[0] == "body_mat":
            r = matrix_to_quat_scipy(v["xmat"][:, quat[1]])
        else:
            r = torch.zeros(num_worlds, 4, device=device)
        parts += [p, r]
    return parts


def success_test(task: CompiledTask, state: torch.Tensor, target: torch.Tensor, extra: dict[str, torch.Tensor]) -> torch.Tensor:
    """MetaWorld's ``info["success"]`` of ``task``: (N,) bool. ``state`` (N, 39) clipped
    observation, ``target`` (N, 3) ``_target_pos``, ``extra`` as
    :meth:`~clar_rl.envs.metaworld_warp.MetaWorldWarpEnv.success_from` documents."""
    s = task.success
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
        return (-extra["qpos"][:, task.qpos_adr] - s[2]).abs() <= s[3]
    if kind == "joint_above":
        return extra["qpos"][:, task.qpos_adr] > s[2]
    if kind == "assembly":
        err = target - extra["site_xpos"][:, task.site]
        return (err[:, :2].norm(dim=-1) < 0.02) & (err[:, 2] > 0.0)
    if kind == "obj_z_above_target":
        return obj[:, 2] > target[:, 2]
    if kind == "obj_dist_scaled":
        goal = torch.cat([target[:, :2], torch.full_like(target[:, 2:], s[3])], -1)
        return ((obj - goal) * obj.new_tensor(s[1])).norm(dim=-1) <= s[2]
    if kind == "site_dist_scaled":
        site = extra["site_xpos"][:, task.site]
        return ((site - target) * site.new_tensor(s[2])).norm(dim=-1) <= s[3]
    obj2 = state[:, 11:14]
    if kind == "obj2_dist_inserted":  # stick-pull: _stick_is_inserted(handle, stick end)
        end = extra["site_xpos"][:, task.site]
        inserted = ((end[:, 0] >= obj2[:, 0]) & ((end[:, 1] - obj2[:, 1]).abs() <= 0.04)
                    & ((end[:, 2] - obj2[:, 2]).abs() <= 0.06))
        return ((obj2 - target).norm(dim=-1) <= s[2]) & inserted
    if kind == "obj2_dist_grasped":  # stick-push: grasp_success and container near the goal
        lifted = obj[:, 2] - s[2] > extra["reset_attrs"][s[3]][:, 2]
        grasped = extra["touching"] & (state[:, 3] > 0) & lifted
        return ((obj2 - target).norm(dim=-1) <= s[1]) & grasped
    raise ValueError(f"unknown success test {s}")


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
