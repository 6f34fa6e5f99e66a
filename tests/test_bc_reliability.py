"""Issue 18: the behaviour-cloning surfaces lose no data, mix no runs, accept no corruption.

One test (at least) per defect the issue lists; each failed on commit 3d0d454. New exception types
are imported inside the tests and matched through their base classes where they can be, so that
against the old code each test fails on its own defect, not on an import.
"""

from __future__ import annotations

import json
import shlex
import shutil
import subprocess
import sys
import textwrap
import os
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from clar_rl.data.demos import DemoConfig, MissingDemos, collect_demos, load_demos
from clar_rl.envs.backend import Backend
from clar_rl.stages.bc import _training as bc_mod
from clar_rl.stages.bc import BCConfig, EncoderConfig, evaluate_run, train_bc
from clar_rl.transforms import CloudSpec

REPO = Path(__file__).resolve().parents[1]
CLAR = "assets/checkpoints/clar_small_metaworld35/step_001002"
SMALL = dict(steps=60, cameras=["corner"], height=48, width=48, num_points=128, envs_per_task=4, device="cpu",
             backend="cpu")


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    out = tmp_path_factory.mktemp("rel") / "demos"
    collect_demos(DemoConfig(tasks=["reach"], out_dir=str(out), episodes=3, **SMALL), progress=False)
    return out


@pytest.fixture(scope="module")
def other_demos(tmp_path_factory):
    """Another set of the same task: other point count."""
    out = tmp_path_factory.mktemp("rel_other") / "demos"
    collect_demos(DemoConfig(tasks=["reach"], out_dir=str(out), episodes=3, **{**SMALL, "num_points": 64}), progress=False)
    return out


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def tiny_cfg(demos, run_dir, **kw) -> BCConfig:
    base = dict(
        tasks=["reach"], demos=str(demos), num_train=2, num_val=1,
        encoder=EncoderConfig(kind="clar_scratch", preset="tiny", frozen=True, checkpoint=None),
        hidden=[32, 32], epochs=1, eval_every=1, eval_episodes=2, eval_steps=10, run_dir=str(run_dir),
        progress=False, device="cpu", render_device="cpu", stop_when_all_succeeded=False, backend="cpu",
    )
    base.update(kw)
    return BCConfig(**base)


def _shard(demos: Path) -> Path:
    return demos / "reach" / "shard_00000"


def _bc_recipe():
    sys.path.insert(0, str(REPO / "recipes"))
    import bc as bc_recipe  # recipes/bc.py

    return bc_recipe


def _compose(name, overrides=()):
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(str(REPO / "recipes" / "config"), version_base=None):
        return compose(name, overrides=list(overrides))


# ---------------------------------------------------------------------------------------------- data lost
QUICK = ["collect_steps=20", "num_train=1", "num_val=0", "epochs=1", "eval_every=1", "eval_episodes=1",
         "eval_steps=2", "rerun_episodes=0", "encoder.kind=clar_scratch", "encoder.preset=tiny",
         "encoder.checkpoint=null", "hidden=[8]", "backend=cpu", "device=cpu", "render_device=cpu", "progress=false"]


def test_quickstart_never_deletes_a_folder_it_did_not_write(demos, tmp_path):
    """`recipes/bc.py --config-name quickstart run_dir=X` deleted X whatever it held."""
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep")
    qs_demos = tmp_path / "qs_demos"
    p = subprocess.run([sys.executable, "recipes/bc.py", "--config-name", "quickstart", *QUICK, f"demos={qs_demos}",
                        f"run_dir={mine}"], cwd=REPO, capture_output=True, text=True, timeout=600,
                       env={**os.environ, "PYTHONPATH": str(REPO / "src")})
    assert p.returncode != 0 and "notes.txt" in p.stderr, p.stderr[-2000:]
    assert (mine / "notes.txt").read_text() == "keep"
    assert not qs_demos.exists()  # refused before collecting anything
    # run_dir = the demo folder, or a folder holding it: refused, the demos untouched
    recipe = _bc_recipe()
    d = _copy(demos, tmp_path / "sets" / "demos")
    with pytest.raises(ValueError, match="same folder"):
        recipe.run(_compose("quickstart", QUICK + [f"demos={d}", f"run_dir={d}"]))
    with pytest.raises(FileExistsError, match="data set"):
        recipe.run(_compose("quickstart", QUICK + [f"demos={qs_demos}", f"run_dir={d.parent}"]))
    assert (d / "manifest.json").exists() and _shard(d).exists()


