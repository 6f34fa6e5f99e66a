"""Issue 32: no recipe writes into a folder it does not own, one writer per folder at a time, values
checked before anything is written, errors that name the file and a command that works.

One test (at least) per item of the issue, named after what it checks; each failed on commit
1b6562d (the item it covers is in its docstring). Tiny configs throughout: one demo set per
collection setting, one two-epoch run, shared by the tests that read them (copied when changed).
"""

from __future__ import annotations

import errno
import json
import os
import shlex
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch

from clar_rl.data.demos import DemoConfig, MissingDemos, collect_demos, load_demo_task, load_demos
from clar_rl.envs.backend import Backend
from clar_rl.stages.bc import BCConfig, EncoderConfig, train_bc
from clar_rl.storage.manifest import read_manifest, write_manifest
from clar_rl.storage.store import CorruptArtifact, FolderLocked, ForeignFolder

REPO = Path(__file__).resolve().parents[1]
CLAR = REPO / "assets" / "checkpoints" / "clar_small_metaworld35" / "step_001002"
SMALL = dict(steps=60, cameras=["corner"], height=48, width=48, num_points=128, envs_per_task=4, device="cpu",
             backend="cpu")
QUICK = ["collect_steps=20", "num_train=1", "num_val=0", "epochs=1", "eval_every=1", "eval_episodes=1",
         "eval_steps=2", "rerun_episodes=0", "encoder.kind=clar_scratch", "encoder.preset=tiny",
         "encoder.checkpoint=null", "hidden=[8]", "backend=cpu", "device=cpu", "render_device=cpu", "progress=false"]


# ---------------------------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    out = tmp_path_factory.mktemp("w32") / "demos"
    collect_demos(DemoConfig(tasks=["reach"], out_dir=str(out), episodes=3, **SMALL), progress=False)
    return out


@pytest.fixture(scope="module")
def demos_by_one(tmp_path_factory):
    """The same episodes as ``demos``, collected one try per round (three shards)."""
    out = tmp_path_factory.mktemp("w32_one") / "demos"
    collect_demos(DemoConfig(tasks=["reach"], out_dir=str(out), episodes=3, **{**SMALL, "envs_per_task": 1}),
                  progress=False)
    return out


def tiny_cfg(demos, run_dir, **kw) -> BCConfig:
    base = dict(
        tasks=["reach"], demos=str(demos), num_train=2, num_val=0,
        encoder=EncoderConfig(kind="clar_scratch", preset="tiny", frozen=True, checkpoint=None),
        hidden=[16], epochs=2, eval_every=1, eval_episodes=2, eval_steps=5, run_dir=str(run_dir),
        progress=False, device="cpu", render_device="cpu", stop_when_all_succeeded=False, backend="cpu",
    )
    base.update(kw)
    return BCConfig(**base)


@pytest.fixture(scope="module")
def run2(demos, tmp_path_factory):
    """A complete two-epoch run (a checkpoint per epoch, no validation demos)."""
    run = tmp_path_factory.mktemp("w32_run") / "run"
    train_bc(tiny_cfg(demos, run))
    return run


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst, symlinks=True)
    return dst


def _fake_run(run_dir: Path) -> Path:
    """A folder holding what a run writes at its top (its marker and results), nothing trained."""
    from clar_rl.stages.bc import write_run_record

    run_dir.mkdir(parents=True, exist_ok=True)
    write_run_record(run_dir, {"tasks": ["reach"]}, {"seed": 0})
    (run_dir / "results.json").write_text("{}")
    return run_dir


def _compose(name, overrides=()):
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(str(REPO / "recipes" / "config"), version_base=None):
        return compose(name, overrides=list(overrides))


def _recipe(name):
    sys.path.insert(0, str(REPO / "recipes"))
    try:
        import importlib

        return importlib.import_module(name)
    finally:
        sys.path.remove(str(REPO / "recipes"))


