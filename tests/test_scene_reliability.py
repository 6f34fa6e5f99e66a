"""Reliability of the threaded CPU renderer: fresh scenes under a busy CPU render exactly what a
single-thread scene renders, and a scene whose depth and segmentation disagree raises."""

from __future__ import annotations

import subprocess
import sys

import mujoco
import mujoco_warp
import numpy as np
import pytest
import torch

from clar_rl.core import keys
from clar_rl.envs import task_model
from clar_rl.envs import IMAGE_KINDS, WarpScene, render_state_from_data

CAMERAS = ["corner", "corner2", "corner3", "topview"]


def _busy_cpu(n: int) -> list[subprocess.Popen]:
    return [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(n)]


def _stop(procs: list[subprocess.Popen]) -> None:
    for p in procs:
        p.kill()
    for p in procs:
        p.wait()


@pytest.mark.slow
def test_fresh_threaded_scenes_under_load_equal_single_thread_render():
    """Each sub-scene's first render declares mujoco-warp's megakernel closures; declared from
    several threads at once, Warp could hand one sub-scene another's shadow-ray (any-hit) cast, so
    mesh hits came back at depth 0 for that scene's life. Many fresh scenes, each split over 4
    threads while 2 busy processes load the CPU, must match a single-thread render bit for bit."""
    model = task_model("shelf-place")
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    state = render_state_from_data(data)
    kw = dict(images=("depth", "segmentation"), device="cpu")
    ref = WarpScene(model, CAMERAS, 16, 16, threads=1, **kw).render(state)
    for cam in CAMERAS:  # the arm and the table (meshes) are in view
        assert (ref[cam][keys.DEPTH] > 0).sum() > 50
    switch = sys.getswitchinterval()
    busy = _busy_cpu(2)
    failures = []
    try:
        sys.setswitchinterval(1e-5)  # interleave threads often: races show up in a few scenes
        for i in range(8):
            out = WarpScene(model, CAMERAS, 16, 16, threads=4, **kw).render(state)
            for cam in CAMERAS:
                same = torch.equal(out[cam][keys.DEPTH], ref[cam][keys.DEPTH]) and torch.equal(
                    out[cam][keys.SEGMENTATION], ref[cam][keys.SEGMENTATION]
                )
                if not same:
                    failures.append((i, cam, int((out[cam][keys.DEPTH] > 0).sum()), int((ref[cam][keys.DEPTH] > 0).sum())))
    finally:
        sys.setswitchinterval(switch)
        _stop(busy)
    assert not failures, f"(scene, camera, valid pixels, valid pixels single-thread): {failures}"


# ---------------------------------------------------------------------------------------- the guard
def _corrupt_after_render(monkeypatch, edit):
    """Make every mujoco-warp render call ``edit(depth (n, C*H*W), seg (n, C*H*W))`` on its output."""
    import warp as wp

    real = mujoco_warp.render

    def render(m, d, rc):
        real(m, d, rc)
        edit(wp.to_torch(rc.depth_data), wp.to_torch(rc.seg_data)[..., 0])

    monkeypatch.setattr(mujoco_warp, "render", render)


@pytest.fixture(scope="module")
def primitives():
    from geometry_refs import PRIMITIVES_XML

    model = mujoco.MjModel.from_xml_string(PRIMITIVES_XML)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    state = render_state_from_data(data)
    return model, torch.stack([state, state])  # two worlds


def _first(mask_row):
    return int(torch.nonzero(mask_row)[0])


@pytest.mark.parametrize("segmentation", [True, False])
def test_a_hit_with_depth_zero_raises_naming_camera_and_world(primitives, monkeypatch, segmentation):
    model, states = primitives
    scene = WarpScene(model, ["front", "side"], 32, 32, images=IMAGE_KINDS[:3 if segmentation else 2], device="cpu", threads=1)
    healthy = scene.render(states)
    assert (keys.SEGMENTATION in healthy["front"].keys()) == segmentation  # outputs unchanged by the check

    def edit(depth, seg):  # world 1, camera "side" (the second 32x32 block): one hit loses its depth
        side = slice(32 * 32, 2 * 32 * 32)
        depth[1, side][_first(seg[1, side] >= 0)] = 0.0

    _corrupt_after_render(monkeypatch, edit)
    with pytest.raises(RuntimeError, match=r"camera 'side', world 1: 1 of 1024 pixels .*1 hits with depth 0"):
        scene.render(states)


def test_depth_without_a_hit_raises(primitives, monkeypatch):
    model, states = primitives
    scene = WarpScene(model, ["front"], 32, 32, images=("depth",), device="cpu", threads=1)
    scene.render(states)

    def edit(depth, seg):
        depth[0, _first(seg[0] < 0)] = 1.5

    _corrupt_after_render(monkeypatch, edit)
    with pytest.raises(RuntimeError, match=r"camera 'front', world 0: .*0 hits with depth 0, 1 depths without a hit"):
        scene.render(states)


def test_threaded_scene_raises_from_its_sub_scenes(primitives, monkeypatch):
    model, states = primitives
    scene = WarpScene(model, ["front", "side"], 32, 32, device="cpu", threads=2)
    scene.render(states[0])  # one world: cameras split over two sub-scenes

    def edit(depth, seg):
        if seg.shape[1] == 32 * 32:  # each sub-scene renders one camera; corrupt both
            depth[0, _first(seg[0] >= 0)] = 0.0

    _corrupt_after_render(monkeypatch, edit)
    with pytest.raises(RuntimeError, match=r"inconsistent image: camera '(front|side)', world 0"):
        scene.render(states[0])


@pytest.mark.parametrize("images", [(), ("rgb", "rgb"), ("rgb", "normals")])
def test_images_must_name_distinct_known_images(primitives, images):
    with pytest.raises(ValueError, match=r"images must name distinct images of \('rgb', 'depth', 'segmentation'\)"):
        WarpScene(primitives[0], ["front"], 8, 8, images=images, device="cpu")


def test_images_come_in_the_order_of_image_kinds(primitives):
    model, states = primitives
    scene = WarpScene(model, ["front"], 8, 8, images=["segmentation", "depth"], device="cpu", threads=1)
    assert scene.images == ("depth", "segmentation")
    assert set(scene.render(states)["front"].keys()) == {"depth", "segmentation", "intrinsics", "extrinsics"}
