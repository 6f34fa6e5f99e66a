"""``RenderRGBD``: batched ray-traced images of the simulated state, as a TorchRL transform."""

from __future__ import annotations

import mujoco
import torch
from tensordict import TensorDictBase
from torchrl.data import Bounded, Composite, Unbounded

from clar_rl.core import keys
from clar_rl.envs import WarpScene, resolve_cameras, task_model
from clar_rl.envs.warp import MetaWorldWarpEnv
from clar_rl.envs.sites import site_geoms
from clar_rl.transforms._base import TensorDictTransform
from clar_rl.transforms._cloud_spec import CloudSpec

class RenderRGBD(TensorDictTransform):
    """Render per-camera rgb, metric depth, segmentation and camera parameters of the whole batch
    with ONE mujoco-warp launch (``model``: an ``MjModel`` or a task name; ``spec``: the cameras,
    image size and sitegroup; ``device`` None: cuda when Warp sees one; ``threads``: ``WarpScene``'s).

    ``source`` of the poses: ``"render_state"`` (that entry), ``"env"`` (a ``MetaWorldWarpEnv``'s
    data in place: the env this is appended to, or :meth:`bind_env`'s) or ``"auto"`` (``"env"`` when
    there is such an env on this CUDA device).

    Writes ``("cameras", camera, field)``: ``rgb (*B, H, W, 3) uint8``, ``depth (*B, H, W)`` float32
    metres along the camera axis (0 = miss), ``segmentation (*B, H, W) int32`` (geom id, ngeom + site
    id, -1 = miss), ``intrinsics (*B, 3, 3)``, ``extrinsics (*B, 4, 4)`` camera-to-world. A render whose
    depth and segmentation disagree raises ``RuntimeError``.
    """

    def __init__(
        self,
        model: mujoco.MjModel | str,
        spec: CloudSpec,
        *,
        rgb: bool = True,
        segmentation: bool = False,
        device: str | None = None,
        threads: int | None = None,
        source: str = "auto",
    ):
        super().__init__(in_keys=[keys.RENDER_STATE], out_keys=[keys.CAMERAS])
        if source not in ("auto", "render_state", "env"):
            raise ValueError(f"source must be one of ('auto', 'render_state', 'env'), got {source!r}")
        self.source = source
        self._bound_env = None
        self.mj_model = task_model(model) if isinstance(model, str) else model
        self.sitegroup = spec.sitegroup
        site_geoms(self.mj_model, self.sitegroup)  # fail early when the sites cannot be drawn (no spec)
        resolve_cameras(self.mj_model, spec.cameras)  # fail early, naming the valid cameras
        self.cameras = list(spec.cameras)
        self.height, self.width = spec.height, spec.width
        self.outputs = {"rgb": rgb, "depth": True, "segmentation": segmentation}
        self._device = device
        self._threads = threads
        self._scene: WarpScene | None = None

    @property
    def scene(self) -> WarpScene:
        """The render scene, built on first use (so a transform can be pickled before it renders)."""
        if self._scene is None:
            self._scene = WarpScene(
                self.mj_model, self.cameras, self.height, self.width, device=self._device, threads=self._threads,
                sitegroup=self.sitegroup, images=[k for k, on in self.outputs.items() if on],
            )
        return self._scene

    def __getstate__(self):
        state = dict(super().__getstate__())
        state["_scene"] = None  # device buffers never travel
        state["_bound_env"] = None
        return state

    def bind_env(self, env) -> "RenderRGBD":
        """Render from ``env``'s mujoco-warp data (a ``MetaWorldWarpEnv`` of this task), for a transform
        used next to the env rather than appended to it; ``None`` unbinds."""
        if env is not None and not isinstance(env, MetaWorldWarpEnv):
            raise TypeError(f"bind_env needs a MetaWorldWarpEnv, got {type(env).__name__}")
        self._bound_env = env
        return self

    def source_env(self):
        """The ``MetaWorldWarpEnv`` rendered from in place, or ``None`` (poses from ``render_state``)."""
        if self.source == "render_state":
            return None
        env = self._bound_env
        if env is None:
            base = getattr(self.parent, "base_env", None)
            env = base if isinstance(base, MetaWorldWarpEnv) else None
        if env is None:
            if self.source == "env":
                raise RuntimeError(
                    f"{type(self).__name__}(source='env') renders from a MetaWorldWarpEnv: append it to one "
                    f"(TransformedEnv(env, ...)) or call bind_env(env); use source='render_state' otherwise"
                )
            return None
        if self.source == "auto" and not (self.scene.device.type == "cuda" and env.device == self.scene.device):
            return None  # CPU renders are faster split over threads from render_state (WarpScene)
        return env

    def _transform(self, tensordict: TensorDictBase) -> TensorDictBase:
        env = self.source_env()
        if env is not None:
            if tuple(tensordict.batch_size) != tuple(env.batch_size):
                raise ValueError(
                    f"{type(self).__name__} renders the {env.num_worlds} worlds of its env; got a tensordict of "
                    f"batch {tuple(tensordict.batch_size)} (with other batches use source='render_state')"
                )
            images = env.render_in_place(self.scene)
        else:
            images = self.scene.render(self._need(tensordict, self.in_keys[0], "written by clar_rl's MetaWorld envs"))
        tensordict.set(self.out_keys[0], images)  # moved to the tensordict's device, if it has one
        return tensordict

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        batch = tuple(observation_spec.shape)
        h, w = self.height, self.width
        device = observation_spec.device
        cams = Composite(shape=batch, device=device)
        for name in self.cameras:
            cam = Composite(shape=batch, device=device)
            if self.outputs["rgb"]:
                cam[keys.RGB] = Bounded(0, 255, shape=(*batch, h, w, 3), dtype=torch.uint8, device=device)
            cam[keys.DEPTH] = Unbounded(shape=(*batch, h, w), dtype=torch.float32, device=device)
            if self.outputs["segmentation"]:
                cam[keys.SEGMENTATION] = Unbounded(shape=(*batch, h, w), dtype=torch.int32, device=device)
            cam[keys.INTRINSICS] = Unbounded(shape=(*batch, 3, 3), dtype=torch.float32, device=device)
            cam[keys.EXTRINSICS] = Unbounded(shape=(*batch, 4, 4), dtype=torch.float32, device=device)
            cams[name] = cam
        observation_spec[self.out_keys[0]] = cams
        return observation_spec

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(cameras={self.cameras}, size={self.height}x{self.width}, outputs={self.outputs}, "
                f"sitegroup={list(self.sitegroup)}, source={self.source!r})")