class _LockHolder:
    """Another process holding ``folder``'s lock (``flock`` on ``<folder>/.lock``, as
    :class:`clar_rl.storage.store.FolderLock` takes it) until closed: a second job."""

    def __init__(self, folder: Path):
        folder.mkdir(parents=True, exist_ok=True)
        self.proc = subprocess.Popen([sys.executable, "-c", textwrap.dedent(f"""
            import fcntl, os, sys
            fd = os.open({str(folder / ".lock")!r}, os.O_RDWR | os.O_CREAT, 0o644)
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            print("held", flush=True)
            sys.stdin.readline()
        """)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        assert self.proc.stdout.readline().strip() == "held"

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.proc.communicate("\n", timeout=30)


# ---------------------------------------------------------------------------------------------- data lost or mixed
def test_quickstart_holds_the_runs_lock_before_it_collects_or_clears(tmp_path):
    """Item 1: a second quickstart on a live run_dir deleted the first's run (its .lock too) and
    wrote beside it."""
    run = _fake_run(tmp_path / "run")
    lock_inode = None
    with _LockHolder(run):
        lock_inode = (run / ".lock").stat().st_ino
        with pytest.raises(FolderLocked, match="another process"):
            _recipe("bc").run(_compose("quickstart", QUICK + [f"demos={tmp_path / 'qs_demos'}", f"run_dir={run}"]))
    assert (run / "run.json").is_file() and (run / "results.json").read_text() == "{}"
    assert (run / ".lock").stat().st_ino == lock_inode
    assert not (tmp_path / "qs_demos").exists()  # refused before collecting


def test_quickstart_never_deletes_user_files_at_any_depth(demos, tmp_path):
    """Item 2: only top-level names were checked: a user file under checkpoints/ or a user folder
    eval_last/ was deleted without a word."""
    from clar_rl.stages.bc import clear_run_dir

    run = _fake_run(tmp_path / "run")
    (run / "checkpoints").mkdir()
    (run / "checkpoints" / "notes.txt").write_text("mine")
    with pytest.raises(ForeignFolder, match=r"checkpoints/notes\.txt"):
        clear_run_dir(run, demos)
    (run / "checkpoints" / "notes.txt").unlink()
    (run / "eval_last").mkdir()
    (run / "eval_last" / "plot.png").write_bytes(b"x")
    with pytest.raises(ForeignFolder, match=r"eval_last/plot\.png"):
        clear_run_dir(run, demos)
    assert (run / "eval_last" / "plot.png").exists() and (run / "run.json").exists()
    (run / "eval_last" / "plot.png").unlink()
    (run / "eval_last" / "eval.json").write_text("{}")  # what recipes/eval.py writes: part of the run
    clear_run_dir(run, demos)
    assert not (run / "run.json").exists() and not (run / "eval_last" / "eval.json").exists()


def test_demo_recipe_refuses_a_folder_holding_another_artifact(tmp_path):
    """Item 3: recipes/demo.py out_dir=X overwrote X's manifest.json (a demo set, a pre-training
    set, a run)."""
    from clar_rl.stages.demo import DemoRunConfig, run

    targets = {}
    for name, kind in (("demo_set", "clar_rl.demos"), ("pretrain_set", "clar_pretrain_dataset")):
        write_manifest(tmp_path / name, kind=kind, format_version=1)
        targets[tmp_path / name] = "manifest.json"
    targets[_fake_run(tmp_path / "bc_run")] = "run.json"
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "summary.md").write_text("my notes")
    targets[tmp_path / "mine"] = "summary.md"
    for folder, name in targets.items():
        before = (folder / name).read_bytes()
        cfg = DemoRunConfig(task="reach", cameras=["corner"], height=32, width=32, num_points=64, steps=1, num_envs=1,
                            rerun=False, picture_step=0, device="cpu", out_dir=str(folder))
        with pytest.raises(ForeignFolder, match="refusing to write a demo into it"):
            run(cfg)
        assert (folder / name).read_bytes() == before, folder


def _pretrain(run_dir, **over):
    from tensordict import TensorDict

    from clar_rl.stages.pretrain import _run as pretrain_run

    sys.path.insert(0, str(REPO / "tests"))
    from test_train import StandIn

    g = torch.Generator().manual_seed(1)
    data = TensorDict(x=torch.randn(24, 6, generator=g), y=torch.randn(24, 1, generator=g),
                      point_cloud=torch.randn(24, 40, 3, generator=g), batch_size=[24])
    cfg = {"data": {"path": "unused", "num_points": 32}, "run_dir": str(run_dir), "device": "cpu", "progress": False,
           "optim": {"total_steps": 2, "warmup_steps": 1, "batch_size": 8}, "checkpoint": {"every_n_steps": 2}, **over}
    return pretrain_run.run(cfg, model_builder=lambda c, t: StandIn(), data_builder=lambda c: (data, []))


def test_pretraining_refuses_a_run_dir_it_does_not_own(tmp_path, monkeypatch):
    """Item 4: recipes/pretrain.py wrote into any non-empty run_dir (a user folder, a data set),
    and run_dir='' into the current directory."""
    user = tmp_path / "user"
    user.mkdir()
    (user / "losses.csv").write_text("my numbers\n")
    with pytest.raises(ForeignFolder, match=r"losses\.csv"):
        _pretrain(user)
    assert (user / "losses.csv").read_text() == "my numbers\n" and sorted(p.name for p in user.iterdir()) == ["losses.csv"]
    write_manifest(tmp_path / "set", kind="clar_rl.demos", format_version=1)
    with pytest.raises(ForeignFolder, match="clar_rl.demos"):
        _pretrain(tmp_path / "set")
    assert sorted(p.name for p in (tmp_path / "set").iterdir()) == ["manifest.json"]
    monkeypatch.chdir(tmp_path / "user")
    with pytest.raises(ValueError, match="run_dir must name the run's folder"):
        _pretrain("")
    assert sorted(p.name for p in user.iterdir()) == ["losses.csv"]
    res = _pretrain(tmp_path / "fresh")  # its own folder: written, and resumed
    assert res.step == 2 and read_manifest(tmp_path / "fresh", "run.json")["kind"] == "clar_rl.pretrain.run"
    assert _pretrain(tmp_path / "fresh", resume=True).step == 2


def test_two_pretrainings_never_share_a_run_dir(tmp_path):
    """Item 5: two recipes/pretrain.py on one run_dir both ran, their checkpoints and logs mixed."""
    run = tmp_path / "run"
    with _LockHolder(run):
        with pytest.raises(FolderLocked, match="another process"):
            _pretrain(run)
    assert sorted(p.name for p in run.iterdir()) == [".lock"]


def test_build_pretrain_data_and_tables_write_only_into_their_own_folders(tmp_path, monkeypatch):
    """Items 1-5 (every writer): the tables runner wrote into a folder of user files; the data set
    builder checked visible top-level names only and took no lock."""
    from clar_rl.data import _pretrain as pretrain
    from clar_rl.data import PretrainBuildConfig
    from clar_rl.experiments import tables

    def boom(*args, **kw):
        raise RuntimeError("the build started")

    monkeypatch.setattr(pretrain, "_generate_shard", boom)
    user = tmp_path / "user"
    (user / "sub").mkdir(parents=True)
    (user / "sub" / "notes.txt").write_text("mine")
    demo = {"out_dir": str(tmp_path / "d"), "episodes": 1, "steps": 1, "envs_per_task": 1, "max_attempts": 1,
            "height": 16, "width": 16, "num_points": 32, "device": "cpu", "backend": "cpu"}
    with pytest.raises(ForeignFolder, match=r"refusing to write tables into it.*sub"):
        tables.run(tables.TablesConfig.from_dict({"table": "multitask", "out_dir": str(user), "demo": demo}))
    assert not (tmp_path / "d").exists()  # refused before collecting
    (tmp_path / "hidden").mkdir()
    (tmp_path / "hidden" / ".notes").write_text("mine")
    build = {"out_dir": str(tmp_path / "hidden"), "tasks": ["reach"], "steps_per_episode": 2, "device": "cpu",
             "progress": False}
    with pytest.raises(ForeignFolder, match=r"refusing to build a data set into it.*\.notes"):
        pretrain.run_pretrain_build(PretrainBuildConfig.from_dict(build))
    assert [p.name for p in (tmp_path / "hidden").iterdir()] == [".notes"]
    with _LockHolder(tmp_path / "set"):
        with pytest.raises(FolderLocked, match="another process"):
            pretrain.run_pretrain_build(PretrainBuildConfig.from_dict({**build, "out_dir": str(tmp_path / "set")}))
    assert sorted(p.name for p in (tmp_path / "set").iterdir()) == [".lock"]


def _checkpoint(root: Path, seed: int, step: int = 5) -> Path:
    from clar_rl.storage.checkpoint import save_checkpoint

    torch.manual_seed(seed)
    model = torch.nn.Linear(4, 3)
    return save_checkpoint(root, model=model, optimizer=torch.optim.AdamW(model.parameters()), step=step,
                           config={"seed": seed})


def test_travel_export_never_replaces_another_runs_checkpoint(tmp_path, capsys):
    """Item 6: checkpoint_travel SRC DST replaced DST's checkpoint of the same step of another run."""
    from clar_rl.storage.checkpoint import CheckpointError, load_checkpoint
    from clar_rl.storage.checkpoint_travel import export_travel_checkpoint, main

    a, b = _checkpoint(tmp_path / "a", seed=0), _checkpoint(tmp_path / "b", seed=1)
    dst = tmp_path / "dst"
    export_travel_checkpoint(a, dst)
    before = {p.name: p.read_bytes() for p in (dst / "step_000005").iterdir()}
    with pytest.raises(CheckpointError, match=r"step_000005.*another checkpoint"):
        export_travel_checkpoint(b, dst)
    assert main([str(b), str(dst)]) == 2 and "another checkpoint" in capsys.readouterr().err
    assert {p.name: p.read_bytes() for p in (dst / "step_000005").iterdir()} == before
    export_travel_checkpoint(a, dst)  # its own export again: replaced by the same
    model = torch.nn.Linear(4, 3)
    load_checkpoint(dst, model)
    torch.manual_seed(0)
    assert torch.allclose(model.weight, torch.nn.Linear(4, 3).weight, atol=1e-2)  # a's weights (bf16)
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "todo.txt").write_text("mine")
    with pytest.raises(ForeignFolder, match=r"todo\.txt"):
        export_travel_checkpoint(a, tmp_path / "notes")