def test_quickstart_replaces_only_its_own_run(tmp_path):
    recipe = _bc_recipe()
    args = QUICK + [f"demos={tmp_path / 'demos'}", f"run_dir={tmp_path / 'run'}"]
    first = recipe.run(_compose("quickstart", args))
    (tmp_path / "run" / "eval_last").mkdir()  # what recipes/eval.py adds: part of the run
    second = recipe.run(_compose("quickstart", args))  # starts afresh: the previous run is replaced
    assert not (tmp_path / "run" / "eval_last").exists() and (tmp_path / "run" / "run.json").exists()
    assert json.dumps(second["tasks"]) == json.dumps(first["tasks"])  # (val MSE is nan: no val demos)
    (tmp_path / "run" / "my_plot.png").write_bytes(b"x")
    with pytest.raises(FileExistsError, match=r"my_plot\.png"):
        recipe.run(_compose("quickstart", args))
    assert (tmp_path / "run" / "results.json").exists()


# ---------------------------------------------------------------------------------------------- mixed runs
def test_resume_refuses_other_demos_cameras_and_backend_by_name(demos, other_demos, tmp_path):
    run = tmp_path / "run"
    train_bc(tiny_cfg(demos, run))
    with pytest.raises(ValueError, match=r"data\.demos\.num_points: stored 128, requested 64"):
        train_bc(tiny_cfg(other_demos, run, epochs=2, resume=True))
    with pytest.raises(ValueError, match=r"(?s)eval_cameras: stored \['corner'\], requested \['corner3'\].*"
                                               r"resume_allow_changes=\[eval_cameras\]"):
        train_bc(tiny_cfg(demos, run, epochs=2, resume=True, eval_cameras=["corner3"]))
    with pytest.raises(ValueError, match=r"backend: stored 'cpu', requested 'warp'"):
        train_bc(tiny_cfg(demos, run, epochs=2, resume=True, backend="warp"))
    assert json.loads((run / "results.json").read_text())["tasks"]["reach"]["final_epoch"] == 1  # nothing continued
    # a deliberate change: accepted, recorded per evaluation and in the results, never merged silently
    res = train_bc(tiny_cfg(demos, run, epochs=2, resume=True, eval_cameras=["corner3"],
                            resume_allow_changes=["eval_cameras"]))
    assert res["eval_cameras"] == [["corner"], ["corner3"]]
    rec = json.loads((run / "run.json").read_text())
    assert rec["changes"] == [{"field": "eval_cameras", "from": ["corner"], "to": ["corner3"]}]
    assert "cameras corner then corner3" in (run / "results.md").read_text()


def test_eval_uses_what_the_run_recorded_not_the_folder_as_it_is_now(demos, other_demos, tmp_path, monkeypatch):
    d = _copy(demos, tmp_path / "demos")
    run = tmp_path / "run"
    res = train_bc(tiny_cfg(d, run))
    shutil.rmtree(d)
    shutil.copytree(other_demos, d)  # the demo folder now holds another set (64 points)
    seen = []
    real = bc_mod.make_eval_pool

    def spy(cfg, identity, tasks, backend, **kw):
        seen.append(identity["num_points"])
        return real(cfg, identity, tasks, backend, **kw)

    monkeypatch.setattr(bc_mod, "make_eval_pool", spy)
    ev = evaluate_run(run, which="last", render_device="cpu", device="cpu", progress=False)
    assert seen == [128] and ev["tasks"]["reach"]["success_rate"] == res["tasks"]["reach"]["final_success"]
    with pytest.raises(ValueError, match=r"data\.demos\.num_points: stored 128, requested 64"):
        evaluate_run(run, which="last", expect={"data": {"demos": {"num_points": 64}}}, progress=False)


