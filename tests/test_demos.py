"""clar_rl.data.demos: collection keeps successful episodes, resumes, refuses a mismatched set."""

from __future__ import annotations

import pytest
import torch

from clar_rl.core import keys
from clar_rl.data import demos as demos_mod
from clar_rl.data.demos import DemoConfig, DemoSetMismatch, MissingDemos, collect_demos, load_demos
from clar_rl.envs.backend import Backend
from clar_rl.rollout import demo_seeds
from clar_rl.storage.manifest import read_manifest
from clar_rl.transforms import CloudSpec

SMALL = dict(tasks=["reach"], steps=60, cameras=["corner"], height=48, width=48, num_points=128,
             envs_per_task=1, device="cpu")


def test_collect_resume_and_mismatch(tmp_path, monkeypatch):
    out = tmp_path / "demos"
    cfg = DemoConfig(out_dir=str(out), episodes=2, **SMALL)
    real = demos_mod._write_shard
    calls = []

    def interrupt_after_first(task_dir, index, episodes, meta):
        real(task_dir, index, episodes, meta)
        calls.append(index)
        if len(calls) == 1:
            raise KeyboardInterrupt  # the collection is killed after its first round

    monkeypatch.setattr(demos_mod, "_write_shard", interrupt_after_first)
    with pytest.raises(KeyboardInterrupt):
        collect_demos(cfg, progress=False)
    first = out / "reach" / "shard_00000"
    stamp = (first / "manifest.json").stat().st_mtime_ns
    with pytest.raises(MissingDemos, match="recipes/collect.py"):
        load_demos(out, "reach")  # not complete yet
    monkeypatch.setattr(demos_mod, "_write_shard", real)
    stats = collect_demos(cfg, progress=False)
    assert (first / "manifest.json").stat().st_mtime_ns == stamp  # the finished round was not redone
    assert stats["reach"]["kept"] == 2
    data = load_demos(out, "reach", num_episodes=2)
    assert data.batch_size == (2, 60)
    assert data.get(keys.POINT_CLOUD).shape == (2, 60, 128, 3)
    assert data.get("action").abs().max() <= 1.0
    assert data.get(keys.SUCCESS)[:, -1].all()  # kept episodes succeeded (and stay succeeded)
    assert data.get("step")[0].tolist() == list(range(60))
    assert data.get("episode")[:, 0].tolist() == [0, 1]
    seeds = data.get("seed")[:, 0].tolist()
    assert set(seeds) <= set(demo_seeds("reach", 10))
    # every round's tried seeds are recorded, in order, with which were kept
    m = read_manifest(out / "reach")
    assert m["counts"]["kept"] == 2 and 0 < m["acceptance"] <= 1
    # a different request for the same directory is an error naming the field, not a reuse
    with pytest.raises(DemoSetMismatch, match="num_points"):
        collect_demos(DemoConfig(out_dir=str(out), episodes=2, **{**SMALL, "num_points": 256}), progress=False)
    with pytest.raises(DemoSetMismatch, match="cameras"):
        load_demos(out, "reach", expect={"cameras": ["corner2"]})
    # asking for more episodes than stored says how to collect them
    with pytest.raises(MissingDemos, match="recipes/collect.py"):
        load_demos(out, "reach", num_episodes=5)


def test_missing_demo_set_says_how_to_collect(tmp_path):
    with pytest.raises(MissingDemos) as err:
        load_demos(tmp_path / "nothing", "reach", num_episodes=30)
    msg = str(err.value)
    assert "python recipes/collect.py" in msg and "tasks=[reach]" in msg and "episodes=30" in msg


def test_manifest_records_the_physics_backend(tmp_path):
    """C MuJoCo and mujoco-warp demos differ: the backend is part of the set's identity."""
    with pytest.raises(ValueError, match="'cpu', 'warp', 'auto'.*gpu"):
        DemoConfig(tasks=["reach"], backend="gpu")
    out = tmp_path / "demos"
    small = {**SMALL, "steps": 50}
    collect_demos(DemoConfig(out_dir=str(out), episodes=1, backend="cpu", **small), progress=False)
    assert read_manifest(out)["identity"]["backend"] == "cpu"
    assert read_manifest(out / "reach")["identity"]["backend"] == "cpu"
    with pytest.raises(DemoSetMismatch, match="backend: stored 'cpu', requested 'warp'"):
        collect_demos(DemoConfig(out_dir=str(out), episodes=1, backend="warp", **small), progress=False)
    with pytest.raises(DemoSetMismatch, match="backend"):
        load_demos(out, "reach", expect={"backend": "warp"})
    assert load_demos(out, "reach", expect={"backend": "cpu"}).batch_size == (1, 50)


