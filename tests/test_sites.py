"""Sites drawn as MuJoCo's renderer draws them (clar_rl.envs.sites, WarpScene).

References: analytic primitive surfaces at the simulated site pose, an analytic ray-sphere cast
through every pixel, and MuJoCo's own OpenGL segmentation (where an OpenGL backend loads).
"""

from __future__ import annotations

import os
import subprocess
import sys

import mujoco
import numpy as np
import pytest
import torch
from geometry_refs import box_distance, capsule_distance, sphere_distance

from clar_rl.core import keys
from clar_rl.envs import IMAGE_KINDS, WarpScene, make_metaworld_env, task_model
from clar_rl.envs import render_state_from_data
from clar_rl.envs.sites import MUJOCO_SITEGROUP, NO_SITES, check_sitegroup, drawn_site_ids, site_geoms
from clar_rl.ops import depth_to_points

# One site of each type MuJoCo draws, plus sites it does not draw (group 3, alpha 0).
SITES_XML = """
<mujoco>
  <worldbody>
    <light pos="0 0 3" dir="0 0 -1"/>
    <camera name="front" pos="0.0 -0.9 0.45" xyaxes="1 0 0 0 0.447 0.894" fovy="50"/>
    <geom name="floor" type="plane" size="1 1 0.01" rgba="0.5 0.5 0.5 1"/>
    <body name="arm" pos="0 0 0.1">
      <freejoint/>
      <geom name="block" type="box" size="0.03 0.03 0.03" pos="0 0.25 0" rgba="1 1 0 1"/>
      <site name="ball" type="sphere" size="0.04" pos="-0.2 0 0.05" rgba="1 0 0 1"/>
      <site name="pill" type="capsule" size="0.02 0.05" pos="-0.05 0 0.08" euler="0.4 1.1 0" rgba="0 1 0 1"/>
      <site name="crate" type="box" size="0.04 0.03 0.02" pos="0.1 0 0.06" euler="0.3 -0.2 0.7" rgba="0 0 1 1"/>
      <site name="can" type="cylinder" size="0.03 0.03" pos="0.22 0 0.05" euler="0.5 0 0" rgba="1 0 1 1"/>
      <site name="egg" type="ellipsoid" size="0.05 0.03 0.02" pos="0.0 -0.12 0.05" euler="0 0 0.6" rgba="0 1 1 1"/>
      <site name="hidden_group" type="sphere" size="0.05" pos="0 0.12 0.05" group="3" rgba="1 1 1 1"/>
      <site name="invisible" type="sphere" size="0.05" pos="0.12 0.12 0.05" rgba="1 1 1 0"/>
    </body>
  </worldbody>
</mujoco>
"""


@pytest.fixture(scope="module")
def sites_scene():
    spec = mujoco.MjSpec.from_string(SITES_XML)
    model = spec.compile()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    scene = WarpScene(model, ["front"], 160, 160, images=IMAGE_KINDS, device="cpu", threads=1, spec=spec)
    out = scene.render(render_state_from_data(data))["front"]
    return model, data, scene, out


@pytest.fixture(scope="module")
def reach():
    env = make_metaworld_env("reach", seed=3)
    td = env.reset()
    yield env, td
    env.close()


def _site_points(out, label):
    pts = depth_to_points(out[keys.DEPTH][None], out[keys.INTRINSICS][None], out[keys.EXTRINSICS][None])[0]
    mask = (out[keys.SEGMENTATION] == label).reshape(-1)
    return pts.reshape(-1, 3)[mask].double().numpy()


def test_sitegroup_follows_mujoco_convention():
    assert check_sitegroup(None) == MUJOCO_SITEGROUP == (1, 1, 1, 0, 0, 0)
    assert check_sitegroup([0, 0, 0, 1, 0, 0]) == (0, 0, 0, 1, 0, 0)
    for bad in ([1, 1, 1], [0, 1, 2, 0, 0, 0], "111000", [1, 1, 1, 0, 0, 0, 0], [0.5, 1, 1, 0, 0, 0]):
        with pytest.raises(ValueError, match="sitegroup must be 6 flags"):
            check_sitegroup(bad)


def test_drawn_sites_are_groups_on_and_visible(sites_scene):
    model = sites_scene[0]
    names = lambda ids: [model.site(int(i)).name for i in ids]  # noqa: E731
    assert names(drawn_site_ids(model)) == ["ball", "pill", "crate", "can", "egg"]
    assert names(drawn_site_ids(model, [0, 0, 0, 1, 0, 0])) == ["hidden_group"]
    assert names(drawn_site_ids(model, NO_SITES)) == []