def test_a_runs_identity_holds_its_encoders_content(tmp_path):
    """Item 7: the identity recorded the encoder checkpoint's path only: other weights at that
    path, or a pre-training run whose latest moved on, resumed with `changes: []`."""
    from clar_rl.stages.bc import ConfigMismatch, check_resume, run_identity

    enc = tmp_path / "pretrain_run" / "checkpoints"
    shutil.copytree(CLAR, enc / CLAR.name)
    (enc / "latest").write_text(CLAR.name + "\n")
    cfg = BCConfig(tasks=["reach"], encoder=EncoderConfig(kind="clar", checkpoint=str(tmp_path / "pretrain_run")))
    data = {"demos": {"cameras": ["corner"]}, "episodes": {"reach": "x"}}
    first = run_identity(cfg, data, "cpu")
    assert check_resume(first, run_identity(cfg, data, "cpu"), checkpoint=enc) == []
    # other weights copied to the same path
    shutil.rmtree(enc / CLAR.name)
    shutil.copytree(_checkpoint(tmp_path / "other", seed=3, step=1002), enc / CLAR.name)
    with pytest.raises(ConfigMismatch, match=r"encoder\.checkpoint_sha256"):
        check_resume(first, run_identity(cfg, data, "cpu"), checkpoint=enc,
                     allow=["encoder.checkpoint_sha256"])
    # the pre-training run's latest moves on
    shutil.rmtree(enc / CLAR.name)
    shutil.copytree(CLAR, enc / CLAR.name)
    assert check_resume(first, run_identity(cfg, data, "cpu"), checkpoint=enc) == []
    _checkpoint(enc, seed=3, step=2000)  # written as the run goes on: latest -> step_002000
    with pytest.raises(ConfigMismatch, match=r"encoder\.checkpoint_sha256"):
        check_resume(first, run_identity(cfg, data, "cpu"), checkpoint=enc)