def test_a_set_or_shard_written_by_an_older_clar_rl_is_refused(tmp_path):
    """A set whose identity lacks a field (an older clar_rl's: no backend recorded), or a shard
    whose manifest records no checksums, is neither read nor extended: the one older-artifact error,
    naming the file, what it lacks and the command that recollects it."""
    import json

    from clar_rl.storage.store import OlderArtifact

    out = tmp_path / "demos"
    cfg = DemoConfig(out_dir=str(out), episodes=1, backend="cpu", **{**SMALL, "steps": 50})
    collect_demos(cfg, progress=False)
    path = out / "manifest.json"
    good = path.read_text()
    m = json.loads(good)
    del m["identity"]["backend"]
    path.write_text(json.dumps(m))
    older = r"manifest\.json: written by an older clar_rl \(its identity lacks backend\); not read: re-create it " \
            r"with a new collection: delete .*demos and run\n  python recipes/collect.py .*tasks=\[reach\]"
    with pytest.raises(OlderArtifact, match=older):
        load_demos(out, "reach")
    with pytest.raises(OlderArtifact, match=older):
        collect_demos(cfg, progress=False)
    path.write_text(good)
    shard = out / "reach" / "shard_00000" / "manifest.json"
    m = json.loads(shard.read_text())
    m.pop("checksums")
    shard.write_text(json.dumps(m))
    with pytest.raises(OlderArtifact, match=r"shard_00000/manifest\.json: written by an older clar_rl \(its manifest "
                                            r"records no checksums\); not read: re-create it with a new collection of "
                                            r"the task: delete .*reach and run\n  python recipes/collect.py"):
        load_demos(out, "reach")


def test_manifest_records_the_sites_drawn(tmp_path):
    """Clouds with and without MuJoCo's sites differ: ``sitegroup`` is part of the set's identity,
    and evaluation renders what the demos showed."""
    from clar_rl.transforms import CloudSpec

    out = tmp_path / "demos"
    small = {**SMALL, "steps": 50}
    collect_demos(DemoConfig(out_dir=str(out), episodes=1, backend="cpu", **small), progress=False)
    identity = read_manifest(out)["identity"]
    assert identity["sitegroup"] == [1, 1, 1, 0, 0, 0] and list(CloudSpec.from_record(identity).sitegroup) == [1, 1, 1, 0, 0, 0]
    with pytest.raises(DemoSetMismatch, match=r"sitegroup: stored \[1, 1, 1, 0, 0, 0\], requested \[0, 0, 0, 0, 0, 0\]"):
        collect_demos(DemoConfig(out_dir=str(out), episodes=1, backend="cpu", sitegroup=[0] * 6, **small),
                      progress=False)
    with pytest.raises(ValueError, match="sitegroup must be 6 flags"):
        DemoConfig(tasks=["reach"], sitegroup=[1, 1])
    # evaluation pools render the demo set's sites
    from clar_rl.stages.bc import BCConfig
    from clar_rl.stages.bc._training import make_eval_pool

    for sites, drawn in (([1, 1, 1, 0, 0, 0], True), ([0] * 6, False)):
        ident = {"cameras": ["corner"], "height": 32, "width": 32, "num_points": 64, "crop": None, "colors": False,
                 "steps": 5, "sitegroup": sites}
        pool = make_eval_pool(BCConfig(tasks=["reach"], eval_episodes=1, render_device="cpu", backend="cpu"),
                              ident, ["reach"], Backend("cpu"))
        try:
            assert (pool.chains["reach"][0].sitegroup == (1, 1, 1, 0, 0, 0)) == drawn
        finally:
            pool.close()


# ---------------------------------------------------------------------------------------------- randomised cameras
RAND_SMALL = {**SMALL, "steps": 50, "height": 32, "width": 32, "num_points": 64, "envs_per_task": 2}


def _reference_clouds(task, seed, pose, steps):
    """(steps, N, 3): the expert's episode from ``seed`` seen by a fixed ``corner`` at ``pose`` (an
    independent render: a pool built with that pose, no per-slot override)."""
    from clar_rl.envs.experts import TaskExperts
    from clar_rl.rollout import TaskPool

    with TaskPool([task], cloud=CloudSpec(cameras=("corner",), height=32, width=32, num_points=64, camera_poses={"corner": pose}), max_steps=steps, device="cpu", backend=Backend("cpu")) as pool:
        res = pool.rollout(TaskExperts([task]), [seed], steps, record=[keys.POINT_CLOUD])
    return res.records[keys.POINT_CLOUD][:, 0]