@pytest.mark.parametrize("name", ["ball", "pill", "crate", "can", "egg"])
def test_site_points_lie_on_the_site_surface_at_its_pose(sites_scene, name):
    model, data, scene, out = sites_scene
    sid = model.site(name).id
    pts = _site_points(out, scene.site_label_offset + sid)
    assert len(pts) >= 20, f"{name}: only {len(pts)} pixels"
    c, rot, size = data.site_xpos[sid], data.site_xmat[sid].reshape(3, 3), model.site_size[sid]
    if name == "ball":
        dist = sphere_distance(pts, c, size[0])
    elif name == "pill":
        dist = capsule_distance(pts, c, rot, size[0], size[1])
    elif name == "crate":
        dist = box_distance(pts, c, rot, size)
    elif name == "can":  # cylinder: side (radial) or a cap (axial), whichever is nearer
        local = (pts - c) @ rot
        radial, axial = np.linalg.norm(local[:, :2], axis=1), np.abs(local[:, 2])
        side = np.where(axial <= size[1], np.abs(radial - size[0]), np.inf)
        cap = np.where(radial <= size[0], np.abs(axial - size[1]), np.inf)
        dist = np.minimum(side, cap)
    else:  # ellipsoid: |local / radii| = 1, as a distance scaled by the smallest radius
        local = (pts - c) @ rot
        dist = np.abs(np.linalg.norm(local / size, axis=1) - 1.0) * size.min()
    assert np.max(dist) < 1e-3, f"{name}: max distance to its surface {np.max(dist):.2e} m"
    assert np.median(dist) < 2e-4


def test_undrawn_sites_leave_no_pixels(sites_scene):
    model, _, scene, out = sites_scene
    labels = set(out[keys.SEGMENTATION].unique().tolist())
    for name in ("hidden_group", "invisible"):
        assert scene.site_label_offset + model.site(name).id not in labels
    assert scene.site_ids == [int(i) for i in drawn_site_ids(model)]


def test_sites_with_other_sitegroup_and_none(sites_scene):
    model, data, _, _ = sites_scene
    spec = mujoco.MjSpec.from_string(SITES_XML)
    rs = render_state_from_data(data)
    only3 = WarpScene(model, ["front"], 64, 64, images=IMAGE_KINDS, device="cpu", threads=1, spec=spec,
                      sitegroup=[0, 0, 0, 1, 0, 0]).render(rs)["front"]
    labels = set(only3[keys.SEGMENTATION].unique().tolist())
    assert model.ngeom + model.site("hidden_group").id in labels
    assert model.ngeom + model.site("ball").id not in labels
    plain = WarpScene(model, ["front"], 64, 64, images=IMAGE_KINDS, device="cpu", threads=1,
                      sitegroup=NO_SITES).render(rs)["front"]
    assert int(plain[keys.SEGMENTATION].max()) < model.ngeom  # no spec needed when nothing is drawn


def test_a_model_without_a_known_spec_is_refused_by_name():
    model = mujoco.MjModel.from_xml_string(SITES_XML)
    with pytest.raises(ValueError, match=r"spec=mujoco.MjSpec.from_file.*sitegroup=\[0, 0, 0, 0, 0, 0\]"):
        WarpScene(model, ["front"], 32, 32, device="cpu")


def test_goal_marker_matches_an_analytic_ray_sphere_cast(reach):
    """Every pixel whose ray meets reach's goal sphere before any geom is a goal pixel, and no other."""
    env, td = reach
    model = task_model("reach")
    sid = model.site("goal").id
    h = w = 128
    on = WarpScene(model, ["corner"], h, w, images=IMAGE_KINDS, device="cpu", threads=1).render(td[keys.RENDER_STATE])
    off = WarpScene(model, ["corner"], h, w, images=IMAGE_KINDS, device="cpu", threads=1,
                    sitegroup=NO_SITES).render(td[keys.RENDER_STATE])
    data = env.mj_data
    centre, radius = data.site_xpos[sid].astype(np.float64), float(model.site_size[sid, 0])
    # pixel rays from MuJoCo's camera pose and fovy (independent of clar_rl's camera maths)
    cid = model.camera("corner").id
    pos, rot = data.cam_xpos[cid], data.cam_xmat[cid].reshape(3, 3)
    f = (h / 2) / np.tan(np.deg2rad(model.cam_fovy[cid]) / 2)
    jj, ii = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    dirs_cam = np.stack([(jj - w / 2) / f, -(ii - h / 2) / f, -np.ones_like(jj)], -1)
    dirs = dirs_cam.reshape(-1, 3) @ rot.T  # world, unnormalised with camera-axis component 1
    oc = pos - centre
    a, b, cc = (dirs**2).sum(1), 2 * dirs @ oc, oc @ oc - radius**2
    disc = b**2 - 4 * a * cc
    t = np.where(disc >= 0, (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a), np.inf)  # = z-depth (axis comp. 1)
    geom_depth = off["corner", keys.DEPTH].numpy().reshape(-1).astype(np.float64)
    geom_depth = np.where(geom_depth > 0, geom_depth, np.inf)
    expected = (t > 0) & (t < geom_depth)
    got = (on["corner", keys.SEGMENTATION].numpy().reshape(-1) == model.ngeom + sid)
    assert expected.sum() >= 5
    assert (expected == got).mean() > 0.9995  # at most a few silhouette pixels
    both = expected & got
    depth = on["corner", keys.DEPTH].numpy().reshape(-1)
    # float32 rays (fast math) at 1.6 m: grazing silhouette pixels are ill-conditioned to ~5e-5 m
    np.testing.assert_allclose(depth[both], t[both], atol=1e-4)
    assert np.median(np.abs(depth[both] - t[both])) < 2e-5


