"""clar_rl.ops: pure tensor functions (camera maths, depth views to clouds, FPS, KNN, Chamfer,
feature sampling, cloud augmentations); no TorchRL, no MuJoCo."""

from clar_rl.ops._augment import CloudAugment
from clar_rl.ops._camera import (
    CameraOffset,
    CameraRandomization,
    camera_extrinsics,
    depth_to_points,
    fovy_intrinsics,
    look_at,
    orbit_camera,
    orbit_poses,
    project_points,
    world_to_camera,
)
from clar_rl.ops._cloud import back_project, check_box, compact_valid, crop, depth_to_cloud, fuse, sample
from clar_rl.ops._fps import FPS_BACKENDS, check_num_points, farthest_point_sample, fpsample_available, triton_available
from clar_rl.ops._knn import chamfer_l2, knn_indices
from clar_rl.ops._patches import group_patches, patch_indices, patches_from_indices
from clar_rl.ops._sampling import bilinear_sample, pixels_to_grid

__all__ = [
    "back_project",
    "crop",
    "fuse",
    "sample",
    "bilinear_sample",
    "camera_extrinsics",
    "CameraOffset",
    "CameraRandomization",
    "chamfer_l2",
    "check_box",
    "check_num_points",
    "CloudAugment",
    "compact_valid",
    "depth_to_cloud",
    "depth_to_points",
    "farthest_point_sample",
    "fovy_intrinsics",
    "FPS_BACKENDS",
    "fpsample_available",
    "group_patches",
    "knn_indices",
    "look_at",
    "orbit_camera",
    "orbit_poses",
    "patch_indices",
    "patches_from_indices",
    "pixels_to_grid",
    "project_points",
    "triton_available",
    "world_to_camera",
]
