"""Moved cameras: the pose written into ``render_state`` before the renderer
(:class:`OverrideCameraPose`) and the fovy set on a copy of its model (:func:`model_with_fovy`)."""

from __future__ import annotations

import copy
from collections.abc import Mapping, Sequence

import mujoco
import numpy as np
import torch
from tensordict import TensorDictBase

from clar_rl.core import keys
from clar_rl.envs import resolve_cameras
from clar_rl.envs.sites import model_source, register_model_source
from clar_rl.transforms._base import TensorDictTransform


def model_camera_pose(model: mujoco.MjModel, camera: str) -> tuple[torch.Tensor, torch.Tensor, float]:
    """World pose of ``camera`` at the model's reference configuration (its pose at every step for a
    world-fixed camera): ``xpos (3,)``, ``xmat (3, 3)`` float64 and its fovy in degrees."""
    (cid,) = resolve_cameras(model, [camera])
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    xpos = torch.from_numpy(np.array(data.cam_xpos[cid], dtype=np.float64))
    xmat = torch.from_numpy(np.array(data.cam_xmat[cid], dtype=np.float64)).reshape(3, 3)
    return xpos, xmat, float(model.cam_fovy[cid])


def model_with_fovy(model: mujoco.MjModel, fovy: Mapping[str, float]) -> mujoco.MjModel:
    """A copy of ``model`` (drawing the same sites) whose cameras ``fovy`` (name -> degrees) have that
    field of view. An unknown camera name raises ``ValueError`` naming the valid ones."""
    ids = resolve_cameras(model, list(fovy))
    out = copy.deepcopy(model)
    source = model_source(model)
    if source is not None:  # the copy draws the same sites
        register_model_source(out, source)
    for cid, value in zip(ids, fovy.values()):
        out.cam_fovy[cid] = float(value)
    return out


def _is_rotation(xmat: torch.Tensor) -> bool:
    """Every ``(..., 3, 3)`` matrix of ``xmat`` is orthonormal with det +1."""
    eye = torch.eye(3, dtype=xmat.dtype).expand_as(xmat)
    return torch.allclose(xmat.transpose(-1, -2) @ xmat, eye, atol=1e-4) and bool((torch.linalg.det(xmat) > 0).all())


class OverrideCameraPose(TensorDictTransform):
    """Write fixed world poses of some cameras into ``render_state``, for the renderer after it.

    ``poses``: ``{camera: (xpos (3,), xmat (3, 3) or (9,))}`` world metres / MuJoCo's world-from-camera
    rotation; a third element, fovy in degrees (or None), is only checked here. Every sample gets the
    same pose unless :meth:`set_rows` gave one per sample; ``cam_xpos`` / ``cam_xmat`` are replaced
    by new tensors (the input's are never written). A bad pose raises ``ValueError`` naming the camera.
    """

    def __init__(self, model: mujoco.MjModel, poses: Mapping) -> None:
        super().__init__(in_keys=[keys.RENDER_STATE], out_keys=[keys.RENDER_STATE])
        self.camera_ids = resolve_cameras(model, list(poses))  # names the valid cameras
        self.cameras = list(poses)
        checked = []
        for name, pose in poses.items():
            if not isinstance(pose, Sequence) or len(pose) not in (2, 3):
                raise ValueError(f"camera_poses[{name!r}] must be (xpos, xmat) or (xpos, xmat, fovy), got {pose!r}")
            xpos, xmat = (torch.as_tensor(np.asarray(v, dtype=np.float64)) for v in pose[:2])
            fovy = pose[2] if len(pose) == 3 else None
            if xpos.shape != (3,):
                raise ValueError(f"camera_poses[{name!r}] xpos must have shape (3,), got {tuple(xpos.shape)}")
            if xmat.shape not in ((3, 3), (9,)):
                raise ValueError(f"camera_poses[{name!r}] xmat must have shape (3, 3) or (9,), got {tuple(xmat.shape)}")
            if not _is_rotation(xmat.reshape(3, 3)):
                raise ValueError(f"camera_poses[{name!r}] xmat is not a rotation (orthonormal, det +1)")
            if fovy is not None and not 0.0 < float(fovy) < 180.0:
                raise ValueError(f"camera_poses[{name!r}] fovy must be in (0, 180) degrees, got {fovy}")
            checked.append((xpos, xmat.reshape(3, 3)))
        self._xpos, self._xmat = (torch.stack(v) for v in zip(*checked))  # (C, 3), (C, 3, 3) float64
        self._rows: tuple[torch.Tensor, torch.Tensor] | None = None  # per-sample poses (set_rows)

    def set_rows(self, xpos: torch.Tensor | None, xmat: torch.Tensor | None = None) -> None:
        """One pose per sample for the calls that follow: ``xpos (B, C, 3)``, ``xmat (B, C, 3, 3)``,
        C = :attr:`cameras` in order (a batch of another size is refused). ``None``: the fixed poses."""
        if xpos is None:
            self._rows = None
            return
        xpos, xmat = torch.as_tensor(xpos, dtype=torch.float64), torch.as_tensor(xmat, dtype=torch.float64)
        C = len(self.cameras)
        if xpos.dim() != 3 or xpos.shape[1:] != (C, 3) or xmat.shape != (xpos.shape[0], C, 3, 3):
            raise ValueError(f"set_rows needs xpos (B, {C}, 3) and xmat (B, {C}, 3, 3) for cameras {self.cameras}, "
                             f"got {tuple(xpos.shape)} and {tuple(xmat.shape)}")
        if not _is_rotation(xmat):
            raise ValueError("set_rows: some xmat is not a rotation (orthonormal, det +1)")
        self._rows = (xpos, xmat)

    def _transform(self, tensordict: TensorDictBase) -> TensorDictBase:
        rs = self._need(tensordict, self.in_keys[0], "a camera override works on the render_state path only")
        xpos, xmat = self._rows or (self._xpos, self._xmat)
        if self._rows is not None and tuple(rs.batch_size) != (xpos.shape[0],):
            raise ValueError(f"{type(self).__name__} holds per-sample poses of {xpos.shape[0]} samples (set_rows), "
                             f"but the batch is {tuple(rs.batch_size)}")
        rs = rs.clone(recurse=False)  # a shallow copy: the caller's render_state keeps its tensors
        for key, value in ((keys.CAM_XPOS, xpos), (keys.CAM_XMAT, xmat)):
            old = rs.get(key)  # (*B, ncam, 3) | (*B, ncam, 3, 3)
            new = old.clone()
            index = (slice(None),) * rs.batch_dims + (torch.as_tensor(self.camera_ids, device=old.device),)
            new[index] = value.to(device=old.device, dtype=old.dtype)  # broadcast over the batch
            rs.set(key, new)
        tensordict.set(self.in_keys[0], rs)
        return tensordict

    def __repr__(self) -> str:
        return f"{type(self).__name__}(cameras={self.cameras})"