# ---------------------------------------------------------------------------------------------- corruption
def test_flipped_byte_in_a_demo_shard_is_refused_naming_the_shard_and_the_command(demos, tmp_path):
    d = _copy(demos, tmp_path / "demos")
    p = _shard(d) / "data" / "action.memmap"
    raw = bytearray(p.read_bytes())
    raw[9] ^= 0x7F  # one byte of one action
    p.write_bytes(bytes(raw))
    with pytest.raises(ValueError) as err:
        train_bc(tiny_cfg(d, tmp_path / "run"))
    msg = str(err.value)
    assert f"{p}: its sha256 differs" in msg
    assert f"delete {d / 'reach'}" in msg and "python recipes/collect.py" in msg
    assert all(k in msg for k in ("height=48", "width=48", "num_points=128", "steps=60", "cameras=[corner]"))
    assert not (tmp_path / "run" / "results.json").exists() and not (tmp_path / "run" / "checkpoints").exists()


@pytest.mark.parametrize("damage", ["truncate", "delete", "meta"])
def test_truncated_or_missing_shard_files_are_refused_and_left_as_they_are(demos, tmp_path, damage):
    d = _copy(demos, tmp_path / "demos")
    data = _shard(d) / "data"
    pc = data / "point_cloud.memmap"
    size = pc.stat().st_size
    if damage == "truncate":
        with open(pc, "r+b") as f:
            f.truncate(size // 2)
        match = rf"point_cloud\.memmap: truncated: {size // 2} bytes on disk, {size} expected"
    elif damage == "delete":
        (data / "step.memmap").unlink()
        match = r"step\.memmap: the file is missing"
    else:
        (data / "meta.json").write_text("{broken")
        match = r"meta\.json: .*sha256 differs|meta\.json: .*truncated"
    with pytest.raises(ValueError, match=match):
        load_demos(d, "reach")
    if damage == "truncate":
        assert pc.stat().st_size == size // 2  # the loader never grows a file back


def test_bad_feature_cache_is_recomputed_with_a_warning(demos, tmp_path):
    d = _copy(demos, tmp_path / "demos")
    first = train_bc(tiny_cfg(d, tmp_path / "a"))
    entry = next(p for p in (d / "reach" / "features").iterdir() if not p.name.startswith("."))
    cache = entry / "data" / "feature.memmap"
    good = cache.read_bytes()
    cache.write_bytes(good[:100])  # truncated
    with pytest.warns(RuntimeWarning, match=r"feature\.memmap: truncated.*recomputing"):
        again = train_bc(tiny_cfg(d, tmp_path / "b"))
    assert again["tasks"] == first["tasks"]
    assert cache.read_bytes() == good  # rewritten whole
    flipped = bytearray(good)
    flipped[-1] ^= 0xFF  # same size, one changed byte
    cache.write_bytes(bytes(flipped))
    with pytest.warns(RuntimeWarning, match="sha256 differs.*recomputing"):
        train_bc(tiny_cfg(d, tmp_path / "c"))
    assert cache.read_bytes() == good
    (entry / "manifest.json").write_text("{broken")
    with pytest.warns(RuntimeWarning, match="recomputing"):
        train_bc(tiny_cfg(d, tmp_path / "d"))
    assert cache.read_bytes() == good


def test_nonfinite_loss_stops_training_naming_epoch_and_batch(demos, tmp_path):
    """A set with absurd actions, its checksums and episode digests recorded for them (nothing on
    disk is damaged: the loss itself is not finite)."""
    from clar_rl.data.demos import episode_digests
    from clar_rl.storage.manifest import sha256_file
    from clar_rl.storage.store import read_memmap_dir

    d = _copy(demos, tmp_path / "demos")
    a = np.memmap(_shard(d) / "data" / "action.memmap", dtype=np.float32, mode="r+")
    a[:] = 3e38  # finite, but its square is not
    a.flush()
    del a
    m = json.loads((_shard(d) / "manifest.json").read_text())
    m["checksums"]["data/action.memmap"] = sha256_file(_shard(d) / "data" / "action.memmap")
    m["episode_sha256"] = episode_digests(read_memmap_dir(_shard(d) / "data")[0])
    (_shard(d) / "manifest.json").write_text(json.dumps(m))
    run = tmp_path / "run"
    with pytest.raises(FloatingPointError, match=r"epoch 1 of 2, batch 1 of \d+ \(task reach\)"):
        train_bc(tiny_cfg(d, run, epochs=2))
    assert not (run / "results.json").exists() and not (run / "checkpoints").exists()


# ---------------------------------------------------------------------------------------------- poisoned folders
def test_refused_or_failed_collection_leaves_nothing_that_refuses_the_corrected_one(tmp_path, monkeypatch):
    out = tmp_path / "demos"
    small = SMALL
    for bad, match in (({"cameras": ["corner9"]}, r"cameras=\['corner9'\]: unknown camera 'corner9'.*'corner2'"),
                       ({"num_points": 0}, "num_points must be a positive integer"),
                       ({"height": 0}, r"height must be an integer >= 1; got 0"),
                       ({"tasks": []}, "tasks is empty"),
                       ({"crop": {"lo": [0, 0, 0]}}, "crop has unknown keys")):
        with pytest.raises(ValueError, match=match):
            collect_demos(DemoConfig(**{"tasks": ["reach"], "out_dir": str(out), "episodes": 1, **small, **bad}),
                          progress=False)
        assert not out.exists()
    from clar_rl.rollout import TaskPool

    def broken(*a, **k):
        raise RuntimeError("the first round failed")

    monkeypatch.setattr(TaskPool, "rollout", broken)
    with pytest.raises(RuntimeError, match="first round"):
        collect_demos(DemoConfig(tasks=["reach"], out_dir=str(out), episodes=1, **small), progress=False)
    assert not (out / "manifest.json").exists()  # no set was started
    monkeypatch.undo()
    stats = collect_demos(DemoConfig(tasks=["reach"], out_dir=str(out), episodes=1, **{**small, "num_points": 64}),
                          progress=False)
    assert stats["reach"]["kept"] == 1


def _lock_in_child(folder: Path, ready: Path) -> subprocess.Popen:
    """Another process holding the folder's lock (plain fcntl: the protocol, not the library)."""
    code = textwrap.dedent(f"""
        import fcntl, os, time
        os.makedirs({str(folder)!r}, exist_ok=True)
        f = open(os.path.join({str(folder)!r}, ".lock"), "a+")
        fcntl.flock(f, fcntl.LOCK_EX)
        open({str(ready)!r}, "w").close()
        time.sleep(120)
    """)
    proc = subprocess.Popen([sys.executable, "-c", code])
    for _ in range(600):
        if ready.exists():
            return proc
        time.sleep(0.05)
    proc.kill()
    raise AssertionError("the child never took the lock")


def test_a_second_writer_of_a_folder_is_refused_naming_it(demos, tmp_path):
    out = tmp_path / "demos"
    child = _lock_in_child(out, tmp_path / "ready")
    try:
        with pytest.raises(RuntimeError, match=rf"{out} is locked by another process"):
            collect_demos(DemoConfig(tasks=["reach"], out_dir=str(out), episodes=1, **SMALL), progress=False)
        assert sorted(p.name for p in out.iterdir()) == [".lock"]  # nothing written
    finally:
        child.kill()
        child.wait()
    run = tmp_path / "run"
    child = _lock_in_child(run, tmp_path / "ready2")
    try:
        with pytest.raises(RuntimeError, match=rf"{run} is locked by another process"):
            train_bc(tiny_cfg(demos, run))
    finally:
        child.kill()
        child.wait()


# ---------------------------------------------------------------------------------------------- unchecked numbers
@pytest.mark.parametrize("kw, match", [
    (dict(batch_size=-1), r"batch_size must be an integer >= 1; got -1"),
    (dict(batch_size=0), r"batch_size must be an integer >= 1; got 0"),
    (dict(tasks=[]), r"tasks is empty: name at least one task"),
    (dict(eval_episodes=-1), r"eval_episodes must be an integer >= 1; got -1"),
    (dict(eval_steps=0), r"eval_steps must be an integer in \[1, 500\], or null for the demos' episode length; got 0"),
    (dict(eval_cameras=["corner9"]), r"eval_cameras=\['corner9'\]: unknown camera"),
    (dict(lr=0.0), r"lr must be a finite number > 0"),
    (dict(hidden=[]), r"hidden is empty"),
    (dict(num_train=2.5), r"num_train must be an integer >= 1; got 2\.5"),
    (dict(rerun_episodes=3, eval_episodes=2), r"rerun_episodes must be in \[0, eval_episodes=2\]"),
    (dict(resume="yes"), r"resume must be true, false or auto"),
])
def test_bc_config_refuses_bad_numbers_naming_the_field(kw, match):
    with pytest.raises(ValueError, match=match):
        BCConfig(**kw)


def test_eval_refuses_bad_numbers_naming_the_field(tmp_path):
    for kw, match in ((dict(episodes=-1), r"episodes must be an integer >= 1, or null for the run.s eval_episodes; got -1"),
                      (dict(steps=0), r"steps must be an integer in \[1, 500\], or null for the run's eval_steps"),
                      (dict(num_workers=0), "num_workers")):
        with pytest.raises(ValueError, match=match):
            evaluate_run(tmp_path / "no_run", **kw)


def test_actions_of_the_wrong_shape_are_refused_not_reshaped():
    from clar_rl.envs import make_metaworld_env
    from clar_rl.envs.warp import MetaWorldWarpEnv
    from clar_rl.rollout import TaskPool

    env = make_metaworld_env("reach", seed=3)
    td = env.reset()
    with pytest.raises(ValueError, match=r"action must have shape \(4,\).*got \(2, 2\)"):
        env.step(td.set("action", torch.zeros(2, 2)))
    env.close()
    warp = MetaWorldWarpEnv("reach", 2, device="cpu", seed=10)
    td = warp.reset()
    with pytest.raises(ValueError, match=r"action must have shape \(2, 4\).*got \(2, 2, 2\)"):
        warp.step(td.set("action", torch.zeros(2, 2, 2)))
    warp.close()
    pool = TaskPool(["reach", "reach"], cloud=CloudSpec(cameras=("corner",), height=32, width=32, num_points=16), max_steps=5, device="cpu", backend=Backend("cpu"))
    try:
        pool.reset([5, 6])
        with pytest.raises(ValueError, match=r"action must have shape \(2, 4\).*got \(2, 2, 2\)"):
            pool.step(torch.zeros(2, 2, 2))
    finally:
        pool.close()


# ---------------------------------------------------------------------------------------------- NaN actions
def test_nonfinite_actions_are_refused_on_both_backends_naming_world_and_step():
    from clar_rl.envs import make_metaworld_env
    from clar_rl.envs.warp import MetaWorldWarpEnv
    from clar_rl.rollout import TaskPool

    env = make_metaworld_env("reach", seed=3)
    td = env.reset()
    td = env.step(td.set("action", torch.zeros(4)))["next"]
    with pytest.raises(ValueError, match=r"MetaWorldEnv\('reach'\): non-finite action \[nan, 0\.0, 0\.0, 0\.0\] in "
                                         r"the env \(seed 3\) at step 1"):
        env.step(td.set("action", torch.tensor([float("nan"), 0.0, 0.0, 0.0])))
    env.close()
    warp = MetaWorldWarpEnv("reach", 2, device="cpu", seed=10)
    td = warp.reset()
    a = torch.zeros(2, 4)
    a[1, 2] = float("inf")
    with pytest.raises(ValueError, match=r"MetaWorldWarpEnv\('reach'\): non-finite action \[0\.0, 0\.0, inf, 0\.0\] "
                                         r"in world 1 \(seed 11\) at step 0"):
        warp.step(td.set("action", a))
    warp.close()
    # a pool says which slot (task, seed), in this process, whatever the backend's workers
    pool = TaskPool(["reach", "reach"], cloud=CloudSpec(cameras=("corner",), height=32, width=32, num_points=16), max_steps=5, device="cpu", backend=Backend("cpu"))
    try:
        pool.reset([5, 6])
        pool.step(torch.zeros(2, 4))
        with pytest.raises(ValueError, match=r"non-finite action \[nan, nan, nan, nan\] in slot 1 \(reach, seed 6\) at step 1"):
            pool.step(torch.tensor([[0.0] * 4, [float("nan")] * 4]))
    finally:
        pool.close()


# ---------------------------------------------------------------------------------------------- paths and hints
def test_missing_demos_command_has_the_stored_settings_and_runs(demos, tmp_path):
    from omegaconf import OmegaConf

    d = _copy(demos, tmp_path / "demos")
    run = tmp_path / "run"
    with pytest.raises(MissingDemos) as err:
        train_bc(tiny_cfg(d, run, num_train=3, num_val=1))  # 4 episodes asked, 3 stored
    assert not run.exists()  # nothing written
    cmd = str(err.value).split("\n  ")[-1]
    for k in ("height=48", "width=48", "num_points=128", "steps=60", "cameras=[corner]", "episodes=4", "backend=cpu"):
        assert k in shlex.split(cmd), (k, cmd)
    # the command's config, as recipes/collect.py builds it, extends this very set
    args = shlex.split(cmd)
    assert args[:2] == ["python", "recipes/collect.py"]
    c = OmegaConf.to_container(_compose("collect", args[2:]), resolve=True)
    c.pop("hydra", None)
    collect_demos(DemoConfig(**c), progress=False)
    res = train_bc(tiny_cfg(d, run, num_train=3, num_val=1))
    assert res["tasks"]["reach"]["episodes"] == 2


def test_eval_from_another_directory_finds_the_runs_encoder(demos, tmp_path, monkeypatch):
    monkeypatch.chdir(REPO)  # the config's encoder path is relative to where the run was trained
    run = tmp_path / "run"
    res = train_bc(tiny_cfg(demos, run, num_train=1, num_val=0, eval_episodes=1, eval_steps=3,
                            encoder=EncoderConfig(kind="clar", checkpoint=CLAR)))
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    ev = evaluate_run(run, which="last", render_device="cpu", device="cpu", progress=False)
    assert ev["tasks"]["reach"]["success_rate"] == res["tasks"]["reach"]["final_success"]


def test_resume_true_with_nothing_to_resume_is_an_error(demos, tmp_path):
    run = tmp_path / "run"
    with pytest.raises(FileNotFoundError, match="holds no checkpoint to resume.*resume=auto"):
        train_bc(tiny_cfg(demos, run, resume=True))
    assert not run.exists()
    first = train_bc(tiny_cfg(demos, run, resume="auto"))  # continue if there is a run, else start it
    assert first["tasks"]["reach"]["final_epoch"] == 1
    assert train_bc(tiny_cfg(demos, run, resume="auto")) == json.loads((run / "results.json").read_text())


def test_total_time_covers_the_interrupted_part_after_a_resume(demos, tmp_path, kill_bc_in_epoch):
    kill_bc_in_epoch(tiny_cfg(demos, tmp_path / "run", epochs=3), 2)
    t = train_bc(tiny_cfg(demos, tmp_path / "run", epochs=3, resume=True))["timings"]
    assert t["total_s"] >= t["train_s"] + t["eval_s"] > 0


# ---------------------------------------------------------------------------------------------- older artifacts
def test_a_run_written_by_an_older_clar_rl_is_neither_resumed_nor_evaluated(demos, tmp_path):
    """A checkpoint whose identity lacks a field this code records (here: the evaluation backend)
    is refused by resume and by evaluation: the one older-artifact error, naming the checkpoint,
    what it lacks and the command that makes the run afresh."""
    from clar_rl.storage.store import OlderArtifact

    run = tmp_path / "run"
    train_bc(tiny_cfg(demos, run))
    (step,) = sorted((run / "checkpoints").glob("step_*"))
    state = json.loads((step / "state.json").read_text())
    identity = json.loads(state["extra"]["run_identity"])
    del identity["backend"]
    state["extra"]["run_identity"] = json.dumps(identity)
    (step / "state.json").write_text(json.dumps(state))
    older = r"step_000001: written by an older clar_rl \(it records no identity backend\); not read: re-create it " \
            r"with a fresh run: python recipes/bc.py"
    with pytest.raises(OlderArtifact, match=older):
        train_bc(tiny_cfg(demos, run, epochs=2, resume=True))
    with pytest.raises(OlderArtifact, match=older):
        evaluate_run(run, which="last", render_device="cpu", device="cpu", progress=False)
