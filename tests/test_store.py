"""clar_rl.storage.store: atomic writes, verified reads, the one identity check, folder locks, owned folders."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from clar_rl.storage import store
from clar_rl.storage.manifest import atomic_file, sha256_file
from clar_rl.storage.store import (
    ArtifactMismatch,
    CorruptArtifact,
    FolderLock,
    FolderLocked,
    ForeignFolder,
    atomic_dir,
    check_identity,
    check_owned_dir,
    clear_owned_dir,
    read_memmap_dir,
    read_verified,
)

SRC = str(Path(__file__).resolve().parents[1] / "src")


# ---------------------------------------------------------------------------------------------- atomic writes
def test_atomic_dir_renames_when_complete_and_leaves_nothing_when_interrupted(tmp_path):
    final = tmp_path / "shard_00000"
    with atomic_dir(final) as tmp:
        assert tmp.name == f".tmp-shard_00000-{os.getpid()}" and tmp.parent == tmp_path  # one hidden convention
        (tmp / "a.bin").write_bytes(b"x")
        assert not final.exists()  # nothing visible until it is complete
    assert (final / "a.bin").read_bytes() == b"x"
    with pytest.raises(FileExistsError, match="refusing to replace"):
        with atomic_dir(final):
            pass
    other = tmp_path / "shard_00001"
    with pytest.raises(KeyboardInterrupt):
        with atomic_dir(other) as tmp:
            (tmp / "half").write_bytes(b"y")
            raise KeyboardInterrupt
    assert sorted(p.name for p in tmp_path.iterdir()) == ["shard_00000"]  # no temp, no half shard


def test_atomic_file_replaces_only_when_complete(tmp_path):
    path = tmp_path / "f.json"
    path.write_text("old")
    with pytest.raises(RuntimeError):
        with atomic_file(path) as tmp:
            tmp.write_text("new, half")
            raise RuntimeError
    assert path.read_text() == "old" and sorted(p.name for p in tmp_path.iterdir()) == ["f.json"]
    with atomic_file(path) as tmp:
        tmp.write_text("new")
    assert path.read_text() == "new"


def test_atomic_dir_replace_swaps_only_when_complete(tmp_path):
    final = tmp_path / "step_000100"
    final.mkdir()
    (final / "a").write_text("old")
    with pytest.raises(RuntimeError):
        with atomic_dir(final, replace=True) as tmp:
            (tmp / "a").write_text("new, half")
            raise RuntimeError
    assert (final / "a").read_text() == "old" and [p.name for p in tmp_path.iterdir()] == ["step_000100"]
    with atomic_dir(final, replace=True) as tmp:
        (tmp / "a").write_text("new")
    assert (final / "a").read_text() == "new" and [p.name for p in tmp_path.iterdir()] == ["step_000100"]


def _raise(*_args, **_kwargs):
    raise KeyboardInterrupt("killed mid-write")


def test_every_writer_killed_mid_write_leaves_no_temp(tmp_path, monkeypatch):
    """The writers on the one atomic helper (a manifest, a pre-training shard, new or replaced, a
    checkpoint, new or re-saved, the loss log): an exception inside the atomic block leaves the
    folder as it was, with no temp in its listing."""
    from clar_rl.data import _shards as shards
    from clar_rl.storage import checkpoint, manifest
    from clar_rl.training import _log

    def listing(d: Path) -> list[str]:
        return sorted(p.relative_to(d).as_posix() for p in d.rglob("*"))

    def killed(write, target: tuple, folder: Path):
        before = listing(folder)
        with monkeypatch.context() as m:
            m.setattr(*target, _raise)
            with pytest.raises(KeyboardInterrupt):
                write()
        assert listing(folder) == before and not [n for n in listing(folder) if ".tmp" in n]

    d = tmp_path / "m"
    manifest.write_manifest(d, kind="k", format_version=1)
    killed(lambda: manifest.write_manifest(d, kind="k", format_version=2), (os, "replace"), d)  # the temp is complete
    assert manifest.read_manifest(d)["format_version"] == 1

    sets = tmp_path / "set"
    w = shards.ShardedDatasetWriter(sets, config={"x": 1}, seed=0, tasks=[{"name": "reach"}], num_samples=4,
                                    shard_size=2)
    w.open()
    w.write_shard(0, TensorDict({"task_id": torch.zeros(2, dtype=torch.int64)}, [2]))
    killed(lambda: w.write_shard(1, TensorDict({"task_id": torch.ones(2, dtype=torch.int64)}, [2])),
           (store, "write_manifest"), sets)
    killed(lambda: w.write_shard(0, TensorDict({"task_id": torch.ones(2, dtype=torch.int64)}, [2])),
           (store, "write_manifest"), sets)  # a replaced shard stays whole
    again = shards.ShardedDatasetWriter(sets, config={"x": 1}, seed=0, tasks=[{"name": "reach"}], num_samples=4,
                                        shard_size=2)
    again.open()
    assert again.missing() == [1]  # shard 0 verifies: the killed replacement left it whole

    ck = tmp_path / "ck"
    net = torch.nn.Linear(2, 2)
    checkpoint.save_checkpoint(ck, model=net, step=1)
    killed(lambda: checkpoint.save_checkpoint(ck, model=net, step=2), (checkpoint, "write_manifest"), ck)
    killed(lambda: checkpoint.save_checkpoint(ck, model=net, step=1), (checkpoint, "write_manifest"), ck)
    assert (ck / "latest").read_text() == "step_000001\n"

    log = _log.LossHistory(tmp_path / "log" / "losses.csv")
    log.append(0, {"loss": 1.0})
    killed(lambda: log.truncate(0), (_log, "_fmt"), tmp_path / "log")
    assert log.read() == [{"step": 0, "loss": 1.0}]


# ---------------------------------------------------------------------------------------------- verified reads
def _memmap_dir(root: Path) -> tuple[Path, dict]:
    td = TensorDict({"action": torch.arange(24, dtype=torch.float32).reshape(2, 3, 4),
                     "step": torch.arange(6).reshape(2, 3), "success": torch.ones(2, 3, dtype=torch.bool)}, [2, 3])
    td.memmap_(prefix=root)
    return root, {p.name: {"sha256": sha256_file(p), "bytes": p.stat().st_size} for p in sorted(root.iterdir())}


def test_read_memmap_dir_round_trip_and_checksums(tmp_path):
    d, rec = _memmap_dir(tmp_path / "data")
    td, digests = read_memmap_dir(d, records=rec)
    assert td.batch_size == (2, 3) and torch.equal(td["action"], torch.arange(24.0).reshape(2, 3, 4))
    assert td["success"].dtype == torch.bool and td["step"].dtype == torch.int64
    assert digests == {k: v["sha256"] for k, v in rec.items()}
    # one flipped byte: refused, naming the file and the command that redoes it
    p = d / "action.memmap"
    raw = bytearray(p.read_bytes())
    raw[5] ^= 0xFF
    p.write_bytes(bytes(raw))
    with pytest.raises(CorruptArtifact, match=r"action\.memmap: its sha256 differs.*redo me"):
        read_memmap_dir(d, records=rec, redo="redo me")
    td, _ = read_memmap_dir(d)  # without records (a folder just computed), only sizes can be checked
    assert td.batch_size == (2, 3)


def test_truncated_file_is_refused_and_never_grown(tmp_path):
    d, _ = _memmap_dir(tmp_path / "data")
    p = d / "action.memmap"
    with open(p, "r+b") as f:
        f.truncate(40)
    stamp = p.stat().st_mtime_ns
    with pytest.raises(CorruptArtifact, match=r"action\.memmap: truncated: 40 bytes on disk, 96 expected"):
        read_memmap_dir(d)
    assert p.stat().st_size == 40 and p.stat().st_mtime_ns == stamp  # read-only: never grown back
    with pytest.raises(CorruptArtifact, match="the file is missing"):
        read_verified(d / "nope.memmap", size=4)


def test_broken_meta_or_deleted_file_names_the_file(tmp_path):
    d, _ = _memmap_dir(tmp_path / "a")
    (d / "step.memmap").unlink()
    with pytest.raises(CorruptArtifact, match=r"step\.memmap: the file is missing"):
        read_memmap_dir(d)
    d, _ = _memmap_dir(tmp_path / "b")
    (d / "meta.json").write_text('{"action": {"shape": [2, 3')
    with pytest.raises(CorruptArtifact, match=r"meta\.json: not a readable tensordict memmap description"):
        read_memmap_dir(d)


# ---------------------------------------------------------------------------------------------- identity
def test_check_identity_names_every_field_and_the_fix():
    stored = {"cameras": ["corner"], "size": {"h": 128, "w": 128}, "steps": 200}
    with pytest.raises(ArtifactMismatch) as err:
        check_identity(stored, {"cameras": ["corner2"], "size": {"h": 64, "w": 128}, "steps": 200},
                       what="set X was made otherwise", fix="use another folder")
    msg = str(err.value)
    assert msg == ("set X was made otherwise:\n  cameras: stored ['corner'], requested ['corner2']\n"
                   "  size.h: stored 128, requested 64\nuse another folder")
    assert [d.field for d in err.value.differences] == ["cameras", "size.h"]
    # allowed on purpose: returned; never-changeable fields refused even when allowed
    acc = check_identity(stored, {**stored, "steps": 300}, what="w", allow=["steps"])
    assert [(d.field, d.stored, d.requested) for d in acc] == [("steps", 200, 300)]
    with pytest.raises(ArtifactMismatch) as err:
        check_identity(stored, {**stored, "size": {"h": 1, "w": 128}, "steps": 1}, what="w", allow=["size"],
                       never=["size"], fix="allow=[{fields}]")
    assert str(err.value) == ("w:\n  size.h: stored 128, requested 1\n  steps: stored 200, requested 1\nallow=[steps] "
                              "Fields under ['size'] cannot be changed (the stored weights would not fit).")
    # a missing field reads as <absent>
    with pytest.raises(ArtifactMismatch, match="backend: stored '<absent>', requested 'cpu'"):
        check_identity({"a": 1}, {"a": 1, "backend": "cpu"}, what="w")


def test_absent_fields_and_the_one_older_artifact_message():
    """What a stored config lacks (never what it stores as a mapping or null above or below a
    field), and the one message every reader refuses an older artifact with."""
    rand = {"azimuth_deg": [-30.0, 30.0], "per": "episode"}
    assert store.absent_fields({"camera_randomization": rand}, {"camera_randomization": None}) == []
    assert store.absent_fields({"camera_randomization": None}, {"camera_randomization": rand}) == []
    assert store.absent_fields({"a": 1}, {"a": 1, "backend": "cpu", "data": {"source": "disk", "path": "d"}}) == \
        ["backend", "data"]  # the shallowest absent field, not each leaf under it
    assert store.absent_fields({"data": {"path": "d"}}, {"data": {"source": "disk", "path": "d"}}) == ["data.source"]
    assert store.absent_fields({"a": 1}, {"a": 1, "data": {"source": "disk"}}, ignore=["data"]) == []
    err = store.OlderArtifact("runs/x/manifest.json", "its config lacks backend", "python recipes/collect.py ...")
    assert isinstance(err, ValueError) and str(err) == ("runs/x/manifest.json: written by an older clar_rl (its "
                                                        "config lacks backend); not read: re-create it with python "
                                                        "recipes/collect.py ...")


def test_stage_exception_types_are_the_one_type():
    from clar_rl.data.demos import DemoSetMismatch
    from clar_rl.stages.bc import ConfigMismatch
    from clar_rl.storage.checkpoint import CheckpointError
    from clar_rl.training import ConfigMismatchError

    for cls in (DemoSetMismatch, ConfigMismatch, ConfigMismatchError):
        assert issubclass(cls, ArtifactMismatch) and issubclass(cls, ValueError)
    assert issubclass(ConfigMismatch, CheckpointError)  # an `except CheckpointError` catches it too


# ---------------------------------------------------------------------------------------------- locks
def _hold_lock_in_child(folder: Path, ready: Path) -> subprocess.Popen:
    code = textwrap.dedent(f"""
        import sys, time
        sys.path.insert(0, {SRC!r})
        from pathlib import Path
        from clar_rl.storage.store import FolderLock
        with FolderLock({str(folder)!r}):
            Path({str(ready)!r}).write_text("x")
            time.sleep(60)
    """)
    return subprocess.Popen([sys.executable, "-c", code])


def _wait_for(path: Path, proc: subprocess.Popen) -> None:
    for _ in range(600):
        if path.exists() or proc.poll() is not None:
            break
        import time

        time.sleep(0.05)
    assert path.exists(), "the child never took the lock"


def test_folder_lock_refuses_a_second_process_and_dies_with_its_holder(tmp_path):
    folder = tmp_path / "out"
    child = _hold_lock_in_child(folder, tmp_path / "ready")
    try:
        _wait_for(tmp_path / "ready", child)
        with pytest.raises(FolderLocked, match=rf"{folder}.*locked by another process \(pid {child.pid}"):
            with FolderLock(folder):
                pass
    finally:
        child.kill()  # as kill -9: the kernel releases the lock
        child.wait()
    with FolderLock(folder):
        with FolderLock(folder):  # re-entrant within a process
            pass


# ---------------------------------------------------------------------------------------------- owned folders
def test_clear_owned_dir_deletes_only_what_its_writer_wrote(tmp_path):
    kw = dict(files=["results.json", "checkpoints/step_*/manifest.json"], kinds=["clar_rl.checkpoint"], what="run")
    run = tmp_path / "run"
    (run / "checkpoints" / "step_1").mkdir(parents=True)
    (run / "checkpoints" / "step_1" / "manifest.json").write_text('{"kind": "clar_rl.checkpoint"}')
    (run / "results.json").write_text("{}")
    (run / "notes.txt").write_text("mine")
    with pytest.raises(ForeignFolder, match=r"refusing to delete it: .*notes\.txt"):
        clear_owned_dir(run, **kw)
    assert (run / "notes.txt").exists()
    (run / "notes.txt").unlink()
    (run / "checkpoints" / "data").mkdir()
    (run / "checkpoints" / "data" / "manifest.json").write_text('{"kind": "clar_rl.demos"}')
    with pytest.raises(ForeignFolder, match=r"other artifacts, e\.g\. a data set \(checkpoints/data/manifest\.json: clar_rl\.demos\)"):
        clear_owned_dir(run, **kw)
    with pytest.raises(ForeignFolder, match="it is or contains"):
        check_owned_dir(run, **kw, keep=[run / "checkpoints"])
    store.remove_stale_tmp(run)  # nothing to remove
    (run / "checkpoints" / "data" / "manifest.json").unlink()
    (run / "checkpoints" / "data").rmdir()
    assert check_owned_dir(run, **kw)
    with FolderLock(run):
        clear_owned_dir(run, **kw)  # emptied; the folder and the lock it holds stay
        assert [p.name for p in run.iterdir()] == [".lock"]
    assert not check_owned_dir(run, **kw)  # nothing left: anyone's


def test_a_leftover_temp_of_its_writer_is_not_foreign(tmp_path):
    """A writer killed mid-write leaves ``.tmp-<name>-<pid>`` behind (a file or a folder): the
    ownership check ignores it, so no writer's list of files names temps, while any other name the
    writer does not make (the old ``<name>.tmp``) is foreign."""
    from clar_rl.data._shards import PRETRAIN_SET_FILES
    from clar_rl.stages.pretrain import PRETRAIN_RUN_FILES
    from clar_rl.storage.checkpoint import CHECKPOINT_FILES

    for files, name in ((PRETRAIN_RUN_FILES, "losses.csv"), (PRETRAIN_SET_FILES, "shard_00001"),
                        (CHECKPOINT_FILES, "latest")):
        assert not [f for f in files if "tmp" in f]
        kw = dict(files=files, kinds=["k"], what="writer", marker="manifest.json")
        folder = tmp_path / name
        folder.mkdir()
        (folder / f".tmp-{name}-123").write_text("half")
        (folder / ".tmp-x-123" / "data").mkdir(parents=True)
        (folder / ".tmp-x-123" / "data" / "a.memmap").write_bytes(b"half")
        assert check_owned_dir(folder, **kw) is False  # nothing but temps: holds no file, refused by none
        with FolderLock(folder):
            clear_owned_dir(folder, **kw)
            assert set(store.remove_stale_tmp(folder)) == {folder / ".tmp-x-123", folder / f".tmp-{name}-123"}
        (folder / f"{name}.tmp").write_text("half")
        with pytest.raises(ForeignFolder, match=rf"{name}\.tmp"):
            check_owned_dir(folder, **kw)


# -- the one feature cache -------------------------------------------------------------------------
class _Counted:
    """compute() of a FeatureCache entry: (rows, 3) values of a seed, counting its calls."""

    def __init__(self, rows=5, seed=0):
        self.rows, self.seed, self.calls = rows, seed, 0

    def values(self):
        return torch.arange(self.rows * 3, dtype=torch.float32).reshape(self.rows, 3) + self.seed

    def __call__(self, folder):
        self.calls += 1
        TensorDict({"feature": self.values()}, batch_size=[self.rows]).memmap_(folder)
        return {"rows": self.rows}


def test_feature_cache_computes_once_per_identity_and_records_it(tmp_path):
    import json

    from clar_rl.storage.store import FeatureCache

    cache = FeatureCache(tmp_path / "c", kind="test.features", prefix="data-")
    ident = {"encoder": "abc", "data": "sha-1", "task": "reach"}
    compute = _Counted()
    first = cache.get(ident, compute)
    assert compute.calls == 1 and torch.equal(first["feature"], compute.values())
    again = cache.get(ident, compute)
    assert compute.calls == 1 and torch.equal(again["feature"], compute.values())  # read, not recomputed
    mapped = cache.load(ident, mmap=True)
    assert torch.equal(mapped["feature"].clone(), compute.values())
    entry = cache.entry(ident)
    assert entry.parent == tmp_path / "c" and entry.name == f"data-{cache.key(ident)}"
    m = json.loads((entry / "manifest.json").read_text())
    assert m["kind"] == "test.features" and m["identity"] == ident and m["counts"] == {"rows": 5}
    assert set(m["checksums"]) == set(m["bytes"]) == {"data/meta.json", "data/feature.memmap"}
    assert m["bytes"]["data/feature.memmap"] == 5 * 3 * 4
    # anything the values depend on makes another entry
    other = _Counted(seed=7)
    for changed in ({**ident, "data": "sha-2"}, {**ident, "encoder": "abd"}, {"encoder": "abc", "data": "sha-1"}):
        assert cache.entry(changed) != entry and cache.load(changed) is None
    assert torch.equal(cache.get({**ident, "data": "sha-2"}, other)["feature"], other.values()) and other.calls == 1
    assert FeatureCache(tmp_path / "c", kind="test.features", prefix="data-", format_version=2).entry(ident) != entry
    assert not [p for p in (tmp_path / "c").iterdir() if p.name.startswith(".tmp-")]


@pytest.mark.parametrize("damage, match", [
    ("truncate", r"feature\.memmap: truncated: 30 bytes on disk, 60 expected"),
    ("flip", r"feature\.memmap: its sha256 differs"),
    ("manifest", r"manifest\.json|Expecting"),
    ("other_kind", r"holds 'other' key"),
    ("check", r"wrong rows"),
])
def test_feature_cache_recomputes_a_damaged_entry_with_a_warning(tmp_path, damage, match):
    import json

    from clar_rl.storage.store import FeatureCache

    cache = FeatureCache(tmp_path, kind="test.features")
    ident = {"data": "x"}
    compute = _Counted()
    cache.get(ident, compute)
    f = cache.entry(ident) / "data" / "feature.memmap"
    check = None
    if damage == "truncate":
        f.write_bytes(f.read_bytes()[:30])
    elif damage == "flip":
        b = bytearray(f.read_bytes())
        b[5] ^= 0xFF
        f.write_bytes(bytes(b))
    elif damage == "manifest":
        (cache.entry(ident) / "manifest.json").write_text("{broken")
    elif damage == "other_kind":
        m = cache.entry(ident) / "manifest.json"
        m.write_text(json.dumps({**json.loads(m.read_text()), "kind": "other"}))
    else:  # e.g. a caller expecting other rows: refused once, the recomputed entry passes
        calls = []

        def check(td):
            calls.append(1)
            if len(calls) == 1:
                raise ValueError("wrong rows")
    with pytest.warns(RuntimeWarning, match=f"feature cache .* is unusable .*{match}.*recomputing"):
        out = cache.get(ident, compute, check=check) if damage == "check" else cache.get(ident, compute)
    assert compute.calls == 2 and torch.equal(out["feature"], compute.values())
    if damage != "check":
        assert torch.equal(cache.load(ident)["feature"], compute.values())  # rewritten whole: verifies again


def test_feature_cache_failed_compute_leaves_nothing_and_a_read_only_root_computes_every_time(tmp_path, monkeypatch):
    from clar_rl.storage.store import FeatureCache

    cache = FeatureCache(tmp_path / "c", kind="test.features")

    def broken(folder):
        TensorDict({"feature": torch.zeros(2, 3)}, batch_size=[2]).memmap_(folder)
        raise KeyboardInterrupt  # killed half-way

    with pytest.raises(KeyboardInterrupt):
        cache.get({"data": "x"}, broken)
    assert list((tmp_path / "c").iterdir()) == []  # no entry, no temp
    monkeypatch.setattr(store.os, "access", lambda path, mode: False)  # as a read-only demo set
    compute = _Counted()
    for _ in range(2):
        assert torch.equal(cache.get({"data": "x"}, compute)["feature"], compute.values())
    assert compute.calls == 2 and list((tmp_path / "c").iterdir()) == []