def test_a_shard_without_its_manifest_is_refused_with_a_command_that_works(demos_by_one, tmp_path):
    """Item 8: a shard whose manifest.json was deleted was skipped (episode 2 served as episode
    0); the suggested collection then crashed with FileExistsError."""
    from omegaconf import OmegaConf

    d = _copy(demos_by_one, tmp_path / "demos")
    shards = sorted((d / "reach").glob("shard_*"))
    assert len(shards) == 3
    (shards[0] / "manifest.json").unlink()
    with pytest.raises(CorruptArtifact, match=r"shard_00000: its manifest\.json is missing") as err:
        load_demo_task(d, "reach", num_episodes=2)
    with pytest.raises(CorruptArtifact, match=r"shard_00000: its manifest\.json is missing"):
        collect_demos(DemoConfig(tasks=["reach"], out_dir=str(d), episodes=3, **{**SMALL, "envs_per_task": 1}),
                      progress=False)
    # the message's own remedy works: delete the task, run the printed command
    msg = str(err.value)
    assert f"delete {shlex.quote(str(d / 'reach'))} and run" in msg
    shutil.rmtree(d / "reach")
    args = shlex.split(msg.split("\n  ")[-1])
    c = OmegaConf.to_container(_compose("collect", args[2:]), resolve=True)
    collect_demos(DemoConfig.from_dict(c), progress=False)
    assert torch.equal(load_demos(d, "reach").get("seed"), load_demos(demos_by_one, "reach").get("seed"))


def test_tables_refuse_a_seed_given_twice():
    """Item 9: seeds=[0,0] pooled one run twice and narrowed the interval."""
    from clar_rl.experiments.tables import TablesConfig

    with pytest.raises(ValueError, match=r"seeds lists \[0\] more than once"):
        TablesConfig.from_dict({"seeds": [0, 1, 0]})


def test_eval_writes_only_into_an_empty_folder_or_its_own(run2, demos, tmp_path):
    """Item 10: recipes/eval.py out_dir= wrote into a demo set and over a user's eval.json."""
    from clar_rl.stages.bc._training import evaluate_run

    d = _copy(demos, tmp_path / "demos")
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "eval.json").write_text('{"mine": 1}')
    for folder, name in ((d, "manifest.json"), (mine, "eval.json")):
        before = (folder / name).read_bytes()
        with pytest.raises(ForeignFolder, match="refusing to write an evaluation into it"):
            evaluate_run(run2, which="last", out_dir=str(folder), render_device="cpu", device="cpu", progress=False)
        assert (folder / name).read_bytes() == before
    ev = evaluate_run(run2, which="last", out_dir=str(tmp_path / "ev"), render_device="cpu", device="cpu",
                      progress=False)
    assert read_manifest(tmp_path / "ev")["kind"] == "clar_rl.bc.eval" and ev["tasks"]["reach"]["n"] == 2


# ---------------------------------------------------------------------------------------------- values
@pytest.mark.parametrize("override, field", [("multitask=no", "multitask"), ("encoder.frozen=no", "encoder.frozen"),
                                             ("progress=off", "progress"),
                                             ("stop_when_all_succeeded=no", "stop_when_all_succeeded")])