def test_goal_marker_moves_with_the_seed():
    model = task_model("reach")
    sid = model.site("goal").id
    scene = WarpScene(model, ["corner"], 128, 128, images=IMAGE_KINDS, device="cpu", threads=1)
    centres = []
    for seed in (0, 1):
        env = make_metaworld_env("reach", seed=seed)
        td = env.reset()
        target = env.metaworld_env._target_pos.copy()
        env.close()
        pts = _site_points(scene.render(td[keys.RENDER_STATE])["corner"], model.ngeom + sid)
        assert len(pts) >= 5
        centre = pts.mean(0)
        assert np.linalg.norm(centre - target) < 0.02  # the visible cap's centroid is within a radius
        centres.append(centre)
    assert np.linalg.norm(centres[0] - centres[1]) > 0.05


def test_physics_is_the_same_with_and_without_sites():
    """Rendering sites never changes the physics model or a trajectory (bit for bit)."""
    model = task_model("reach")
    before = {f: getattr(model, f).copy() for f in ("geom_group", "geom_size", "site_pos", "body_pos", "geom_rgba")}
    qpos = {}
    for sitegroup in (MUJOCO_SITEGROUP, NO_SITES):
        env = make_metaworld_env("reach", seed=5)
        scene = WarpScene(env.metaworld_env.model if sitegroup == NO_SITES else model, ["corner"], 32, 32,
                          device="cpu", threads=1, sitegroup=sitegroup)
        td = env.reset()
        traj = []
        for k in range(12):
            scene.render(td[keys.RENDER_STATE])
            td = env.step(td.set("action", torch.tensor([0.5, -0.3, 0.2, (-1.0) ** k])))["next"]
            traj.append(env.mj_data.qpos.copy())
        qpos[sitegroup] = np.stack(traj)
        env.close()
    assert np.array_equal(qpos[MUJOCO_SITEGROUP], qpos[NO_SITES])
    for f, v in before.items():
        assert np.array_equal(getattr(model, f), v), f


def test_warp_env_site_poses_equal_the_c_envs():
    """MetaWorldWarpEnv's render_state carries each world's site poses, reset-time edits included."""
    from clar_rl.envs.warp import MetaWorldWarpEnv

    model = task_model("reach")
    sid = model.site("goal").id
    env = MetaWorldWarpEnv("reach", 2, device="cpu", seed=11)
    try:
        rs = env.reset()[keys.RENDER_STATE]
    finally:
        env.close()
    for world in range(2):
        c_env = make_metaworld_env("reach", seed=11 + world)
        ref = c_env.reset()[keys.RENDER_STATE]
        c_env.close()
        site_xpos = rs.get(keys.SITE_XPOS)[world]
        torch.testing.assert_close(site_xpos, ref[keys.SITE_XPOS], atol=2e-4, rtol=0)  # fast reset: < 2e-4
        torch.testing.assert_close(site_xpos[sid], ref[keys.SITE_XPOS][sid], atol=1e-6, rtol=0)
    goals = rs.get(keys.SITE_XPOS)[:, sid]
    assert not torch.allclose(goals[0], goals[1])


def test_threaded_and_batched_site_renders_equal_single_renders(reach):
    env, td = reach
    model = task_model("reach")
    rs = torch.stack([td[keys.RENDER_STATE]] * 3)
    one = WarpScene(model, ["corner", "corner2"], 48, 48, images=IMAGE_KINDS, device="cpu", threads=1).render(rs)
    many = WarpScene(model, ["corner", "corner2"], 48, 48, images=IMAGE_KINDS, device="cpu", threads=2).render(rs)
    for cam in ("corner", "corner2"):
        for f in (keys.DEPTH, keys.SEGMENTATION, keys.RGB):
            assert torch.equal(one[cam, f], many[cam, f]), (cam, f)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_a_cpu_held_render_state_renders_on_a_cuda_scene(reach):
    """C MuJoCo physics (collection, evaluation workers) hands CPU tensors to a CUDA scene."""
    env, td = reach
    rs = torch.stack([td[keys.RENDER_STATE]] * 2)
    scene = WarpScene(task_model("reach"), ["corner"], 48, 48, images=IMAGE_KINDS, device="cuda")
    moved, held = scene.render(rs.to("cuda")), scene.render(rs)
    assert int((moved["corner", keys.SEGMENTATION] >= task_model("reach").ngeom).sum()) > 0  # sites drawn
    for f in (keys.DEPTH, keys.SEGMENTATION):
        assert torch.equal(moved["corner", f], held["corner", f]), f


