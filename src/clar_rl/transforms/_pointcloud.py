"""Depth images to a fixed-size world-frame point cloud, as TorchRL transforms:
``DepthToPointCloud`` -> ``FusePointClouds`` -> ``CropWorkspace`` -> ``FarthestPointSample``, one
stage of :mod:`clar_rl.ops._cloud` each."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from torchrl.data import Bounded, Composite, Unbounded

from clar_rl.core import keys
from clar_rl.envs import workspace_for_task
from clar_rl import ops
from clar_rl.transforms._base import TensorDictTransform


def _cams_spec(observation_spec: Composite, camera: str) -> Composite:
    try:
        return observation_spec[keys.CAMERAS, camera]
    except KeyError as err:
        raise KeyError(
            f"no spec for ({keys.CAMERAS!r}, {camera!r}): put RenderRGBD (with this camera) before this transform"
        ) from err


class DepthToPointCloud(TensorDictTransform):
    """Back-project each camera's metric depth: writes ``("cameras", cam, points)`` ``(*B, H*W, 3)``
    float32 world metres (0 where invalid), ``("cameras", cam, valid)`` ``(*B, H*W)`` bool and, with
    ``colors=True``, ``("cameras", cam, colors)`` ``(*B, H*W, 3)`` float32 in [0, 1]."""

    def __init__(self, cameras: Sequence[str], *, colors: bool = False):
        super().__init__(in_keys=[], out_keys=[])
        self.cameras = list(cameras)
        self.colors = colors

    def _transform(self, tensordict: TensorDictBase) -> TensorDictBase:
        for cam in self.cameras:
            node = self._need(tensordict, (keys.CAMERAS, cam), "rendered by RenderRGBD")
            rgb = self._need(node, keys.RGB, f"colors=True: render {cam}'s rgb") if self.colors else None
            pts, valid, colors = ops.back_project(
                node.get(keys.DEPTH), node.get(keys.INTRINSICS), node.get(keys.EXTRINSICS), rgb=rgb)
            node.set(keys.POINTS, pts)
            node.set(keys.VALID, valid)
            if self.colors:
                node.set(keys.COLORS, colors)
        return tensordict

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        batch = tuple(observation_spec.shape)
        for cam in self.cameras:
            cs = _cams_spec(observation_spec, cam)
            h, w = cs[keys.DEPTH].shape[-2:]
            dev = cs.device
            cs[keys.POINTS] = Unbounded(shape=(*batch, h * w, 3), dtype=torch.float32, device=dev)
            cs[keys.VALID] = Unbounded(shape=(*batch, h * w), dtype=torch.bool, device=dev)
            if self.colors:
                cs[keys.COLORS] = Bounded(0.0, 1.0, shape=(*batch, h * w, 3), dtype=torch.float32, device=dev)
        return observation_spec


class FusePointClouds(TensorDictTransform):
    """Concatenate the cameras' world-frame points: ``point_cloud`` ``(*B, M, 3|6)`` (xyz + rgb with
    ``colors=True``) and ``point_cloud_valid`` ``(*B, M)``, ``M = sum_c H_c * W_c``."""

    def __init__(self, cameras: Sequence[str], *, colors: bool = False):
        super().__init__(in_keys=[], out_keys=[keys.POINT_CLOUD, keys.POINT_CLOUD_VALID])
        self.cameras = list(cameras)
        self.colors = colors

    def _transform(self, tensordict: TensorDictBase) -> TensorDictBase:
        nodes = [tensordict.get((keys.CAMERAS, cam)) for cam in self.cameras]
        pts, valid = ops.fuse(
            [n.get(keys.POINTS) for n in nodes],
            [n.get(keys.VALID) for n in nodes],
            [n.get(keys.COLORS) for n in nodes] if self.colors else None,
        )
        tensordict.set(self.out_keys[0], pts)
        tensordict.set(self.out_keys[1], valid)
        return tensordict

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        batch = tuple(observation_spec.shape)
        m = 0
        dev = None
        for cam in self.cameras:
            cs = _cams_spec(observation_spec, cam)
            if keys.POINTS not in cs.keys():
                raise KeyError(f"({keys.CAMERAS!r}, {cam!r}, 'points') missing: put DepthToPointCloud first")
            m += cs[keys.POINTS].shape[-2]
            dev = cs.device
        c = 6 if self.colors else 3
        observation_spec[self.out_keys[0]] = Unbounded(shape=(*batch, m, c), dtype=torch.float32, device=dev)
        observation_spec[self.out_keys[1]] = Unbounded(shape=(*batch, m), dtype=torch.bool, device=dev)
        return observation_spec


class CropWorkspace(TensorDictTransform):
    """``valid &= low <= xyz <= high and z > table_z`` (world metres; defaults: ``task``'s box, see
    :func:`workspace_for_task`; ``table_z=None``: no table cut). A batch row left with no point
    raises ``ValueError`` naming the box and the ``cameras``."""

    def __init__(
        self,
        low: Sequence[float] | None = None,
        high: Sequence[float] | None = None,
        table_z: float | None | str = "default",
        *,
        task: str | None = None,
        cameras: Sequence[str] | None = None,
    ):
        super().__init__(in_keys=[keys.POINT_CLOUD, keys.POINT_CLOUD_VALID], out_keys=[keys.POINT_CLOUD_VALID])
        box = workspace_for_task(task, low=low, high=high)
        if table_z != "default":
            box["table_z"] = table_z
        self.low, self.high = ops.check_box(box["low"], box["high"])
        self.table_z = box["table_z"]
        self.cameras = list(cameras) if cameras is not None else None

    def _transform(self, tensordict: TensorDictBase) -> TensorDictBase:
        valid = ops.crop(
            tensordict.get(self.in_keys[0]), tensordict.get(self.in_keys[1]),
            low=self.low, high=self.high, table_z=self.table_z, cameras=self.cameras,
        )
        tensordict.set(self.out_keys[0], valid)
        return tensordict


class FarthestPointSample(TensorDictTransform):
    """``num_points`` points by farthest point sampling of the valid points: writes ``point_cloud``
    ``(*B, N, C)`` and ``point_cloud_num_valid`` ``(*B,)`` int64, ``min(valid points, num_points)``
    (fewer valid points repeat cyclically), and removes ``point_cloud_valid``."""

    def __init__(self, num_points: int = 1024, *, backend: str = "auto"):
        super().__init__(in_keys=[keys.POINT_CLOUD, keys.POINT_CLOUD_VALID],
                         out_keys=[keys.POINT_CLOUD, keys.POINT_CLOUD_NUM_VALID])
        self.num_points = num_points
        self.backend = backend

    def _transform(self, tensordict: TensorDictBase) -> TensorDictBase:
        valid = tensordict.get(self.in_keys[1], None)
        out, nvalid = ops.sample(tensordict.get(self.in_keys[0]), valid, self.num_points, backend=self.backend)
        tensordict.exclude(self.in_keys[1], inplace=True)
        tensordict.set(self.out_keys[0], out)
        tensordict.set(self.out_keys[1], nvalid)
        return tensordict

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        batch = tuple(observation_spec.shape)
        src = observation_spec[self.in_keys[0]]
        c = src.shape[-1]
        if self.in_keys[1] in observation_spec.keys(True):
            del observation_spec[self.in_keys[1]]
        observation_spec[self.out_keys[0]] = Unbounded(
            shape=(*batch, self.num_points, c), dtype=src.dtype, device=src.device
        )
        observation_spec[self.out_keys[1]] = Unbounded(shape=batch, dtype=torch.int64, device=src.device)
        return observation_spec