def test_flags_are_true_or_false_never_a_word(override, field):
    """Item 11: Hydra hands `no` / `off` over as strings, which the BC config took for true."""
    with pytest.raises(ValueError, match=rf"{field} must be true or false.*got '(no|off)'"):
        _recipe("bc").config(_compose("bc", [override]))


@pytest.mark.parametrize("kw, field", [
    (dict(device="banana"), "device must be auto, cpu"),
    (dict(render_device="banana"), "render_device must be cpu"),
    (dict(seed=2**70), r"seed must be an integer in \[0, 4294967295\]"),
    (dict(encoder={"kind": "clar", "checkpoint": "/no/such/checkpoint"}), "encoder.checkpoint=/no/such"),
    (dict(encoder={"kind": "clar_scratch", "preset": "huge", "checkpoint": None}), "encoder.preset 'huge'"),
    (dict(multitask=True, text_features="/no/such.pt"), "text_features=/no/such.pt"),
    (dict(hidden=[1000000, 1000000]), r"hidden must be an integer in \[1, 8192\]"),
])
def test_values_are_checked_before_the_run_folder_exists(demos, tmp_path, kw, field):
    """Item 12: these were checked only after run.json and .lock existed."""
    run = tmp_path / "run"
    with pytest.raises((ValueError, FileNotFoundError), match=field):
        train_bc(tiny_cfg(demos, run, **kw))
    assert not run.exists()


def test_the_default_encoder_is_found_from_another_directory(tmp_path, monkeypatch):
    """Item 12: from another directory training did not find the default (relative) checkpoint."""
    from clar_rl.stages.bc import build_policy

    monkeypatch.chdir(tmp_path)
    policy = build_policy(BCConfig(tasks=["reach"]))  # encoder.checkpoint: assets/... (relative to the checkout)
    assert policy.encoder.out_dim > 0


def test_unknown_nested_fields_are_named():
    """Item 13: +encoder.foo=1 (bc), +foo=1 (collect), +bc.foo=1 (tables) raised a bare TypeError."""
    from clar_rl.experiments.tables import TablesConfig

    with pytest.raises(ValueError, match=r"unknown BC config fields \['encoder\.foo'\]; valid: \['kind'"):
        _recipe("bc").config(_compose("bc", ["+encoder.foo=1"]))
    with pytest.raises(ValueError, match=r"unknown collect config fields \['foo'\]; valid: \['tasks', 'out_dir'"):
        _recipe("collect").config(_compose("collect", ["+foo=1"]))
    with pytest.raises(ValueError, match=r"unknown BC config fields \['bc\.foo'\]"):
        TablesConfig.from_dict({"bc": {"foo": 1}})
    with pytest.raises(ValueError, match=r"unknown collect config fields \['demo\.foo'\]"):
        TablesConfig.from_dict({"demo": {"foo": 1}})


def test_a_failed_first_collection_leaves_nothing_that_refuses_the_corrected_one(tmp_path):
    """Item 14: a collection that failed (no success) left a manifest, so the corrected command
    (more steps) was refused as a mismatch."""
    out = tmp_path / "demos"
    quick = {**SMALL, "steps": 25, "envs_per_task": 1}  # handle-press: the expert succeeds in ~20 steps
    with pytest.raises(RuntimeError, match=r"handle-press: only 0 of 1 expert episodes succeeded within 1 steps"):
        collect_demos(DemoConfig(tasks=["handle-press"], out_dir=str(out), episodes=1,
                                 **{**quick, "steps": 1, "max_attempts": 1}), progress=False)
    assert [p.name for p in out.iterdir() if not p.name.startswith(".")] == []
    done = collect_demos(DemoConfig(tasks=["handle-press"], out_dir=str(out), episodes=1, **quick), progress=False)
    assert done["handle-press"]["kept"] == 1


@pytest.mark.parametrize("field, value, match", [
    ("action_noise", float("nan"), "action_noise must be a finite number >= 0"),
    ("camera", {"target_jitter": float("nan")}, "camera.target_jitter must be a finite number >= 0"),
    ("max_depth", float("nan"), "max_depth must be a finite number > 0"),
    ("max_depth", -1.0, "max_depth must be a finite number > 0"),
])
def test_pretraining_data_values_are_finite_before_anything_is_written(tmp_path, field, value, match):
    """Item 15: NaN (and max_depth=-1) passed the checks, failed part way and left a manifest that
    refused the corrected command and the identical one (NaN != NaN)."""
    from clar_rl.data import PretrainBuildConfig

    with pytest.raises(ValueError, match=match):
        PretrainBuildConfig.from_dict({"out_dir": str(tmp_path / "set"), field: value})
    assert not (tmp_path / "set").exists()


