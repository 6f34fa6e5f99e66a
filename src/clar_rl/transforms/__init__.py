"""TorchRL transforms: render -> back-project -> fuse -> crop -> FPS (-> patches -> CLAR feature).

``point_cloud_transforms`` builds the whole chain as one ``Compose``, the way
``torchrl.envs.transforms.R3MTransform`` bundles its preprocessing::

    env = TransformedEnv(ParallelEnv(4, partial(make_metaworld_env, "assembly")),
                         point_cloud_transforms("assembly", CloudSpec(cameras=("corner", "corner2"))))
"""

from __future__ import annotations

import mujoco
from torchrl.envs.transforms import Compose

from clar_rl.core import keys
from clar_rl.envs import task_model
from clar_rl.transforms._cloud_spec import CloudSpec, check_cameras, check_device
from clar_rl.transforms._base import DropKeys, TensorDictTransform
from clar_rl.transforms._camera import OverrideCameraPose, model_camera_pose, model_with_fovy
from clar_rl.transforms._pointcloud import CropWorkspace, DepthToPointCloud, FarthestPointSample, FusePointClouds
from clar_rl.transforms._render import RenderRGBD
from clar_rl.transforms._rerun import RerunLogger, log_attention_maps  # rerun itself is imported on use
from clar_rl.transforms._clar import CLAREncode, PatchGroup

__all__ = [
    "check_cameras",
    "check_device",
    "CLAREncode",
    "CloudSpec",
    "CropWorkspace",
    "DepthToPointCloud",
    "DropKeys",
    "FarthestPointSample",
    "FusePointClouds",
    "log_attention_maps",
    "model_camera_pose",
    "model_with_fovy",
    "OverrideCameraPose",
    "PatchGroup",
    "point_cloud_transforms",
    "RenderRGBD",
    "RerunLogger",
    "TensorDictTransform",
]


def point_cloud_transforms(
    task: str | mujoco.MjModel,
    spec: CloudSpec,
    *,
    keep_images: bool = False,
    device: str | None = None,
    fps_backend: str = "auto",
) -> Compose:
    """The observation chain from ``render_state`` to the ``(*B, num_points, 3|6)`` world-frame cloud
    of ``spec``, for ``task`` (a MetaWorld task name: its model and crop box; or a ``MjModel``).
    ``keep_images``: keep the per-camera images and points (large); ``device``: render device
    (``None``: GPU if Warp sees one); ``fps_backend``: :func:`~clar_rl.ops.farthest_point_sample`'s.

    Moved cameras (``spec.camera_poses``): an :class:`OverrideCameraPose` writes the poses into
    ``render_state`` before the renderer, which draws a model copy with their fovy and reads
    ``render_state`` only, never a warp env's data in place.
    """
    if not isinstance(spec, CloudSpec):
        raise TypeError(f"point_cloud_transforms takes the cloud settings as one CloudSpec, e.g. "
                        f"point_cloud_transforms(task, CloudSpec(cameras=('corner',))); got {type(spec).__name__}")
    cameras = list(spec.cameras)
    task_name = task if isinstance(task, str) else None
    model, pre, source = task_model(task) if task_name else task, [], "auto"
    if spec.camera_poses:
        pre = [OverrideCameraPose(model, spec.camera_poses)]
        fovy = {name: pose[2] for name, pose in spec.camera_poses.items() if len(pose) == 3 and pose[2] is not None}
        model = model_with_fovy(model, fovy) if fovy else model
        source = "render_state"  # an in-place render would miss the override
    transforms = pre + [
        RenderRGBD(model, spec, rgb=spec.colors or keep_images, device=device, source=source),
        DepthToPointCloud(cameras, colors=spec.colors),
        FusePointClouds(cameras, colors=spec.colors),
        CropWorkspace(task=task_name, cameras=cameras, **(spec.crop or {})),
        FarthestPointSample(spec.num_points, backend=fps_backend),
    ]
    if not keep_images:
        transforms.append(DropKeys(keys.CAMERAS))
    return Compose(*transforms)