def test_demo_cameras_drawn_per_episode_render_the_drawn_poses(tmp_path):
    from clar_rl.data.demo_cameras import episode_camera_poses
    from clar_rl.ops import CameraRandomization

    rand = {"azimuth_deg": [-40, 40], "elevation_deg": [-10, 10], "distance_scale": [0.9, 1.1], "seed": 2}
    out = tmp_path / "rand"
    collect_demos(DemoConfig(out_dir=str(out), episodes=2, camera_randomization=rand, **RAND_SMALL), progress=False)
    identity = read_manifest(out)["identity"]
    assert identity["camera_randomization"] == {**CameraRandomization.from_any(rand).to_dict(), "per": "episode"}
    d = load_demos(out, "reach")
    seeds = d.get("seed")[:, 0].tolist()
    r = CameraRandomization.from_any(identity["camera_randomization"])
    offsets, xpos, xmat = zip(*(episode_camera_poses(r, "reach", s, ["corner"], 50) for s in seeds))
    assert not torch.equal(offsets[0], offsets[1])  # each episode its own camera...
    assert all(bool((o == o[0]).all()) for o in offsets)  # ...for all its steps
    for e, s in enumerate(seeds):  # the stored clouds are the drawn camera's (steps 0 and 3)
        ref = _reference_clouds("reach", s, (xpos[e][0, 0], xmat[e][0, 0]), 4)
        torch.testing.assert_close(d.get(keys.POINT_CLOUD)[e, [0, 3]], ref[[0, 3]], atol=1e-5, rtol=0)
    named = tmp_path / "named"  # the same episodes from the named camera: other clouds
    collect_demos(DemoConfig(out_dir=str(named), episodes=2, **RAND_SMALL), progress=False)
    plain = load_demos(named, "reach")
    assert torch.equal(plain.get("seed"), d.get("seed")) and torch.equal(plain.get("action"), d.get("action"))
    assert not torch.allclose(plain.get(keys.POINT_CLOUD)[:, 0], d.get(keys.POINT_CLOUD)[:, 0], atol=1e-3)
    # the same command again finds the set complete (the stored randomisation compares equal to the request)
    collect_demos(DemoConfig(out_dir=str(out), episodes=2, camera_randomization=rand, **RAND_SMALL), progress=False)
    assert torch.equal(load_demos(out, "reach").get(keys.POINT_CLOUD), d.get(keys.POINT_CLOUD))
    # a set is never mixed with another randomisation (or none)
    with pytest.raises(DemoSetMismatch, match=r"camera_randomization.seed: stored 2, requested 3"):
        collect_demos(DemoConfig(out_dir=str(out), episodes=2, camera_randomization={**rand, "seed": 3}, **RAND_SMALL),
                      progress=False)
    with pytest.raises(DemoSetMismatch, match=r"camera_randomization.azimuth_deg: stored .*, requested \[-40.0, 40.0\]"):
        collect_demos(DemoConfig(out_dir=str(named), episodes=2, camera_randomization=rand, **RAND_SMALL), progress=False)
    # evaluation renders the named camera: the randomisation is not carried over
    from clar_rl.stages.bc import BCConfig
    from clar_rl.stages.bc._training import make_eval_pool
    from clar_rl.transforms import OverrideCameraPose

    pool = make_eval_pool(BCConfig(tasks=["reach"], eval_episodes=1, render_device="cpu", backend="cpu"), identity, ["reach"], Backend("cpu"))
    try:
        assert pool.camera_poses == {}
        assert not any(isinstance(t, OverrideCameraPose) for t in pool.chains["reach"].transforms)
        with pytest.raises(ValueError, match="this pool has none: build it with camera_poses"):
            pool.set_slot_camera_poses(xpos[0][0][None], xmat[0][0][None])
    finally:
        pool.close()


