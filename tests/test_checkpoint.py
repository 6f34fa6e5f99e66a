"""clar_rl.storage.checkpoint: shard limits, exact round trips, corruption, interrupted writes, pruning,
encoder-only loading. Small CPU models only (a few hundred kB)."""

from __future__ import annotations

import json
import random
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

import clar_rl.storage.checkpoint as ckpt_mod
from clar_rl.storage.checkpoint import (
    CheckpointError,
    latest_checkpoint,
    list_checkpoints,
    load_checkpoint,
    load_encoder_weights,
    save_checkpoint,
)
from clar_rl.storage.manifest import read_manifest


class Encoder(nn.Module):
    def __init__(self, width: int = 64):
        super().__init__()
        self.inp = nn.Linear(8, width)
        self.blocks = nn.Sequential(*[nn.Linear(width, width) for _ in range(16)])
        self.norm = nn.LayerNorm(width)

    def forward(self, x):
        return self.norm(self.blocks(self.inp(x)))


class Net(nn.Module):
    """~300 kB of float32: 16 blocks of 64x64 under ``encoder.`` plus a head and a scalar."""

    def __init__(self):
        super().__init__()
        self.encoder = Encoder()
        self.head = nn.Linear(64, 4)
        self.logit_scale = nn.Parameter(torch.tensor(2.6593))
        self.register_buffer("running", torch.arange(5.0))

    def forward(self, x):
        return self.head(self.encoder(x)) * self.logit_scale.exp()


def _state_bytes(model: nn.Module) -> int:
    return sum(t.numel() * t.element_size() for t in model.state_dict().values())


def _trained(steps: int = 2, seed: int = 0):
    torch.manual_seed(seed)
    model = Net()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3, weight_decay=0.05)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 1.0 / (1 + s))
    for _ in range(steps):
        loss = model(torch.randn(16, 8)).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    return model, opt, sched


def _assert_nested_equal(a, b, path="root"):
    if isinstance(a, torch.Tensor):
        assert isinstance(b, torch.Tensor) and a.dtype == b.dtype and torch.equal(a, b), path
    elif isinstance(a, dict):
        assert set(a) == set(b), (path, set(a) ^ set(b))
        for k in a:
            _assert_nested_equal(a[k], b[k], f"{path}/{k}")
    elif isinstance(a, (list, tuple)):
        assert type(a) is type(b) and len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            _assert_nested_equal(x, y, f"{path}/{i}")
    else:
        assert a == b, (path, a, b)


def test_shards_never_exceed_limit(tmp_path):
    model, opt, sched = _trained()
    assert 250_000 < _state_bytes(model) < 350_000
    limit = 50_000
    path = save_checkpoint(tmp_path, model=model, optimizer=opt, scheduler=sched, step=2, max_shard_bytes=limit)
    shards = sorted(path.glob("*.safetensors"))
    assert len([s for s in shards if s.name.startswith("model-")]) >= 6
    assert any(s.name.startswith("optimizer-") for s in shards)
    for s in shards:
        assert s.stat().st_size <= limit, s.name
    index = json.loads((path / "index.json").read_text())
    assert index["oversize"] == []
    assert set(index["groups"]["model"]["weight_map"]) == set(model.state_dict())
    manifest = read_manifest(path)
    assert {s.name for s in shards} <= set(manifest["checksums"])
    assert manifest["counts"]["step"] == 2


def test_oversize_tensor_gets_its_own_shard(tmp_path):
    model = Net()
    model.big = nn.Parameter(torch.randn(20_000))  # 80 kB > 50 kB
    ckpt_mod._WARNED_OVERSIZE.clear()
    with pytest.warns(UserWarning, match="big"):
        path = save_checkpoint(tmp_path, model=model, step=0, max_shard_bytes=50_000)
    index = json.loads((path / "index.json").read_text())
    (note,) = index["oversize"]
    assert note["tensor"] == "big"
    big_file = note["file"]
    assert [k for k, f in index["groups"]["model"]["weight_map"].items() if f == big_file] == ["big"]
    for s in path.glob("*.safetensors"):
        assert s.name == big_file or s.stat().st_size <= 50_000
    fresh = Net()
    fresh.big = nn.Parameter(torch.zeros(20_000))
    load_checkpoint(path, fresh)
    assert torch.equal(fresh.big, model.big)


