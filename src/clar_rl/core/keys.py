"""Tensordict key names: the one module that defines them.

Per-camera data is nested under ``("cameras", <camera name>, <field>)``::

    ("cameras", "corner", "rgb")         (*B, H, W, 3) uint8
    ("cameras", "corner", "depth")       (*B, H, W) float32 metres along the camera axis, 0 = miss
    ("cameras", "corner", "segmentation")(*B, H, W) int32 geom id, ngeom + site id for a site, -1 = miss
    ("cameras", "corner", "intrinsics")  (*B, 3, 3) float32 pinhole K (u right, v down, pixel centres at +0.5)
    ("cameras", "corner", "extrinsics")  (*B, 4, 4) float32 camera-to-world (MuJoCo camera frame: -z forward, +x right, +y up)
    ("cameras", "corner", "points")      (*B, H*W, 3) float32 world metres
    ("cameras", "corner", "colors")      (*B, H*W, 3) float32 in [0, 1]
    ("cameras", "corner", "valid")       (*B, H*W) bool, False where the pixel has no surface

The simulator state that a renderer needs (written by the envs, read by ``RenderRGBD``) is nested
under ``"render_state"``.
"""

CAMERAS = "cameras"
RGB = "rgb"
DEPTH = "depth"
SEGMENTATION = "segmentation"
INTRINSICS = "intrinsics"
EXTRINSICS = "extrinsics"
POINTS = "points"
COLORS = "colors"
VALID = "valid"

# fused / cropped / sampled cloud
POINT_CLOUD = "point_cloud"  # (*B, N, 3) or (*B, N, 6) world metres (+ rgb in [0, 1])
POINT_CLOUD_VALID = "point_cloud_valid"  # (*B, N) bool, before fixed-size sampling
POINT_CLOUD_NUM_VALID = "point_cloud_num_valid"  # (*B,) int64: distinct valid points the sample drew from
POINT_CLOUD_COLORS = "point_cloud_colors"  # (*B, N, 3) float32 rgb in [0, 1] (pre-training samples)

# robot / task
STATE = "state"  # (*B, 39) MetaWorld observation vector
ROBOT_STATE = "robot_state"  # (*B, 4) hand xyz + clip(finger gap / 0.1, 0, 1)
SUCCESS = "success"  # (*B, 1) bool
TASK_ID = "task_id"

# simulator state for rendering: world-frame poses copied from MjData
RENDER_STATE = "render_state"
GEOM_XPOS = "geom_xpos"  # (*B, ngeom, 3)
GEOM_XMAT = "geom_xmat"  # (*B, ngeom, 3, 3)
CAM_XPOS = "cam_xpos"  # (*B, ncam, 3)
CAM_XMAT = "cam_xmat"  # (*B, ncam, 3, 3)
LIGHT_XPOS = "light_xpos"  # (*B, nlight, 3)
LIGHT_XDIR = "light_xdir"  # (*B, nlight, 3)
SITE_XPOS = "site_xpos"  # (*B, nsite, 3): sites are drawn like MuJoCo's renderer does (clar_rl.envs.sites)
SITE_XMAT = "site_xmat"  # (*B, nsite, 3, 3)

# CLAR
PATCHES = "patches"  # (*B, G, K, 3) centre-relative
PATCH_CENTERS = "patch_centers"  # (*B, G, 3) world metres
FEATURE = "feature"  # (*B, D)
PATCH_TOKENS = "patch_tokens"  # (*B, G, D)
PATCH_CENTER_INDEX = "patch_center_index"  # (*B, G) int16/int32/int64 FPS centre indices into the cloud's N
PATCH_INDEX = "patch_index"  # (*B, G, K) int16/int32/int64 KNN patch indices into the cloud's N

# multi-view pre-training samples
VIEWS = "views"  # nested: rgb (*B, V, H, W, 3) uint8, depth (*B, V, H, W), intrinsics (*B, V, 3, 3), extrinsics (*B, V, 4, 4)
IMAGE_FEATURE = "image_feature"
IMAGE_FEATURE_MAP = "image_feature_map"  # (*B, V, C, h, w) teacher feature map of each view
IMAGE_UV_SCALE = "image_uv_scale"  # (*B, V, 2) teacher-map pixels per image pixel, (u, v) order
TEXT_FEATURE = "text_feature"