def test_a_failed_first_build_leaves_nothing_that_refuses_the_corrected_one(tmp_path, monkeypatch):
    """Item 15: a build that failed before its first shard left a manifest refusing the next config."""
    from clar_rl.data import _pretrain as pretrain
    from clar_rl.data import PretrainBuildConfig
    from clar_rl.data import run_pretrain_build as run

    class Boom(RuntimeError):
        pass

    def boom(*args, **kw):
        raise Boom("no shard")

    monkeypatch.setattr(pretrain, "_TaskRollouts", lambda *a, **kw: type("W", (), {"close": lambda self: None})())
    monkeypatch.setattr(pretrain, "_generate_shard", boom)
    base = {"out_dir": str(tmp_path / "set"), "tasks": ["reach"], "steps_per_episode": 2, "image_size": 16,
            "num_points": 32, "device": "cpu", "backend": "cpu", "progress": False}
    with pytest.raises(Boom):
        run(PretrainBuildConfig.from_dict(base))
    with pytest.raises(Boom):  # another config: not refused as a mismatch
        run(PretrainBuildConfig.from_dict({**base, "seed": 7}))


def test_crop_seeds_eval_device_and_pool_workers_are_checked(tmp_path):
    """Item 16: crop={table_z:abc} failed inside collection, seeds=[-1] after collecting;
    EvalConfig(device='banana') and TaskPool(num_workers=0) were accepted."""
    from clar_rl.experiments.tables import TablesConfig
    from clar_rl.rollout import TaskPool
    from clar_rl.stages.bc import EvalConfig

    with pytest.raises(ValueError, match=r"crop\.table_z must be a finite number.*got 'abc'"):
        DemoConfig(tasks=["reach"], out_dir=str(tmp_path / "d"), crop={"table_z": "abc"})
    with pytest.raises(ValueError, match=r"crop\.low\[2\] must be a finite number"):
        DemoConfig(tasks=["reach"], out_dir=str(tmp_path / "d"), crop={"low": [-1, -1, float("-inf")], "high": [1, 1, 1]})
    with pytest.raises(ValueError, match=r"seeds must be an integer in \[0, 4294967295\]; got -1"):
        TablesConfig.from_dict({"seeds": [-1]})
    with pytest.raises(ValueError, match="device must be auto, cpu, cuda or cuda:N; got 'banana'"):
        EvalConfig(run_dir="runs/x", device="banana")
    with pytest.raises(ValueError, match="num_workers must be an integer >= 1; got 0"):
        TaskPool(["reach"], num_workers=0, device="cpu", backend=Backend("cpu"))
    assert not (tmp_path / "d").exists()


# ---------------------------------------------------------------------------------------------- errors and hints
def test_a_broken_manifest_names_its_file(demos, tmp_path):
    """Item 17: a broken manifest.json (demo set, task, checkpoint, pre-training set) raised a bare
    JSONDecodeError naming no file."""
    from clar_rl.data import PretrainDataset
    from clar_rl.storage.checkpoint import load_checkpoint

    for rel in ("manifest.json", "reach/manifest.json"):
        d = _copy(demos, tmp_path / rel.replace("/", "_"))
        (d / rel).write_text('{"kind": "clar_rl.demos", ')
        with pytest.raises(ValueError, match=rf"{d / rel}: not a readable manifest"):
            load_demo_task(d, "reach")
    ck = _checkpoint(tmp_path / "ck", seed=0)
    (ck / "manifest.json").write_text("{")
    with pytest.raises(ValueError, match=rf"{ck / 'manifest.json'}: not a readable manifest"):
        load_checkpoint(ck, torch.nn.Linear(4, 3))
    (tmp_path / "set").mkdir()
    (tmp_path / "set" / "manifest.json").write_text("[1, 2")
    with pytest.raises(ValueError, match=rf"{tmp_path / 'set' / 'manifest.json'}: not a readable manifest"):
        PretrainDataset(tmp_path / "set")


def test_a_damaged_last_checkpoint_resumes_from_the_one_before(run2, demos, tmp_path):
    """Item 17: on resume a damaged checkpoint manifest read as 'is or contains a data set', with no
    fallback to the previous checkpoint."""
    run = _copy(run2, tmp_path / "run")
    (run / "checkpoints" / "step_000002" / "manifest.json").write_text('{"kind": ')
    with pytest.warns(UserWarning, match=r"step_000002, which is missing, incomplete or damaged"):
        res = train_bc(tiny_cfg(demos, run, epochs=3, resume=True))
    assert res["tasks"]["reach"]["final_epoch"] == 3
    assert read_manifest(run / "checkpoints" / "step_000002")["counts"]["step"] == 2  # rewritten by the resume


