"""Pinhole camera maths in MuJoCo's conventions (pure torch).

Conventions (see ``docs/CONTRACTS.md``):

* Camera frame = MuJoCo's: the camera looks along -z, +x is right, +y is up.
* Image: u = column (right), v = row (down); pixel (i, j) has its centre at (u, v) = (j + 0.5, i + 0.5).
* Depth = metric distance along the camera axis (positive in front), 0 = miss.
* Extrinsics are camera-to-world 4x4 matrices: ``p_world = R @ p_cam + t``.

Leading batch dimensions ``(...)`` broadcast; outputs keep the inputs' device and promoted dtype.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from clar_rl.core import check_fields, check_int, check_number, plain

# nearer points (metres) are projected at this depth so that uv stays finite
_MIN_PROJECTION_DEPTH = 1e-6


def fovy_intrinsics(
    fovy_deg: float | Tensor,
    height: int,
    width: int,
    *,
    dtype: torch.dtype = torch.float32,
) -> Tensor:
    """Pinhole intrinsics of a MuJoCo camera: ``fovy_deg`` (...,) degrees, image size in pixels ->
    K (..., 3, 3) with fx = fy = (H/2) / tan(fovy/2), cx = W/2, cy = H/2 (device: ``fovy_deg``'s)."""
    device = fovy_deg.device if isinstance(fovy_deg, Tensor) else None
    # f in float64, rounded once: float32 K matches MuJoCo's own float64 maths
    fovy = torch.as_tensor(fovy_deg, device=device).to(torch.float64)
    f = ((height / 2.0) / torch.tan(fovy * (math.pi / 360.0))).to(dtype)
    K = torch.zeros(*fovy.shape, 3, 3, device=device, dtype=dtype)
    K[..., 0, 0] = f
    K[..., 1, 1] = f
    K[..., 0, 2] = width / 2.0
    K[..., 1, 2] = height / 2.0
    K[..., 2, 2] = 1.0
    return K


def camera_extrinsics(cam_xpos: Tensor, cam_xmat: Tensor) -> Tensor:
    """Camera-to-world (..., 4, 4) from MuJoCo's ``cam_xpos`` (..., 3) world metres and ``cam_xmat``
    (..., 3, 3) or (..., 9) row-major (columns: the camera's axes in world coordinates)."""
    if cam_xmat.shape[-1] == 9:
        cam_xmat = cam_xmat.reshape(*cam_xmat.shape[:-1], 3, 3)
    if cam_xmat.shape[-2:] != (3, 3):
        raise ValueError(f"cam_xmat must be (..., 3, 3) or (..., 9), got {tuple(cam_xmat.shape)}")
    if cam_xpos.shape[-1] != 3:
        raise ValueError(f"cam_xpos must be (..., 3), got {tuple(cam_xpos.shape)}")
    dtype = torch.promote_types(cam_xpos.dtype, cam_xmat.dtype)
    batch = torch.broadcast_shapes(cam_xpos.shape[:-1], cam_xmat.shape[:-2])
    T = torch.zeros(*batch, 4, 4, device=cam_xmat.device, dtype=dtype)
    T[..., :3, :3] = cam_xmat
    T[..., :3, 3] = cam_xpos
    T[..., 3, 3] = 1.0
    return T


def world_to_camera(points: Tensor, extrinsics: Tensor) -> Tensor:
    """World points (..., N, 3) -> camera frame (..., N, 3) metres: ``p_cam = R^T (p_world - t)``
    (the rotation of a rigid camera-to-world (..., 4, 4) is orthonormal)."""
    return (points - extrinsics[..., :3, 3].unsqueeze(-2)) @ extrinsics[..., :3, :3]


def check_camera_inputs(depth: Tensor | None, intrinsics: Tensor, extrinsics: Tensor) -> None:
    """Refuse inputs that would give silently wrong points: an integer depth (sensor units), a
    projection matrix for K (its entries do not sit where K's do)."""
    if depth is not None and not torch.is_floating_point(depth):
        raise TypeError(
            f"depth must be floating-point metres along the camera axis, got dtype {depth.dtype}; an "
            "integer depth image is in sensor units (millimetres for most RGB-D cameras): convert it "
            "first, e.g. depth.float() / 1000 for millimetres"
        )
    if intrinsics.dim() < 2 or intrinsics.shape[-2:] != (3, 3):
        raise ValueError(
            f"intrinsics must be (..., 3, 3) pinhole K in pixels, got shape {tuple(intrinsics.shape)}; "
            "from a 3x4 or 4x4 projection matrix P = K [R | t] pass its K (for P = [K | 0], P[..., :3, :3])"
        )
    if extrinsics.dim() < 2 or extrinsics.shape[-2:] != (4, 4):
        raise ValueError(f"extrinsics must be (..., 4, 4) camera-to-world, got shape {tuple(extrinsics.shape)}")


def depth_to_points(
    depth: Tensor,
    intrinsics: Tensor,
    extrinsics: Tensor,
    *,
    max_depth: float | None = None,
) -> tuple[Tensor, Tensor]:
    """Back-project depth images (..., H, W), metres along the camera axis (0 = miss), through
    pinhole K (..., 3, 3) in pixels (no skew: MuJoCo cameras have none) and camera-to-world
    extrinsics (..., 4, 4) -> points (..., H*W, 3) world metres in row-major pixel order, exactly 0
    where invalid, and valid (..., H*W) bool: depth finite, > 0 and <= ``max_depth`` metres if given.
    """
    check_camera_inputs(depth, intrinsics, extrinsics)
    H, W = depth.shape[-2:]
    dtype = torch.promote_types(torch.promote_types(depth.dtype, intrinsics.dtype), extrinsics.dtype)
    d = depth.reshape(*depth.shape[:-2], H * W).to(dtype)
    valid = torch.isfinite(d) & (d > 0)
    if max_depth is not None:
        valid &= d <= max_depth
    # zero invalid depths first: NaN/inf never reach the output or the gradient
    d = torch.where(valid, d, torch.zeros((), device=d.device, dtype=dtype))
    rows, cols = (torch.arange(n, device=depth.device, dtype=dtype) + 0.5 for n in (H, W))
    v, u = (c.reshape(-1) for c in torch.meshgrid(rows, cols, indexing="ij"))
    fx, fy, cx, cy = _pinhole(intrinsics.to(dtype))
    points_cam = torch.stack(torch.broadcast_tensors((u - cx) * d / fx, -(v - cy) * d / fy, -d), dim=-1)
    E = extrinsics.to(dtype)
    points = points_cam @ E[..., :3, :3].transpose(-1, -2) + E[..., :3, 3].unsqueeze(-2)
    points = torch.where(valid.unsqueeze(-1), points, torch.zeros((), device=d.device, dtype=dtype))
    if valid.shape != points.shape[:-1]:  # intrinsics/extrinsics carried extra batch dims
        valid = valid.expand(points.shape[:-1]).clone()
    return points, valid


def project_points(points: Tensor, intrinsics: Tensor, extrinsics: Tensor) -> tuple[Tensor, Tensor]:
    """Project world points (..., N, 3) metres into a camera (intrinsics (..., 3, 3), extrinsics
    (..., 4, 4) camera-to-world) -> uv (..., N, 2) pixels (u right, v down, centres at +0.5; finite
    also behind the camera: mask with ``depth > 0``), depth (..., N) metres along the camera axis."""
    check_camera_inputs(None, intrinsics, extrinsics)
    dtype = torch.promote_types(torch.promote_types(points.dtype, intrinsics.dtype), extrinsics.dtype)
    p = world_to_camera(points.to(dtype), extrinsics.to(dtype))
    depth = -p[..., 2]
    d = depth.clamp_min(_MIN_PROJECTION_DEPTH)
    fx, fy, cx, cy = _pinhole(intrinsics.to(dtype))
    return torch.stack((fx * p[..., 0] / d + cx, -fy * p[..., 1] / d + cy), dim=-1), depth


def _pinhole(K: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """fx, fy, cx, cy (..., 1) of K (..., 3, 3), to broadcast over a trailing point axis."""
    return K[..., 0, 0, None], K[..., 1, 1, None], K[..., 0, 2, None], K[..., 1, 2, None]


def look_at(eye: Tensor, target: Tensor, up: Sequence[float] = (0.0, 0.0, 1.0)) -> Tensor:
    """World-from-camera rotation (MuJoCo's ``cam_xmat``, (..., 3, 3), det +1) of cameras at ``eye``
    (..., 3) looking at ``target`` (..., 3), world metres, with world ``up`` up in the image.
    Raises ValueError where the view direction is parallel to ``up``."""
    eye, target = torch.broadcast_tensors(eye, target)
    forward = target - eye
    forward = forward / forward.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    up_t = torch.as_tensor(up, dtype=eye.dtype, device=eye.device).expand_as(forward)
    right = torch.linalg.cross(forward, up_t, dim=-1)
    norm = right.norm(dim=-1, keepdim=True)
    if bool((norm < 1e-6).any()):
        raise ValueError("look_at: view direction parallel to 'up'; the camera roll is undefined")
    right = right / norm
    cam_up = torch.linalg.cross(right, forward, dim=-1)
    # columns x = right, y = up, z = -forward: x cross y = right x (right x f) = -f = z (right-handed)
    return torch.stack((right, cam_up, -forward), dim=-1)


@dataclass(frozen=True)
class CameraOffset:
    """A camera moved about a target relative to a base camera (all zero / one: the base camera).

    Attributes:
        azimuth_deg: rotation about the vertical axis through the target (degrees, counter-clockwise
            seen from above).
        elevation_deg: change of the elevation angle (degrees; the result inside (-90, 90)).
        distance_scale: camera-target distance as a multiple of the base camera's (> 0).
        fovy_deg: change of the vertical field of view (degrees; the result in (0, 180)).
    """

    azimuth_deg: float = 0.0
    elevation_deg: float = 0.0
    distance_scale: float = 1.0
    fovy_deg: float = 0.0

    def __post_init__(self) -> None:
        for name in ("azimuth_deg", "elevation_deg", "fovy_deg"):
            check_number(f"CameraOffset.{name}", getattr(self, name))
        check_number("CameraOffset.distance_scale", self.distance_scale, low=0, low_open=True)

    @property
    def label(self) -> str:
        """Short stable name, e.g. ``az+30_el+0_d1_fov+0`` (file names, table rows)."""
        return (f"az{self.azimuth_deg:+g}_el{self.elevation_deg:+g}_d{self.distance_scale:g}"
                f"_fov{self.fovy_deg:+g}")


def orbit_poses(
    base_xpos: Tensor,
    base_xmat: Tensor,
    target: Tensor,
    azimuth_deg: Tensor,
    elevation_deg: Tensor,
    distance_scale: Tensor,
) -> tuple[Tensor, Tensor]:
    """:func:`orbit_camera` for many offsets (...,) at once (as :class:`CameraOffset`'s fields) ->
    xpos (..., 3), xmat (..., 3, 3). Raises ValueError where a moved elevation leaves (-90, 90)."""
    base_xmat = base_xmat.reshape(3, 3)
    dtype = torch.promote_types(torch.promote_types(base_xpos.dtype, base_xmat.dtype), target.dtype)
    base_xpos, base_xmat, target = base_xpos.to(dtype), base_xmat.to(dtype), target.to(dtype)
    d_az, d_el, scale = (torch.as_tensor(v, dtype=dtype, device=target.device) for v in
                         (azimuth_deg, elevation_deg, distance_scale))
    d_az, d_el, scale = torch.broadcast_tensors(d_az, d_el, scale)
    # the base camera about the target: base_xpos = target + r (cos el cos az, cos el sin az, sin el)
    d = base_xpos - target
    r = d.norm(dim=-1)
    az = torch.atan2(d[..., 1], d[..., 0])
    el = torch.asin((d[..., 2] / r.clamp_min(1e-12)).clamp(-1.0, 1.0))
    el_new = el + torch.deg2rad(d_el)
    bad = ~((el_new > -math.pi / 2) & (el_new < math.pi / 2))
    if bool(bad.any()):
        worst = float(d_el[bad].flatten()[0])
        raise ValueError(
            f"elevation {math.degrees(float(el)):.1f} + {worst} deg leaves (-90, 90): "
            "the camera would pass over the pole; use a smaller elevation offset"
        )
    az_new = az + torch.deg2rad(d_az)
    r_new = r * scale
    direction = torch.stack((torch.cos(el_new) * torch.cos(az_new), torch.cos(el_new) * torch.sin(az_new),
                             torch.sin(el_new)), dim=-1)
    xpos = target + r_new[..., None] * direction
    # the base camera's rotation in its look-at frame (identity for a roll-free camera aimed at target)
    relative = look_at(base_xpos, target).transpose(-1, -2) @ base_xmat
    xmat = look_at(xpos, target.expand_as(xpos)) @ relative
    return xpos, xmat


def orbit_camera(
    base_xpos: Tensor,
    base_xmat: Tensor,
    target: Tensor,
    offset: CameraOffset,
    base_fovy: float,
) -> tuple[Tensor, Tensor, float]:
    """A camera moved by ``offset`` about ``target`` (3,) world metres from a base camera (``xpos``
    (3,), ``xmat`` (3, 3) or (9,), fovy degrees) -> MuJoCo's xpos (3,), xmat (3, 3) (the inputs'
    promoted dtype) and fovy degrees; its rotation relative to its own :func:`look_at` frame is kept
    (a roll or an off-target aim stays). Raises ValueError where the elevation leaves (-90, 90) or
    the fovy (0, 180)."""
    fovy = float(base_fovy) + offset.fovy_deg
    xpos, xmat = orbit_poses(base_xpos, base_xmat, target, torch.tensor(float(offset.azimuth_deg)),
                             torch.tensor(float(offset.elevation_deg)), torch.tensor(float(offset.distance_scale)))
    if not 0.0 < fovy < 180.0:
        raise ValueError(f"fovy {base_fovy} + {offset.fovy_deg} deg leaves (0, 180)")
    return xpos, xmat, fovy


def _check_range(name: str, value, *, positive: bool = False) -> tuple[float, float]:
    ok = (isinstance(value, Sequence) and not isinstance(value, str) and len(value) == 2
          and all(not isinstance(v, bool) and isinstance(v, (int, float)) and math.isfinite(v) for v in value))
    if not ok or value[0] > value[1] or (positive and value[0] <= 0):
        need = "0 < low <= high" if positive else "low <= high"
        raise ValueError(f"camera_randomization.{name} must be [low, high] with {need}, got {value!r}")
    return float(value[0]), float(value[1])


@dataclass(frozen=True)
class CameraRandomization:
    """Cameras orbited about a target by :class:`CameraOffset` offsets drawn uniformly from ranges,
    per episode or per step, one draw per camera (no fovy: a renderer draws one per camera). Draws
    depend on ``seed`` and the episode's seed only.

    Attributes:
        azimuth_deg, elevation_deg, distance_scale: ``(low, high)`` ranges (all zero / one: the base camera).
        per: ``"episode"`` (one camera per episode) or ``"step"`` (a new camera every step).
        seed: the draws' seed (>= 0).
    """

    azimuth_deg: tuple[float, float] = (0.0, 0.0)
    elevation_deg: tuple[float, float] = (0.0, 0.0)
    distance_scale: tuple[float, float] = (1.0, 1.0)
    per: str = "episode"
    seed: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "azimuth_deg", _check_range("azimuth_deg", self.azimuth_deg))
        el = _check_range("elevation_deg", self.elevation_deg)
        if not -180.0 < el[0] <= el[1] < 180.0:
            raise ValueError(f"camera_randomization.elevation_deg must lie in (-180, 180), got {list(el)}")
        object.__setattr__(self, "elevation_deg", el)
        object.__setattr__(self, "distance_scale", _check_range("distance_scale", self.distance_scale, positive=True))
        if self.per not in ("episode", "step"):
            raise ValueError(f"camera_randomization.per must be one of episode, step, got {self.per!r}")
        check_int("camera_randomization.seed", self.seed, low=0)

    @classmethod
    def from_any(cls, value) -> "CameraRandomization | None":
        """``None`` (no randomisation), a mapping of the fields (a config file's), or an instance."""
        if value is None or isinstance(value, cls):
            return value
        return cls(**check_fields("", value, [f.name for f in dataclasses.fields(cls)], "camera_randomization"))

    def to_dict(self) -> dict:
        """JSON-ready fields (ranges as lists)."""
        return plain(self)

    def draw(self, episode_seed: int, steps: int, num_cameras: int) -> Tensor:
        """The offsets of one episode: ``(steps, num_cameras, 3)`` float64 columns (azimuth_deg,
        elevation_deg, distance_scale), constant over the steps with ``per="episode"``."""
        g = torch.Generator().manual_seed(self.seed * 1_000_003 + int(episode_seed))
        n = steps if self.per == "step" else 1
        u = torch.rand(n, num_cameras, 3, generator=g, dtype=torch.float64)
        low, high = torch.tensor([self.azimuth_deg, self.elevation_deg, self.distance_scale], dtype=torch.float64).T
        return (low + u * (high - low)).expand(steps, num_cameras, 3).clone()
