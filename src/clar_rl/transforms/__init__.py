"""TorchRL transforms: render -> back-project -> fuse -> crop -> FPS (-> patches -> CLAR feature).

``point_cloud_transforms`` builds the whole chain as one ``Compose``, the way
``torchrl.envs.transforms.R3MTransform`` bundles its preprocessing::

    env = TransformedEnv(ParallelEnv(4, partial(make_metaworld_env, "assembly")),
                         point_cloud_transforms("assembly", cameras=["corner", "corner2"]))
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import mujoco
from torchrl.envs.transforms import Compose

from clar_rl.core import keys
from clar_rl.transforms.cloud_spec import CloudSpec
from clar_rl.transforms._base import DropKeys, TensorDictTransform
from clar_rl.transforms.camera import OverrideCameraPose, model_camera_pose, model_with_fovy
from clar_rl.envs.tasks import TASK_WORKSPACES, WORKSPACE_DEFAULT, workspace_for_task
from clar_rl.transforms.pointcloud import CropWorkspace, DepthToPointCloud, FarthestPointSample, FusePointClouds
from clar_rl.transforms.render import RenderRGBD

__all__ = [
    "RenderRGBD",
    "OverrideCameraPose",
    "model_camera_pose",
    "model_with_fovy",
    "DropKeys",
    "TensorDictTransform",
    "DepthToPointCloud",
    "FusePointClouds",
    "CropWorkspace",
    "FarthestPointSample",
    "RerunLogger",
    "PatchGroup",
    "CLAREncode",
    "point_cloud_transforms",
    "workspace_for_task",
    "WORKSPACE_DEFAULT",
    "TASK_WORKSPACES",
]


def __getattr__(name):
    # rerun is optional: import the logger (and rerun) only when asked for
    if name == "RerunLogger":
        from clar_rl.transforms.rerun_logger import RerunLogger

        return RerunLogger
    raise AttributeError(name)


from clar_rl.transforms.clar import CLAREncode, PatchGroup  # noqa: E402


def point_cloud_transforms(
    task: str | mujoco.MjModel,
    cameras: str | Sequence[str] | CloudSpec | None = None,
    *,
    cloud: CloudSpec | None = None,
    height: int | None = None,
    width: int | None = None,
    num_points: int | None = None,
    colors: bool | None = None,
    crop: dict | None = None,
    keep_images: bool = False,
    device: str | None = None,
    fps_backend: str = "auto",
    sitegroup: Sequence[int] | None = None,
    camera_poses: Mapping[str, tuple] | None = None,
) -> Compose:
    """The observation chain from ``render_state`` to a ``(*B, num_points, 3|6)`` world-frame cloud.

    Args:
        task: MetaWorld task name (its model and default crop box are used) or a ``MjModel``.
        cloud: the cloud settings as one :class:`~clar_rl.transforms.cloud_spec.CloudSpec` (cameras, size,
            points, crop, colours, sites, moved cameras). Or, instead, the settings one by one:
            ``cameras``, ``height``, ``width``, ``num_points``, ``colors``, ``crop``, ``sitegroup``,
            ``camera_poses`` (unset: the spec's defaults: ``("corner",)``, 128 x 128 px, 1024
            points, no colours, the task's crop box, MuJoCo's site groups ``(1, 1, 1, 0, 0, 0)``).
            Passing both is an error.
        keep_images: keep the per-camera images and points in the output (large); by default only
            the cloud (and ``render_state``) stay.
        device: render device (``None``: GPU if Warp sees one).
        fps_backend: backend of :func:`clar_rl.ops.fps.farthest_point_sample`.

    Moved cameras (``camera_poses``, ``{camera: (xpos (3,), xmat (3, 3), fovy degrees or None)}``,
    e.g. from :func:`clar_rl.ops.camera.orbit_camera`): an :class:`OverrideCameraPose` before the
    renderer writes the pose into every ``render_state``, and the renderer draws a model copy with
    that fovy. The renderer then reads ``render_state`` only (``source="render_state"``), never a
    warp env's data in place.
    """
    if isinstance(cameras, CloudSpec) and cloud is None:  # point_cloud_transforms(task, spec)
        cloud, cameras = cameras, None
    cloud = CloudSpec.resolve(cloud, "point_cloud_transforms", cameras=cameras, height=height, width=width,
                              num_points=num_points, colors=colors, crop=crop, sitegroup=sitegroup,
                              camera_poses=camera_poses)
    cameras = list(cloud.cameras)
    task_name = task if isinstance(task, str) else None
    model, pre, source = task, [], "auto"
    if cloud.camera_poses:
        from clar_rl.envs import task_model

        model = task_model(task) if isinstance(task, str) else task
        pre = [OverrideCameraPose(model, cloud.camera_poses)]
        fovy = {name: pose[2] for name, pose in cloud.camera_poses.items() if len(pose) == 3 and pose[2] is not None}
        model = model_with_fovy(model, fovy) if fovy else model
        source = "render_state"  # the override lives in render_state: an in-place render would miss it
    transforms = pre + [
        RenderRGBD(model, cameras, cloud.height, cloud.width, rgb=cloud.colors or keep_images, depth=True,
                   device=device, sitegroup=cloud.sitegroup, source=source),
        DepthToPointCloud(cameras, colors=cloud.colors),
        FusePointClouds(cameras, colors=cloud.colors),
        CropWorkspace(task=task_name, cameras=cameras, **(cloud.crop or {})),
        FarthestPointSample(cloud.num_points, backend=fps_backend),
    ]
    if not keep_images:
        transforms.append(DropKeys(keys.CAMERAS))
    return Compose(*transforms)