def test_a_full_disk_while_writing_a_shard_is_an_error_and_the_collection_resumes(tmp_path, monkeypatch):
    """Item 18: a full disk while a shard was written killed collect.py with SIGBUS (no message)."""
    def full(fd, offset, length):
        raise OSError(errno.ENOSPC, "No space left on device")

    out = tmp_path / "demos"
    cfg = DemoConfig(tasks=["handle-press"], out_dir=str(out), episodes=1, **{**SMALL, "steps": 25, "envs_per_task": 1})
    with monkeypatch.context() as m:
        m.setattr(os, "posix_fallocate", full)
        with pytest.raises(OSError, match=r"no space left on the device for .*shard_00000.*run the same command again") as err:
            collect_demos(cfg, progress=False)
    assert err.value.errno == errno.ENOSPC
    assert not list((out / "handle-press").glob(".tmp-*")) and not list((out / "handle-press").glob("shard_*"))
    assert collect_demos(cfg, progress=False)["handle-press"]["kept"] == 1


def test_missing_demos_command_repeats_every_setting_and_quotes_paths(tmp_path):
    """Item 19: the MissingDemos command omitted sitegroup and camera_randomization (refused for a
    sites-off set), did not quote paths with spaces, and suggested collecting into a pre-training set."""
    from omegaconf import OmegaConf

    from clar_rl.data.demos import DEMO_KIND

    root = tmp_path / "my demos"
    made = DemoConfig(tasks=["reach"], out_dir=str(root), sitegroup=[0, 0, 0, 0, 0, 0], num_points=256,
                      camera_randomization={"azimuth_deg": [-10, 10], "per": "episode"}, backend="cpu")
    write_manifest(root, kind=DEMO_KIND, format_version=1, extra={"identity": made.identity()})
    with pytest.raises(MissingDemos) as err:
        load_demo_task(root, "reach", num_episodes=4)
    args = shlex.split(str(err.value).split("\n  ")[-1])
    assert args[:2] == ["python", "recipes/collect.py"] and f"out_dir={root}" in args
    again = DemoConfig.from_dict(OmegaConf.to_container(_compose("collect", args[2:]), resolve=True))
    assert again.identity() == made.identity() and again.out_dir == str(root) and again.episodes == 4
    write_manifest(tmp_path / "pre", kind="clar_pretrain_dataset", format_version=1)
    with pytest.raises(MissingDemos, match="'clar_pretrain_dataset' artifact, not a demo set") as err:
        load_demo_task(tmp_path / "pre", "reach")
    assert f"out_dir={tmp_path / 'pre'} " not in str(err.value)


def test_a_quickstart_run_dir_that_is_a_link_is_emptied_through_it(demos, tmp_path):
    """Item 20: a quickstart run_dir that is a symlink: a bare OSError after collecting."""
    from clar_rl.stages.bc import clear_run_dir

    real = _fake_run(tmp_path / "real")
    link = tmp_path / "link"
    link.symlink_to(real, target_is_directory=True)
    clear_run_dir(link, demos)
    assert link.is_symlink() and real.is_dir() and not (real / "run.json").exists()


def test_the_same_episodes_collected_in_other_rounds_are_the_same_data(demos, demos_by_one):
    """Item 21: bit-identical episodes recollected with another envs_per_task were refused on
    resume, naming only hashes; envs_per_task was recorded nowhere."""
    from clar_rl.stages.bc import data_identity

    assert torch.equal(load_demos(demos, "reach").get("action"), load_demos(demos_by_one, "reach").get("action"))
    assert data_identity(demos, ["reach"], 3)["episodes"] == data_identity(demos_by_one, ["reach"], 3)["episodes"]
    assert load_demo_task(demos, "reach").digest == load_demo_task(demos_by_one, "reach").digest
    assert read_manifest(demos_by_one / "reach")["envs_per_task"] == 1
    assert {read_manifest(s)["envs_per_task"] for s in (demos_by_one / "reach").glob("shard_*")} == {1}


