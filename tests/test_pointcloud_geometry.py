"""Geometry of rendered clouds against independent references (analytic surfaces, mesh triangles,
mujoco.mj_ray, least-squares sphere fits). All on the CPU through Warp's cpu device."""

from __future__ import annotations

import functools

import mujoco
import numpy as np
import pytest
import torch

from clar_rl.core import keys
from clar_rl.envs import apply_metaworld_patch
from clar_rl.envs import IMAGE_KINDS, WarpScene, render_state_from_data
from clar_rl.envs.sites import NO_SITES  # these tests check geoms against mj_ray, which never hits a site
from clar_rl.ops import depth_to_points, project_points

from geometry_refs import (
    PRIMITIVES_XML,
    box_distance,
    camera_depth_by_mj_ray,
    capsule_distance,
    cast_ray,
    fit_sphere,
    mesh_triangles_world,
    pixel_ray,
    point_triangle_distance,
    sphere_distance,
)

H = W = 128


def _cloud(out, cam):
    c = out[cam]
    pts, valid = depth_to_points(c[keys.DEPTH][None], c[keys.INTRINSICS][None], c[keys.EXTRINSICS][None])
    return pts[0].double().numpy(), valid[0].numpy(), c[keys.SEGMENTATION].reshape(-1).numpy()


@functools.lru_cache(maxsize=None)
def _metaworld(task: str, seed: int):
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE as envs

    apply_metaworld_patch()
    env = envs[f"{task}-v3-goal-observable"](seed=seed)
    env.reset()
    return env


@pytest.fixture(scope="module")
def primitives():
    model = mujoco.MjModel.from_xml_string(PRIMITIVES_XML)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    scene = WarpScene(model, ["front", "side"], H, W, images=IMAGE_KINDS, device="cpu", sitegroup=NO_SITES)
    return model, data, scene.render(render_state_from_data(data))


@pytest.mark.parametrize("cam", ["front", "side"])
def test_primitive_points_lie_on_their_surfaces(primitives, cam):
    model, data, out = primitives
    pts, valid, seg = _cloud(out, cam)
    checked = 0
    for name in ["box", "ball", "pill"]:
        g = model.geom(name).id
        sel = valid & (seg == g)
        assert sel.sum() > 30, f"{name} barely visible from {cam}"
        p = pts[sel]
        rot = data.geom_xmat[g].reshape(3, 3)
        if name == "box":
            d = box_distance(p, data.geom_xpos[g], rot, model.geom_size[g])
        elif name == "ball":
            d = sphere_distance(p, data.geom_xpos[g], model.geom_size[g, 0])
        else:
            d = capsule_distance(p, data.geom_xpos[g], rot, model.geom_size[g, 0], model.geom_size[g, 1])
        assert d.max() < 2e-3, f"{name} from {cam}: max surface distance {d.max() * 1e3:.3f} mm"
        checked += sel.sum()
    assert checked > 300