def test_demo_cameras_drawn_per_step_move_every_step(tmp_path):
    from clar_rl.data.demo_cameras import episode_camera_poses
    from clar_rl.ops import CameraRandomization

    rand = CameraRandomization(azimuth_deg=(-30, 30), distance_scale=(0.9, 1.1), per="step", seed=1)
    out = tmp_path / "per_step"
    collect_demos(DemoConfig(out_dir=str(out), episodes=1, camera_randomization=rand, **RAND_SMALL), progress=False)
    d = load_demos(out, "reach")
    seed = int(d.get("seed")[0, 0])
    offsets, xpos, xmat = episode_camera_poses(rand, "reach", seed, ["corner"], 50)
    assert len(set(offsets[:, 0, 0].tolist())) == 50  # a new camera every step
    for t in (0, 1, 2):  # step t's cloud is the one seen from step t's camera
        ref = _reference_clouds("reach", seed, (xpos[t, 0], xmat[t, 0]), t + 1)
        torch.testing.assert_close(d.get(keys.POINT_CLOUD)[0, t], ref[t], atol=1e-5, rtol=0)


# ---------------------------------------------------------------------------------------------- fused cameras
def _distinct(cloud, n_valid):
    return {tuple(round(v, 6) for v in p) for p in cloud[:n_valid].tolist()}


def test_two_cameras_fuse_in_the_demos_and_in_evaluation(tmp_path):
    """With more cloud points than pixels, a fused cloud holds exactly the union of each camera's points
    (reference: one pool per camera, same seed), in the stored demos and in a BC evaluation pool."""
    from clar_rl.rollout import TaskPool, eval_seeds
    from clar_rl.stages.bc import BCConfig
    from clar_rl.stages.bc._training import make_eval_pool

    small = {**SMALL, "steps": 50, "height": 16, "width": 16, "num_points": 1024, "cameras": ["corner", "corner2"]}
    out = tmp_path / "pair"
    collect_demos(DemoConfig(out_dir=str(out), episodes=1, **small), progress=False)
    d = load_demos(out, "reach")
    identity = read_manifest(out)["identity"]
    assert identity["cameras"] == ["corner", "corner2"]

    def single(camera, seed):
        with TaskPool(["reach"], cloud=CloudSpec(cameras=(camera,), height=16, width=16, num_points=1024), max_steps=5, device="cpu", backend=Backend("cpu")) as p:
            obs = p.reset([seed])
        n = int(obs[keys.POINT_CLOUD_NUM_VALID][0])
        return _distinct(obs[keys.POINT_CLOUD][0], n), n

    seed = int(d.get("seed")[0, 0])
    (a, na), (b, nb) = single("corner", seed), single("corner2", seed)
    assert na > 0 and nb > 0 and not (a & b)
    n = int(d.get(keys.POINT_CLOUD_NUM_VALID)[0, 0])
    assert n == na + nb and _distinct(d.get(keys.POINT_CLOUD)[0, 0], n) == a | b  # train time: the demos
    pool = make_eval_pool(BCConfig(tasks=["reach"], eval_episodes=1, render_device="cpu", backend="cpu"), identity, ["reach"], Backend("cpu"))
    try:  # test time: the evaluation renders the demos' cameras, fused
        (seed,) = eval_seeds("reach", 1)
        obs = pool.reset([seed])
    finally:
        pool.close()
    (a, na), (b, nb) = single("corner", seed), single("corner2", seed)
    n = int(obs[keys.POINT_CLOUD_NUM_VALID][0])
    assert n == na + nb and _distinct(obs[keys.POINT_CLOUD][0], n) == a | b


def test_readers_share_a_finished_set_while_another_process_holds_its_lock(tmp_path):
    """Any number of jobs read one complete set: a complete set is never locked for reading, so a
    process holding the set's lock (a second job) blocks nobody; an unfinished set still has one
    writer."""
    import subprocess
    import sys
    import textwrap

    from clar_rl.storage.store import FolderLocked

    out = tmp_path / "demos"
    cfg = DemoConfig(out_dir=str(out), episodes=1, **SMALL)
    first = collect_demos(cfg, progress=False)
    holder = subprocess.Popen([sys.executable, "-c", textwrap.dedent(f"""
        import sys, time
        from clar_rl.storage.store import FolderLock
        with FolderLock({str(out)!r}):
            print("held", flush=True)
            sys.stdin.readline()
    """)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        again = collect_demos(cfg, progress=False)  # the set is complete: read without the lock
        assert again["reach"]["kept"] == first["reach"]["kept"] == 1
        assert again["_seconds"] == 0.0
        assert load_demos(out, "reach").batch_size[0] == 1
        with pytest.raises(FolderLocked, match="another process"):  # more episodes: a writer, refused
            collect_demos(DemoConfig(out_dir=str(out), episodes=2, **SMALL), progress=False)
    finally:
        holder.communicate("\n", timeout=30)