def test_round_trip_restores_everything(tmp_path):
    model, opt, sched = _trained(steps=3)
    extra = {"note": "hello", "pair": (1, 2.5), "t": torch.arange(3), "ints": {3: "x"}}
    torch.manual_seed(123)
    np.random.seed(7)
    random.seed(11)
    save_checkpoint(tmp_path, model=model, optimizer=opt, scheduler=sched, step=3, extra=extra,
                    config={"seed": 5, "lr": 1e-3}, max_shard_bytes=50_000)
    expected_rng = (torch.rand(4), np.random.rand(3), random.random())

    fresh, fresh_opt, fresh_sched = _trained(steps=1, seed=99)  # different weights and optimizer state
    torch.manual_seed(0), np.random.seed(0), random.seed(0)  # and different RNG states
    info = load_checkpoint(tmp_path, fresh, fresh_opt, fresh_sched)

    assert torch.equal(torch.rand(4), expected_rng[0])
    assert np.array_equal(np.random.rand(3), expected_rng[1])
    assert random.random() == expected_rng[2]
    assert info.step == 3 and info.config == {"seed": 5, "lr": 1e-3}
    assert info.manifest["seed"] == 5
    _assert_nested_equal(info.extra, extra)
    _assert_nested_equal(fresh.state_dict(), model.state_dict())
    _assert_nested_equal(fresh_opt.state_dict(), opt.state_dict())
    _assert_nested_equal(fresh_sched.state_dict(), sched.state_dict())


def test_corrupted_or_missing_shard_is_named(tmp_path):
    model, opt, _ = _trained()
    path = save_checkpoint(tmp_path, model=model, optimizer=opt, step=2, max_shard_bytes=50_000)
    shard = sorted(path.glob("model-*.safetensors"))[1]
    data = bytearray(shard.read_bytes())
    data[-3] ^= 0xFF
    shard.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match=shard.name):
        load_checkpoint(tmp_path, Net(), None)
    shard.unlink()
    with pytest.raises(CheckpointError, match=rf"{shard.name}: missing"):
        load_checkpoint(path, Net())


def test_interrupted_save_keeps_previous_checkpoint(tmp_path, monkeypatch):
    model, opt, sched = _trained()
    first = save_checkpoint(tmp_path, model=model, optimizer=opt, scheduler=sched, step=100, max_shard_bytes=50_000)
    reference = {k: v.clone() for k, v in model.state_dict().items()}

    real_write = ckpt_mod._write_shard
    calls = {"n": 0}

    def failing_write(path, tensors):
        calls["n"] += 1
        if calls["n"] == 3:  # a few shards of the new checkpoint are already on disk
            raise KeyboardInterrupt("simulated interruption")
        real_write(path, tensors)

    with torch.no_grad():
        for p in model.parameters():
            p.add_(1.0)
    monkeypatch.setattr(ckpt_mod, "_write_shard", failing_write)
    with pytest.raises(KeyboardInterrupt):
        save_checkpoint(tmp_path, model=model, optimizer=opt, scheduler=sched, step=200, max_shard_bytes=50_000)
    monkeypatch.setattr(ckpt_mod, "_write_shard", real_write)

    assert latest_checkpoint(tmp_path) == first
    assert not (tmp_path / "step_000200").exists()
    assert not list(tmp_path.glob(".tmp-*"))
    fresh = Net()
    load_checkpoint(tmp_path, fresh, torch.optim.AdamW(fresh.parameters()))
    _assert_nested_equal(fresh.state_dict(), reference)

    # A hard kill leaves the tmp dir behind: it must not be mistaken for a checkpoint, and the
    # next save clears it.
    stale = tmp_path / ".tmp-step_000300-999"
    stale.mkdir()
    (stale / "model-00001-of-00001.safetensors").write_bytes(b"partial")
    assert latest_checkpoint(tmp_path) == first
    save_checkpoint(tmp_path, model=model, step=300)
    assert not stale.exists()
    assert latest_checkpoint(tmp_path).name == "step_000300"