def test_points_reproject_to_their_pixels(primitives):
    _, _, out = primitives
    c = out["front"]
    pts, valid, _ = _cloud(out, "front")
    idx = np.nonzero(valid)[0]
    uv, z = project_points(torch.from_numpy(pts[idx])[None], c[keys.INTRINSICS][None].double(), c[keys.EXTRINSICS][None].double())
    expected = np.stack([idx % W + 0.5, idx // W + 0.5], -1)
    assert np.abs(uv[0].numpy() - expected).max() < 1e-4
    assert np.allclose(z[0].numpy(), c[keys.DEPTH].reshape(-1).numpy()[idx], atol=1e-5)


@pytest.mark.parametrize("cam", ["corner", "corner2"])
def test_depth_pixels_agree_with_mj_ray(cam):
    env = _metaworld("assembly", 0)
    model, data = env.model, env.data
    out = WarpScene(model, [cam], H, W, device="cpu", sitegroup=NO_SITES).render(render_state_from_data(data))
    pts, valid = _cloud_noseg(out, cam)
    rng = np.random.default_rng(0)
    errs, agree = [], 0
    pixels = rng.choice(H * W, 300, replace=False)
    for k in pixels:
        i, j = divmod(int(k), W)
        origin, direction = pixel_ray(model, data, cam, H, W, i, j)
        dist, _ = cast_ray(model, data, origin, direction)
        hit = dist >= 0
        agree += hit == bool(valid[k])
        if hit and valid[k]:
            errs.append(np.linalg.norm(origin + dist * direction - pts[k]))
    assert agree / len(pixels) >= 0.99
    assert len(errs) > 100
    errs = np.asarray(errs)
    # float32 rays can graze the other side of a silhouette edge: allow a few such pixels
    assert np.median(errs) < 1e-5, np.median(errs)
    assert (errs < 1e-3).mean() >= 0.99, np.sort(errs)[-5:]


@pytest.mark.parametrize("cam", ["topview", "corner3"])
def test_open_arm_shells_are_solid_like_mj_ray(cam):
    """The Sawyer's arm, pedestal and head meshes are open shells: with back-face culling a camera
    saw through them to the table or floor (67 topview, 33 corner3 pixels at reach's reset). Every
    pixel whose mj_ray (both faces count) first hits a robot mesh must render that mesh at mj_ray's
    depth, not something behind it."""
    env = _metaworld("reach", 0)
    model, data = env.model, env.data
    out = WarpScene(model, [cam], H, W, images=("depth", "segmentation"), device="cpu", sitegroup=NO_SITES).render(
        render_state_from_data(data))
    depth = out[cam][keys.DEPTH].reshape(-1).double().numpy()
    ref_depth, ref_geom = camera_depth_by_mj_ray(model, data, cam, H, W)
    g = np.maximum(ref_geom, 0)
    robot_mesh = (model.body_rootid[model.geom_bodyid[g]] == model.body("base").id) & (
        model.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH
    )
    on_robot = (ref_geom >= 0) & robot_mesh
    assert on_robot.sum() > 300, f"robot meshes barely visible from {cam}"
    behind = on_robot & (depth > ref_depth + 0.01)  # rendered something more than 1 cm behind the mesh
    assert behind.sum() == 0, f"{cam}: {behind.sum()} pixels see through the robot's meshes"
    close = np.abs(depth[on_robot] - ref_depth[on_robot]) < 1e-3
    assert close.mean() > 0.99, close.mean()


def _cloud_noseg(out, cam):
    c = out[cam]
    pts, valid = depth_to_points(c[keys.DEPTH][None], c[keys.INTRINSICS][None], c[keys.EXTRINSICS][None])
    return pts[0].double().numpy(), valid[0].numpy()


def test_sphere_in_metaworld_scene_seen_alike_from_two_cameras():
    """A sphere added to a MetaWorld scene: spheres fitted to each camera's points agree with each
    other and with the true centre within 2 mm."""
    env = _metaworld("reach", 0)
    spec = mujoco.MjSpec.from_file(env.model_name)
    true_center = np.array([-0.15, 0.8, 0.06])
    body = spec.worldbody.add_body(name="probe", pos=true_center)
    body.add_geom(name="probe", type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.06, 0, 0], rgba=[1, 0, 1, 1])
    model = spec.compile()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    gid = model.geom("probe").id
    out = WarpScene(model, ["corner", "corner2", "corner3"], H, W, images=IMAGE_KINDS, device="cpu",
                    sitegroup=NO_SITES).render(
        render_state_from_data(data)
    )
    centers = {}
    for cam in ["corner", "corner2", "corner3"]:
        pts, valid, seg = _cloud(out, cam)
        p = pts[valid & (seg == gid)]
        assert len(p) >= 20, f"probe sphere barely visible from {cam}"
        c, r = fit_sphere(p)
        assert abs(r - 0.06) < 2e-3
        centers[cam] = c
        assert np.linalg.norm(c - true_center) < 2e-3, (cam, c)
    cams = list(centers)
    for a in range(len(cams)):
        for b in range(a + 1, len(cams)):
            assert np.linalg.norm(centers[cams[a]] - centers[cams[b]]) < 2e-3


def _mesh_points_near_surface(env, cams, tol=3e-3, min_points=20):
    model, data = env.model, env.data
    out = WarpScene(model, cams, H, W, images=IMAGE_KINDS, device="cpu", sitegroup=NO_SITES).render(
        render_state_from_data(data))
    n_checked = 0
    for cam in cams:
        pts, valid, seg = _cloud(out, cam)
        for g in np.unique(seg[valid]):
            if g < 0 or model.geom_type[g] != mujoco.mjtGeom.mjGEOM_MESH:
                continue
            p = pts[valid & (seg == g)]
            if len(p) < min_points:
                continue
            d = point_triangle_distance(p, mesh_triangles_world(model, data, int(g)))
            assert d.max() < tol, f"{cam}: geom {g} ({model.body(model.geom_bodyid[g]).name}) max {d.max() * 1e3:.2f} mm"
            n_checked += len(p)
    return n_checked


def test_mesh_object_points_lie_on_the_mesh_at_its_simulated_pose():
    env = _metaworld("assembly", 0)
    assert _mesh_points_near_surface(env, ["corner", "corner2"]) > 2000


def test_fixture_moved_at_reset_is_drawn_where_the_simulator_puts_it():
    """shelf-place moves its shelf by editing ``model.body_pos`` at reset: the cloud must follow."""
    shelf_positions = []
    for seed in (1, 2):
        env = _metaworld("shelf-place", seed)
        shelf = env.model.body("shelf").id
        shelf_positions.append(env.data.xpos[shelf].copy())
        model, data = env.model, env.data
        out = WarpScene(model, ["corner"], H, W, images=IMAGE_KINDS, device="cpu", sitegroup=NO_SITES).render(
            render_state_from_data(data))
        pts, valid, seg = _cloud(out, "corner")
        shelf_geoms = [
            g for g in range(model.ngeom) if model.body_rootid[model.geom_bodyid[g]] == shelf and model.geom_group[g] <= 2
        ]
        sel = valid & np.isin(seg, shelf_geoms)
        assert sel.sum() > 50
        for g in shelf_geoms:
            p = pts[valid & (seg == g)]
            if len(p) == 0:
                continue
            if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH:
                d = point_triangle_distance(p, mesh_triangles_world(model, data, g))
            else:
                d = box_distance(p, data.geom_xpos[g], data.geom_xmat[g].reshape(3, 3), model.geom_size[g])
            assert d.max() < 3e-3
    assert np.linalg.norm(shelf_positions[0] - shelf_positions[1]) > 0.01, "seeds did not move the shelf"


def test_one_batched_render_equals_each_world_alone():
    """Worlds with different seeds (different reset-time body_pos edits) rendered in ONE call give
    each world's own image."""
    envs = [_metaworld("shelf-place", s) for s in (1, 2, 3)]
    model = envs[0].model
    states = torch.stack([render_state_from_data(e.data) for e in envs])
    scene = WarpScene(model, ["corner", "corner2"], 64, 64, images=IMAGE_KINDS, device="cpu", sitegroup=NO_SITES)
    batched = scene.render(states)
    assert batched.batch_size == (3,)
    for b, e in enumerate(envs):
        alone = scene.render(render_state_from_data(e.data))
        for cam in ["corner", "corner2"]:
            assert torch.equal(batched[b][cam][keys.DEPTH], alone[cam][keys.DEPTH])
            assert torch.equal(batched[b][cam][keys.SEGMENTATION], alone[cam][keys.SEGMENTATION])
    assert not torch.equal(batched[0]["corner"][keys.DEPTH], batched[1]["corner"][keys.DEPTH])


def test_unknown_camera_lists_valid_names():
    model = mujoco.MjModel.from_xml_string(PRIMITIVES_XML)
    with pytest.raises(ValueError, match=r"unknown camera 'top'.*front.*side"):
        WarpScene(model, ["top"], 32, 32, device="cpu", sitegroup=NO_SITES)