def test_render_state_without_site_poses_names_the_fix(reach):
    _, td = reach
    scene = WarpScene(task_model("reach"), ["corner"], 32, 32, device="cpu", threads=1)
    old = td[keys.RENDER_STATE].exclude(keys.SITE_XPOS, keys.SITE_XMAT)
    with pytest.raises(KeyError, match=r"site_xpos.*sitegroup=\[0, 0, 0, 0, 0, 0\]"):
        scene.render(old)
    WarpScene(task_model("reach"), ["corner"], 32, 32, device="cpu", threads=1, sitegroup=NO_SITES).render(old)


def test_site_render_model_keeps_the_physics_geoms():
    model = task_model("lever-pull")
    sg = site_geoms(model)
    assert sg.model.ngeom == model.ngeom + len(sg.site_ids)
    for f in ("geom_type", "geom_size", "geom_dataid", "geom_matid", "geom_rgba", "geom_group"):
        assert np.array_equal(getattr(sg.model, f)[: model.ngeom], getattr(model, f)), f
    k = list(sg.site_ids).index(model.site("goal").id)
    assert sg.model.geom_size[model.ngeom + k][0] == pytest.approx(model.site_size[model.site("goal").id][0])
    assert sg.model.geom_contype[model.ngeom:].max() == 0 and sg.model.geom_conaffinity[model.ngeom:].max() == 0


_GL_SEGMENTATION = """
import sys, numpy as np, mujoco
from clar_rl.envs import make_metaworld_env
task, seed, camera, size, out = sys.argv[1], int(sys.argv[2]), sys.argv[3], int(sys.argv[4]), sys.argv[5]
env = make_metaworld_env(task, seed=seed)
env.reset()
renderer = mujoco.Renderer(env.metaworld_env.model, size, size)
renderer.enable_segmentation_rendering()
renderer.update_scene(env.mj_data, camera=camera)
np.save(out, renderer.render())
renderer.close()
"""


def _mujoco_segmentation(task, seed, camera, size, tmp_path):
    """MuJoCo's own OpenGL segmentation ``(H, W, 2)`` (objid, objtype) of a freshly reset env, rendered
    in a subprocess (MuJoCo picks its OpenGL backend at import); skip where no backend loads."""
    backend = os.environ.get("MUJOCO_GL", "osmesa")
    env = dict(os.environ, MUJOCO_GL=backend, PYOPENGL_PLATFORM="egl" if backend == "egl" else "osmesa")
    out = tmp_path / "seg.npy"
    proc = subprocess.run([sys.executable, "-c", _GL_SEGMENTATION, task, str(seed), camera, str(size), str(out)],
                          env=env, capture_output=True, text=True, timeout=600)
    if proc.returncode != 0 or not out.exists():
        last = (proc.stderr.strip().splitlines() or ["(no output)"])[-1]
        pytest.skip(f"MuJoCo's OpenGL renderer ({backend}) is unavailable here: {last}")
    return np.load(out)


@pytest.mark.parametrize("task", ["reach", "shelf-place"])
def test_site_pixels_agree_with_mujoco_opengl_segmentation(task, tmp_path):
    size, seed = 256, 3
    seg_gl = _mujoco_segmentation(task, seed, "corner", size, tmp_path)
    env = make_metaworld_env(task, seed=seed)
    td = env.reset()
    env.close()
    model = task_model(task)
    ours = WarpScene(model, ["corner"], size, size, images=IMAGE_KINDS, device="cpu", threads=1).render(
        td[keys.RENDER_STATE])["corner", keys.SEGMENTATION].numpy()
    gl_site = seg_gl[..., 1] == int(mujoco.mjtObj.mjOBJ_SITE)
    seen = np.unique(seg_gl[..., 0][gl_site])
    assert model.site("goal").id in seen
    ours_seen = np.unique(ours[ours >= model.ngeom]) - model.ngeom
    assert set(ours_seen.tolist()) == set(seen.tolist())
    for sid in seen:
        a = ours == model.ngeom + sid
        b = gl_site & (seg_gl[..., 0] == sid)
        iou = (a & b).sum() / (a | b).sum()
        assert iou > 0.75, f"site {model.site(int(sid)).name}: IoU {iou:.2f} ({a.sum()} vs {b.sum()} pixels)"