def test_keep_last_and_latest_pointer(tmp_path):
    model = Net()
    for step in (10, 20, 30, 40):
        save_checkpoint(tmp_path, model=model, step=step, keep_last=2)
    assert [p.name for p in list_checkpoints(tmp_path)] == ["step_000030", "step_000040"]
    assert (tmp_path / "latest").read_text().strip() == "step_000040"
    # run-dir layout: <run_dir>/checkpoints/...
    run_dir = tmp_path / "run"
    save_checkpoint(run_dir / "checkpoints", model=model, step=5)
    assert latest_checkpoint(run_dir).name == "step_000005"
    assert load_checkpoint(run_dir, Net()).step == 5
    # a pointer to a vanished directory falls back to the newest complete one
    (tmp_path / "latest").write_text("step_000099\n")
    with pytest.warns(UserWarning, match="step_000099"):
        assert latest_checkpoint(tmp_path).name == "step_000040"
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(CheckpointError, match="no checkpoint"):
        load_checkpoint(empty, Net())


def test_resave_same_step_replaces_it(tmp_path):
    model = Net()
    save_checkpoint(tmp_path, model=model, step=7)
    with torch.no_grad():
        model.head.bias.fill_(3.0)
    save_checkpoint(tmp_path, model=model, step=7)
    fresh = Net()
    load_checkpoint(tmp_path, fresh)
    assert torch.all(fresh.head.bias == 3.0)
    assert [p.name for p in list_checkpoints(tmp_path)] == ["step_000007"]


def test_load_encoder_weights_only_reads_encoder(tmp_path):
    model, opt, _ = _trained()
    save_checkpoint(tmp_path / "run" / "checkpoints", model=model, optimizer=opt, step=2, max_shard_bytes=50_000)
    enc = Encoder()
    loaded = load_encoder_weights(tmp_path / "run", enc)
    assert loaded == sorted(enc.state_dict())
    _assert_nested_equal(enc.state_dict(), model.encoder.state_dict())
    with pytest.raises(CheckpointError, match="top-level prefixes"):
        load_encoder_weights(tmp_path / "run", enc, prefix="backbone.")
    # damaged optimizer shards do not block loading the encoder (never read); a damaged encoder
    # shard does
    path = latest_checkpoint(tmp_path / "run")
    for shard in path.glob("optimizer-*.safetensors"):
        shard.write_bytes(b"garbage")
    load_encoder_weights(path, Encoder())
    enc_file = json.loads((path / "index.json").read_text())["groups"]["model"]["weight_map"]["encoder.blocks.3.weight"]
    (path / enc_file).write_bytes(b"garbage")
    with pytest.raises(CheckpointError, match=enc_file):
        load_encoder_weights(path, Encoder())


def test_tied_weights_and_excluded_prefixes(tmp_path):
    class Tied(nn.Module):
        def __init__(self):
            super().__init__()
            self.a = nn.Linear(4, 4)
            self.b = nn.Linear(4, 4)
            self.b.weight = self.a.weight
            self.teacher = nn.Linear(4, 4)

    m = Tied()
    path = save_checkpoint(tmp_path, model=m, step=1, exclude_prefixes=("teacher.",))
    index = json.loads((path / "index.json").read_text())["groups"]["model"]
    assert index["aliases"] == {"b.weight": "a.weight"}
    assert not any(k.startswith("teacher.") for k in index["weight_map"])
    fresh = Tied()
    load_checkpoint(path, fresh)  # strict, yet the excluded teacher is not reported missing
    assert torch.equal(fresh.b.weight, m.a.weight) and fresh.b.weight is fresh.a.weight
    with pytest.raises(CheckpointError, match="does not match"):
        load_checkpoint(path, Net())


def test_manifest_checksums_cover_every_file(tmp_path):
    model, opt, sched = _trained()
    path = save_checkpoint(tmp_path, model=model, optimizer=opt, scheduler=sched, step=2)
    files = {p.name for p in Path(path).iterdir()} - {"manifest.json"}
    assert set(read_manifest(path)["checksums"]) == files
