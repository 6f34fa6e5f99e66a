"""Independent geometric references for the point-cloud tests (numpy, float64).

Nothing here uses clar_rl's camera maths: distances to analytic primitives and to mesh triangles,
least-squares sphere fits, and rays cast with ``mujoco.mj_ray``.
"""

from __future__ import annotations

import mujoco
import numpy as np

# Analytic primitives (box, sphere, capsule) seen by two cameras; shared by the render tests.
PRIMITIVES_XML = """
<mujoco>
  <worldbody>
    <light pos="0 0 3" dir="0 0 -1"/>
    <camera name="front" pos="0.0 -1.2 0.6" xyaxes="1 0 0 0 0.447 0.894" fovy="50"/>
    <camera name="side" pos="1.1 0.2 0.5" xyaxes="-0.2 1 0 -0.3 -0.06 1" fovy="60"/>
    <body name="box" pos="0.15 0.05 0.1" euler="0.3 -0.2 0.7">
      <geom name="box" type="box" size="0.08 0.05 0.04" rgba="1 0 0 1"/>
    </body>
    <body name="ball" pos="-0.2 0.1 0.12" >
      <geom name="ball" type="sphere" size="0.07" rgba="0 1 0 1"/>
    </body>
    <body name="pill" pos="0.0 0.3 0.15" euler="1.2 0.4 0">
      <geom name="pill" type="capsule" size="0.03 0.08" rgba="0 0 1 1"/>
    </body>
  </worldbody>
</mujoco>
"""


def box_distance(points: np.ndarray, center: np.ndarray, rot: np.ndarray, half: np.ndarray) -> np.ndarray:
    """Unsigned distance of world points (N, 3) to the surface of a box (centre, 3x3 rot, half sizes)."""
    local = (points - center) @ rot  # R^T (p - c)
    q = np.abs(local) - half
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
    inside = np.minimum(q.max(-1), 0.0)
    return np.abs(outside + inside)


def sphere_distance(points: np.ndarray, center: np.ndarray, radius: float) -> np.ndarray:
    return np.abs(np.linalg.norm(points - center, axis=-1) - radius)


def capsule_distance(points, center, rot, radius, half_length) -> np.ndarray:
    """Capsule along its local z axis."""
    local = (points - center) @ rot
    z = np.clip(local[:, 2], -half_length, half_length)
    axis_pt = np.stack([np.zeros_like(z), np.zeros_like(z), z], -1)
    return np.abs(np.linalg.norm(local - axis_pt, axis=-1) - radius)


def fit_sphere(points: np.ndarray) -> tuple[np.ndarray, float]:
    """Algebraic least-squares sphere: |p|^2 = 2 c.p + (r^2 - |c|^2)."""
    A = np.concatenate([2 * points, np.ones((len(points), 1))], axis=1)
    b = (points**2).sum(1)
    sol, *_ = np.linalg.lstsq(A, b, rcond=None)
    c = sol[:3]
    r = np.sqrt(sol[3] + c @ c)
    return c, float(r)