# ---------------------------------------------------------------------------------------------- low
def test_a_shard_manifest_without_checksums_is_refused(demos, tmp_path):
    """Item 22: removing `checksums` from a shard manifest turned verification off without a word
    (now: such a shard, an older clar_rl's, is not read)."""
    from clar_rl.storage.store import OlderArtifact

    d = _copy(demos, tmp_path / "demos")
    shard = d / "reach" / "shard_00000"
    m = json.loads((shard / "manifest.json").read_text())
    del m["checksums"]
    (shard / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(OlderArtifact, match=r"shard_00000/manifest\.json: written by an older clar_rl \(its manifest "
                                            r"records no checksums\)"):
        load_demo_task(d, "reach")


def test_a_pretraining_set_written_by_an_older_clar_rl_is_neither_read_nor_extended(tmp_path):
    """A pre-training data set whose config lacks a field this code records (here: backend) is
    refused by the reader and by a resumed build: the one older-artifact error, naming the
    manifest, what it lacks and the command that rebuilds it."""
    from tensordict import TensorDict

    from clar_rl.data import PretrainDataConfig
    from clar_rl.data import PretrainDataset, ShardedDatasetWriter
    from clar_rl.storage.store import OlderArtifact

    config = PretrainDataConfig(tasks=["reach"], backend="cpu").to_dict()

    def writer():
        return ShardedDatasetWriter(tmp_path / "set", config=config, seed=0, num_samples=2, shard_size=2,
                                    tasks=[{"name": "reach", "descriptions": []}], layout={"source": "metaworld"})

    w = writer()
    w.open()
    w.write_shard(0, TensorDict({"task_id": torch.zeros(2, dtype=torch.int64)}, batch_size=[2]))
    assert w.finalize() and len(PretrainDataset(tmp_path / "set")) == 2
    m = read_manifest(tmp_path / "set")
    del m["config"]["backend"]
    (tmp_path / "set" / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(OlderArtifact, match=r"set/manifest\.json: written by an older clar_rl \(its manifest lacks "
                                            r"config\.backend\); not read: re-create it with python "
                                            r"recipes/build_pretrain_data\.py"):
        PretrainDataset(tmp_path / "set")
    with pytest.raises(OlderArtifact, match=r"\(its config lacks backend\); not read: re-create it with another "):
        writer().open()


def test_latest_and_listed_files_never_lead_outside_the_checkpoint(tmp_path):
    """Item 23: a checkpoint's `latest` pointing outside its run, and a manifest listing
    ../../x.safetensors, were followed."""
    from clar_rl.storage.checkpoint import CheckpointError, latest_checkpoint, load_checkpoint

    own = _checkpoint(tmp_path / "run" / "checkpoints", seed=0, step=1)
    _checkpoint(tmp_path / "elsewhere", seed=1, step=9)
    (tmp_path / "run" / "checkpoints" / "latest").write_text("../../elsewhere/step_000009\n")
    with pytest.warns(UserWarning, match="not a step directory"):
        assert latest_checkpoint(tmp_path / "run") == own
    m = json.loads((own / "manifest.json").read_text())
    m["checksums"]["../../x.safetensors"] = "0" * 64
    (own / "manifest.json").write_text(json.dumps(m))
    (tmp_path / "x.safetensors").write_bytes(b"")
    with pytest.raises(CheckpointError, match=r"'\.\./\.\./x\.safetensors' lies outside it"):
        load_checkpoint(own, torch.nn.Linear(4, 3))


def test_feature_cache_key_holds_the_encoders_settings(tmp_path):
    """Item 24: the feature-cache key ignored the encoder's non-weight config (num_groups 8 was
    served the 16 one's features)."""
    from clar_rl.models import CLAREncoder, CLAREncoderConfig
    from clar_rl.policies import CLARFeature
    from clar_rl.stages.bc import cached_features

    torch.manual_seed(0)
    a = CLARFeature(CLAREncoder(CLAREncoderConfig.preset("tiny", num_groups=16))).eval()
    b = CLARFeature(CLAREncoder(CLAREncoderConfig.preset("tiny", num_groups=8))).eval()
    b.load_state_dict(a.state_dict())  # the same weights, other grouping
    pts = torch.rand(6, 64, 3, generator=torch.Generator().manual_seed(0))
    cpu = torch.device("cpu")
    fa = cached_features(a, pts, tmp_path / "features", {"task": "reach"}, cpu)
    fb = cached_features(b, pts, tmp_path / "features", {"task": "reach"}, cpu)
    with torch.no_grad():
        assert torch.allclose(fb, b(pts), atol=1e-5) and not torch.allclose(fa, fb, atol=1e-3)


def test_a_complete_run_asked_for_fewer_epochs_is_refused(run2, demos, tmp_path):
    """Item 25: a complete run asked for fewer epochs returned the longer run's results."""
    from clar_rl.stages.bc import ConfigMismatch

    run = _copy(run2, tmp_path / "run")
    with pytest.raises(ConfigMismatch, match=r"the run has trained 2 epochs and epochs=1 asks for fewer"):
        train_bc(tiny_cfg(demos, run, epochs=1, resume=True))
    assert train_bc(tiny_cfg(demos, run, epochs=2, resume=True))["tasks"]["reach"]["final_epoch"] == 2


def test_results_and_manifests_are_strict_json(run2, tmp_path):
    """Item 26: results.json held NaN (no validation demos), crop bounds were stored as Infinity."""
    def strict(text):
        return json.loads(text, parse_constant=lambda c: pytest.fail(f"non-strict JSON constant {c}"))

    results = strict((run2 / "results.json").read_text())
    assert results["tasks"]["reach"]["final_val_mse"] is None  # no validation demos: null, not NaN
    write_manifest(tmp_path, kind="x", format_version=1, extra={"bound": float("inf"), "v": [float("nan")]})
    assert strict((tmp_path / "manifest.json").read_text())["v"] == [None]
    with pytest.raises(ValueError, match=r"crop\.high\[0\] must be a finite number"):
        DemoConfig(tasks=["reach"], crop={"high": [float("inf"), 1.0, 1.0]})
