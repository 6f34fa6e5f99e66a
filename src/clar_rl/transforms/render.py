"""``RenderRGBD``: batched ray-traced images of the simulated state, as a TorchRL transform."""

from __future__ import annotations

from collections.abc import Sequence

import mujoco
import torch
from tensordict import TensorDictBase
from torchrl.data import Bounded, Composite, Unbounded

from clar_rl import keys
from clar_rl.envs.scene import WarpScene, resolve_cameras
from clar_rl.transforms._base import TensorDictTransform, leading_shape

__all__ = ["RenderRGBD"]


class RenderRGBD(TensorDictTransform):
    """Render per-camera rgb, metric depth, segmentation and camera parameters from ``render_state``.

    One call renders the whole batch (every env of a ``SerialEnv``/``ParallelEnv``, every sample of a
    replay-buffer batch) with ONE mujoco-warp launch on the scene's device, from the world-frame
    poses each env wrote into its tensordict; no renderer lives in the worker processes.

    Args:
        model: the task's ``mujoco.MjModel``, or a MetaWorld task name (the model is then built once in
            this process with :func:`clar_rl.envs.task_model`).
        cameras: camera names, e.g. ``["corner", "corner2"]``; unknown names raise with the valid ones.
        height, width: image size in pixels.
        rgb, depth, segmentation: outputs to produce.
        device: render device (``None``: ``cuda`` when Warp sees one, else ``cpu``).
        threads: CPU render threads (see :class:`~clar_rl.envs.scene.WarpScene`; ``None``: all cores).
        backface_culling: drop back-facing triangles like MuJoCo's OpenGL renderer (default off: the
            Sawyer's open mesh shells are then solid to every camera; see
            :class:`~clar_rl.envs.scene.WarpScene`).
        in_key: where the poses are read (``"render_state"``).
        out_key: root of the per-camera outputs (``"cameras"``).

    Writes ``(out_key, camera, field)`` for field in ``rgb (*B, H, W, 3) uint8``, ``depth (*B, H, W)``
    float32 metres along the camera axis (0 = miss), ``segmentation (*B, H, W) int32`` geom id (-1 = miss),
    ``intrinsics (*B, 3, 3)`` and ``extrinsics (*B, 4, 4)`` camera-to-world. A render whose depth and
    segmentation disagree raises ``RuntimeError`` (see :class:`~clar_rl.envs.scene.WarpScene`).
    """

    def __init__(
        self,
        model: mujoco.MjModel | str,
        cameras: str | Sequence[str] = ("corner",),
        height: int = 128,
        width: int = 128,
        *,
        rgb: bool = True,
        depth: bool = True,
        segmentation: bool = False,
        device: str | None = None,
        threads: int | None = None,
        backface_culling: bool = False,
        in_key: str = keys.RENDER_STATE,
        out_key: str = keys.CAMERAS,
    ):
        super().__init__(in_keys=[in_key], out_keys=[out_key])
        if isinstance(model, str):
            from clar_rl.envs import task_model

            model = task_model(model)
        self.mj_model = model
        cameras = [cameras] if isinstance(cameras, str) else list(cameras)
        resolve_cameras(model, cameras)  # fail early, naming the valid cameras
        self.cameras = cameras
        self.height, self.width = int(height), int(width)
        self.outputs = {"rgb": rgb, "depth": depth, "segmentation": segmentation}
        self._device = device
        self._threads = threads
        self._backface_culling = bool(backface_culling)
        self._scene: WarpScene | None = None

    @property
    def scene(self) -> WarpScene:
        """The render scene, built on first use (so a transform can be pickled before it renders)."""
        if self._scene is None:
            self._scene = WarpScene(
                self.mj_model, self.cameras, self.height, self.width, device=self._device, threads=self._threads,
                backface_culling=self._backface_culling, **self.outputs,
            )
        return self._scene

    def __getstate__(self):
        state = super().__getstate__() if hasattr(super(), "__getstate__") else self.__dict__.copy()
        state = dict(state)
        state["_scene"] = None  # device buffers never travel
        return state

    def _transform(self, tensordict: TensorDictBase) -> TensorDictBase:
        render_state = tensordict.get(self.in_keys[0], None)
        if render_state is None:
            raise KeyError(
                f"{type(self).__name__} needs {self.in_keys[0]!r} in the tensordict (written by clar_rl's "
                f"MetaWorld envs); found keys {list(tensordict.keys())}"
            )
        images = self.scene.render(render_state)
        if tensordict.device is not None and images.device != tensordict.device:
            images = images.to(tensordict.device)
        tensordict.set(self.out_keys[0], images)
        return tensordict

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        batch = leading_shape(observation_spec)
        h, w = self.height, self.width
        device = observation_spec.device
        cams = Composite(shape=batch, device=device)
        for name in self.cameras:
            cam = Composite(shape=batch, device=device)
            if self.outputs["rgb"]:
                cam[keys.RGB] = Bounded(0, 255, shape=(*batch, h, w, 3), dtype=torch.uint8, device=device)
            if self.outputs["depth"]:
                cam[keys.DEPTH] = Unbounded(shape=(*batch, h, w), dtype=torch.float32, device=device)
            if self.outputs["segmentation"]:
                cam[keys.SEGMENTATION] = Unbounded(shape=(*batch, h, w), dtype=torch.int32, device=device)
            cam[keys.INTRINSICS] = Unbounded(shape=(*batch, 3, 3), dtype=torch.float32, device=device)
            cam[keys.EXTRINSICS] = Unbounded(shape=(*batch, 4, 4), dtype=torch.float32, device=device)
            cams[name] = cam
        observation_spec[self.out_keys[0]] = cams
        return observation_spec

    def __repr__(self) -> str:
        return f"{type(self).__name__}(cameras={self.cameras}, size={self.height}x{self.width}, outputs={self.outputs})"
