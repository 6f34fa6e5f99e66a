"""clar_rl.data.demos: collection keeps successful episodes, resumes, refuses a mismatched set."""

from __future__ import annotations

import pytest
import torch

from clar_rl import keys
from clar_rl.data import demos as demos_mod
from clar_rl.data.demos import DemoConfig, DemoSetMismatch, MissingDemos, collect_demos, load_demos
from clar_rl.manifest import read_manifest
from clar_rl.rollout import demo_seeds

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
    import json

    with pytest.raises(ValueError, match="'cpu', 'warp', 'auto'.*gpu"):
        DemoConfig(tasks=["reach"], backend="gpu")
    out = tmp_path / "demos"
    small = {**SMALL, "steps": 50}
    collect_demos(DemoConfig(out_dir=str(out), episodes=1, backend="cpu", **small), progress=False)
    assert read_manifest(out)["identity"]["backend"] == "cpu"
    assert read_manifest(out / "reach")["identity"]["backend"] == "cpu"
    with pytest.raises(DemoSetMismatch, match="backend: requested 'warp', stored 'cpu'"):
        collect_demos(DemoConfig(out_dir=str(out), episodes=1, backend="warp", **small), progress=False)
    with pytest.raises(DemoSetMismatch, match="backend"):
        load_demos(out, "reach", expect={"backend": "warp"})
    # a set written before the field was recorded ran on C MuJoCo: it reads as backend cpu
    path = out / "manifest.json"
    m = json.loads(path.read_text())
    del m["identity"]["backend"]
    path.write_text(json.dumps(m))
    stats = collect_demos(DemoConfig(out_dir=str(out), episodes=1, backend="cpu", **small), progress=False)
    assert stats["reach"]["kept"] == 1
    assert load_demos(out, "reach", expect={"backend": "cpu"}).batch_size == (1, 50)
    with pytest.raises(DemoSetMismatch, match="backend: requested 'warp', stored 'cpu'"):
        collect_demos(DemoConfig(out_dir=str(out), episodes=1, backend="warp", **small), progress=False)


def test_manifest_records_the_sites_drawn(tmp_path):
    """Clouds with and without MuJoCo's sites differ: ``sitegroup`` is part of the set's identity,
    a set written before the field existed drew no sites, and evaluation renders what the demos showed."""
    import json

    from clar_rl.data.demos import stored_sitegroup

    out = tmp_path / "demos"
    small = {**SMALL, "steps": 50}
    collect_demos(DemoConfig(out_dir=str(out), episodes=1, backend="cpu", **small), progress=False)
    identity = read_manifest(out)["identity"]
    assert identity["sitegroup"] == [1, 1, 1, 0, 0, 0] and stored_sitegroup(identity) == [1, 1, 1, 0, 0, 0]
    with pytest.raises(DemoSetMismatch, match=r"sitegroup: requested \[0, 0, 0, 0, 0, 0\], stored \[1, 1, 1, 0, 0, 0\]"):
        collect_demos(DemoConfig(out_dir=str(out), episodes=1, backend="cpu", sitegroup=[0] * 6, **small),
                      progress=False)
    path = out / "manifest.json"
    m = json.loads(path.read_text())
    del m["identity"]["sitegroup"]
    path.write_text(json.dumps(m))
    assert stored_sitegroup(read_manifest(out)["identity"]) == [0, 0, 0, 0, 0, 0]
    with pytest.raises(DemoSetMismatch, match=r"sitegroup: requested \[1, 1, 1, 0, 0, 0\], stored \[0, 0, 0, 0, 0, 0\]"):
        collect_demos(DemoConfig(out_dir=str(out), episodes=1, backend="cpu", **small), progress=False)
    with pytest.raises(ValueError, match="sitegroup must be 6 flags"):
        DemoConfig(tasks=["reach"], sitegroup=[1, 1])
    # evaluation pools render the demo set's sites
    from clar_rl.bc import BCConfig, make_eval_pool

    for stored, drawn in (({"sitegroup": [1, 1, 1, 0, 0, 0]}, True), ({}, False)):
        ident = {"cameras": ["corner"], "height": 32, "width": 32, "num_points": 64, "steps": 5, **stored}
        pool = make_eval_pool(BCConfig(tasks=["reach"], eval_episodes=1, render_device="cpu", backend="cpu"),
                              ident, ["reach"])
        try:
            assert (pool.chains["reach"][0].sitegroup == (1, 1, 1, 0, 0, 0)) == drawn
        finally:
            pool.close()