def point_triangle_distance(points: np.ndarray, tri: np.ndarray, chunk: int = 256) -> np.ndarray:
    """Distance from each point (P, 3) to the nearest of triangles (T, 3, 3) (Ericson, RTCD 5.1.5)."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    ab, ac = b - a, c - a
    best = np.full(len(points), np.inf)
    for s in range(0, len(points), chunk):
        p = points[s : s + chunk, None, :]  # (p, 1, 3)
        ap = p - a
        d1, d2 = (ab * ap).sum(-1), (ac * ap).sum(-1)
        bp = p - b
        d3, d4 = (ab * bp).sum(-1), (ac * bp).sum(-1)
        cp = p - c
        d5, d6 = (ab * cp).sum(-1), (ac * cp).sum(-1)
        va = d3 * d6 - d5 * d4
        vb = d5 * d2 - d1 * d6
        vc = d1 * d4 - d3 * d2
        denom = va + vb + vc
        denom = np.where(np.abs(denom) < 1e-30, 1e-30, denom)
        v = vb / denom
        w = vc / denom
        closest = a + ab * v[..., None] + ac * w[..., None]  # interior
        # vertex / edge regions, applied from the least to the most specific
        with np.errstate(divide="ignore", invalid="ignore"):
            t_bc = np.clip((d4 - d3) / ((d4 - d3) + (d5 - d6)), 0, 1)
            t_ab = np.clip(d1 / (d1 - d3), 0, 1)
            t_ac = np.clip(d2 / (d2 - d6), 0, 1)
        region_bc = (va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0)
        closest = np.where(region_bc[..., None], b + (c - b) * t_bc[..., None], closest)
        region_ac = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
        closest = np.where(region_ac[..., None], a + ac * t_ac[..., None], closest)
        region_ab = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
        closest = np.where(region_ab[..., None], a + ab * t_ab[..., None], closest)
        closest = np.where(((d6 >= 0) & (d5 <= d6))[..., None], c, closest)
        closest = np.where(((d3 >= 0) & (d4 <= d3))[..., None], b, closest)
        closest = np.where(((d1 <= 0) & (d2 <= 0))[..., None], a, closest)
        dist = np.linalg.norm(p - closest, axis=-1).min(1)
        best[s : s + chunk] = dist
    return best


def mesh_triangles_world(model: mujoco.MjModel, data: mujoco.MjData, geom_id: int) -> np.ndarray:
    """(T, 3, 3) world-frame triangles of a mesh geom at its simulated pose."""
    mid = model.geom_dataid[geom_id]
    v0, nv = model.mesh_vertadr[mid], model.mesh_vertnum[mid]
    f0, nf = model.mesh_faceadr[mid], model.mesh_facenum[mid]
    verts = model.mesh_vert[v0 : v0 + nv].astype(np.float64)
    faces = model.mesh_face[f0 : f0 + nf]
    rot = data.geom_xmat[geom_id].reshape(3, 3)
    world = verts @ rot.T + data.geom_xpos[geom_id]
    return world[faces]


def pixel_ray(model, data, camera: str, height: int, width: int, i: int, j: int):
    """Origin and unit direction (world) of the ray through pixel (row i, col j)'s centre, built from
    MuJoCo's camera pose and fovy alone."""
    cid = model.camera(camera).id
    f = 0.5 * height / np.tan(np.deg2rad(model.cam_fovy[cid]) / 2)
    d_cam = np.array([(j + 0.5 - width / 2) / f, -(i + 0.5 - height / 2) / f, -1.0])
    d_world = data.cam_xmat[cid].reshape(3, 3) @ d_cam
    return data.cam_xpos[cid].copy(), d_world / np.linalg.norm(d_world)


def _group_mask(groups) -> np.ndarray:
    mask = np.zeros(mujoco.mjNGROUP, dtype=np.uint8)
    mask[list(groups)] = 1
    return mask


def cast_ray(model, data, origin, direction, groups=(0, 1, 2)) -> tuple[float, int]:
    """Distance along the ray to the first visible geom (-1 for none) and that geom's id."""
    geom = np.zeros(1, dtype=np.int32)
    dist = mujoco.mj_ray(model, data, origin, direction, _group_mask(groups), 1, -1, geom)
    return float(dist), int(geom[0])


def camera_depth_by_mj_ray(model, data, camera: str, height: int, width: int, groups=(0, 1, 2)):
    """Depth along the camera axis (0 for a miss) and first geom id (-1) of every pixel centre's ray,
    cast with ``mujoco.mj_multiRay`` (MuJoCo's ray caster: mesh triangles count from both sides).
    Returns ``(depth (H*W,), geom (H*W,))`` in row-major pixel order."""
    cid = model.camera(camera).id
    f = 0.5 * height / np.tan(np.deg2rad(model.cam_fovy[cid]) / 2)
    jj, ii = np.meshgrid(np.arange(width), np.arange(height))
    d_cam = np.stack([(jj + 0.5 - width / 2) / f, -(ii + 0.5 - height / 2) / f, -np.ones(jj.shape)], -1).reshape(-1, 3)
    d_cam /= np.linalg.norm(d_cam, axis=1, keepdims=True)
    d_world = d_cam @ data.cam_xmat[cid].reshape(3, 3).T
    n = height * width
    geom = np.zeros(n, dtype=np.int32)
    dist = np.zeros(n)
    mujoco.mj_multiRay(
        model, data, data.cam_xpos[cid].copy(), d_world.reshape(-1).copy(), _group_mask(groups), 1, -1, geom, dist,
        None, n, mujoco.mjMAXVAL,
    )
    hit = geom >= 0
    return np.where(hit, dist * -d_cam[:, 2], 0.0), geom
