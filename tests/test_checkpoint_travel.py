"""clar_rl.storage.checkpoint_travel: the travel form of a checkpoint (trained weights in bf16, no optimizer
state) and the trainer's resume from it (fresh AdamW, step / schedule / sampler / RNG continue, LR
re-warmed over ``rewarmup_steps``), on a tiny stand-in model; the pre-training driver end to end
on the tiny disk data set of tests/test_train.py."""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F
from safetensors.torch import load_file
from tensordict import TensorDict
from torch import nn

from clar_rl.storage.checkpoint import CheckpointError, latest_checkpoint, load_checkpoint, load_encoder_weights
from clar_rl.storage.checkpoint_travel import export_travel_checkpoint, main, travel_record
from clar_rl.training import (Callbacks, Checkpointing, LossHistory, Runtime, Trainer, TrainSteps, build_optimizer,
                              cosine_warmup_factor, cosine_with_warmup)

TOTAL, CUT, WARMUP, LR, MIN_LR = 20, 10, 3, 1e-2, 0.1


class Net(nn.Module):
    """``model(batch)`` -> TensorDict with ``loss`` (the trainer's contract). BatchNorm gives float
    and integer buffers, ``table`` an untrained float buffer (like a stored text-feature table),
    dropout makes the run depend on the restored RNG."""

    def __init__(self, width: int = 48):
        super().__init__()
        self.encoder = nn.Sequential(nn.Linear(6, width), nn.BatchNorm1d(width), nn.GELU(), nn.Dropout(0.2),
                                     nn.Linear(width, width))
        self.head = nn.Linear(width, 1)
        self.register_buffer("table", torch.randn(4, 8))

    def forward(self, batch):
        h = self.encoder(batch["x"]) + self.table.mean()
        loss = F.mse_loss(self.head(h), batch["y"])
        return TensorDict(loss=loss, batch_size=[])


def _data(n: int = 64) -> TensorDict:
    g = torch.Generator().manual_seed(1)
    return TensorDict(x=torch.randn(n, 6, generator=g), y=torch.randn(n, 1, generator=g), batch_size=[n])


def _trainer(run_dir, *, model_seed=0, batches=None, crash_at=None, stop_at_step=None, checkpoint_every=CUT,
             rewarmup_steps=100) -> Trainer:
    torch.manual_seed(model_seed)
    model = Net()
    opt = build_optimizer(model, lr=LR, weight_decay=0.05)
    sched = cosine_with_warmup(opt, warmup_steps=WARMUP, total_steps=TOTAL, min_lr_ratio=MIN_LR)

    def hook(trainer, step, batch, out):
        if batches is not None:
            batches[step] = batch["x"].clone()
        if step == crash_at:
            raise RuntimeError("simulated crash")

    steps = TrainSteps(TOTAL, 8, stop_at_step=stop_at_step, seed=3, grad_clip=1.0, rewarmup_steps=rewarmup_steps)
    return Trainer(model, opt, sched, _data(), run_dir, steps,
                   Checkpointing(every=checkpoint_every, max_shard_bytes=20_000, plot=False),
                   Runtime(device="cpu", log_every=1, progress=False), Callbacks(hooks=[hook]))


def _schedule_lr(step: int) -> float:
    """The cosine schedule's LR of 0-based optimizer step ``step`` (closed form)."""
    return LR * cosine_warmup_factor(step, WARMUP, TOTAL, MIN_LR)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """An uninterrupted run (its batches, rows, final state) and a run cut at step CUT with the
    travel form of its step-CUT checkpoint (cap 6000 bytes a shard: the RNG state alone is 5 kB)."""
    root = tmp_path_factory.mktemp("travel")
    ref_batches: dict[int, torch.Tensor] = {}
    ref = _trainer(root / "ref", batches=ref_batches)
    ref.fit()
    cut = _trainer(root / "cut", stop_at_step=CUT)
    cut.fit()
    full = latest_checkpoint(root / "cut")
    state = {k: v.clone() for k, v in cut.model.state_dict().items()}
    travel = export_travel_checkpoint(root / "cut", root / "travel", max_shard_bytes=6000)
    return {"root": root, "ref_rows": LossHistory(root / "ref" / "losses.csv").read(), "ref_batches": ref_batches,
            "ref_state": {k: v.clone() for k, v in ref.model.state_dict().items()},
            "full": full, "cut_state": state, "cut_sampler": cut.sampler.state_dict(), "travel": travel}


def _seed_run_dir(run_dir: Path, travel: Path) -> None:
    """What a GPU script does: copy the carried travel checkpoint into a new run dir."""
    shutil.copytree(travel.parent, run_dir / "checkpoints")


# ------------------------------------------------------------------------------------------------
# export


def test_export_casts_trained_weights_keeps_the_rest_and_caps_shards(runs):
    travel, src = runs["travel"], runs["cut_state"]
    assert travel.name == f"step_{CUT:06d}" and latest_checkpoint(travel.parent) == travel
    shards = sorted(travel.glob("*.safetensors"))
    assert all(p.stat().st_size <= 6000 for p in shards), [(p.name, p.stat().st_size) for p in shards]
    assert len([p for p in shards if p.name.startswith("model-")]) > 1
    assert not list(travel.glob("optimizer-*"))  # no optimizer shards, none indexed, none in state.json
    index = json.loads((travel / "index.json").read_text())
    assert "optimizer" not in index["groups"] and index["max_shard_bytes"] == 6000
    assert json.loads((travel / "state.json").read_text())["optimizer"] is None
    saved = {}
    for p in shards:
        if p.name.startswith("model-"):
            saved.update(load_file(str(p)))
    assert saved.keys() == src.keys()
    params = {n for n, _ in Net().named_parameters()}
    for name, t in src.items():
        if name in params:  # trained: bf16, equal to the source cast to bf16
            assert saved[name].dtype == torch.bfloat16 and torch.equal(saved[name], t.to(torch.bfloat16)), name
        else:  # buffers (BN statistics, the table, the int64 counter): byte for byte the source's
            assert saved[name].dtype == t.dtype and torch.equal(saved[name], t), name
    assert src["encoder.1.num_batches_tracked"].dtype == torch.int64
    manifest = json.loads((travel / "manifest.json").read_text())
    source = json.loads((runs["full"] / "manifest.json").read_text())
    assert manifest["travel"] == {**manifest["travel"], "dtype": "bfloat16", "source_step": CUT, "optimizer": "dropped",
                                  "cast": len(params)}
    assert manifest["travel"]["kept"] == ["encoder.1.running_mean", "encoder.1.running_var", "table"]
    assert manifest["config"] == source["config"] and manifest["seed"] == source["seed"] == 3
    assert travel_record(travel.parent)["source_step"] == CUT and travel_record(runs["full"]) is None
    assert manifest["counts"]["bytes"] < source["counts"]["bytes"] / 2
    # an agent-side reader works on it unchanged, with the weights cast back to the module's dtype
    enc = nn.Sequential(nn.Linear(6, 48), nn.BatchNorm1d(48), nn.GELU(), nn.Dropout(0.2), nn.Linear(48, 48))
    load_encoder_weights(travel, enc)
    assert enc[0].weight.dtype == torch.float32
    assert torch.equal(enc[0].weight, src["encoder.0.weight"].to(torch.bfloat16).float())


def test_a_flipped_byte_in_a_travel_checkpoint_is_caught(runs, tmp_path):
    copy = tmp_path / "ckpts"
    shutil.copytree(runs["travel"].parent, copy)
    shard = sorted((copy / runs["travel"].name).glob("model-*.safetensors"))[-1]
    data = bytearray(shard.read_bytes())
    data[-3] ^= 0x01
    shard.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match=rf"{shard.name}: sha256 mismatch"):
        load_checkpoint(copy, Net())
    with pytest.raises(CheckpointError, match="sha256 mismatch"):
        export_travel_checkpoint(copy, tmp_path / "again")


def test_exporting_what_is_not_a_checkpoint_names_the_path(runs, tmp_path, capsys):
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(CheckpointError, match=rf"no checkpoint found in {empty}"):
        export_travel_checkpoint(empty, tmp_path / "out")
    with pytest.raises(CheckpointError, match=rf"{tmp_path / 'nope'} does not exist"):
        export_travel_checkpoint(tmp_path / "nope", tmp_path / "out")
    with pytest.raises(CheckpointError, match="would replace its source"):
        export_travel_checkpoint(runs["full"], runs["full"].parent)
    with pytest.raises(ValueError, match="dtype must be one of bfloat16, float16, float32"):
        export_travel_checkpoint(runs["full"], tmp_path / "out", dtype=torch.int8)
    assert main([str(empty), str(tmp_path / "out")]) == 2  # the CLI: one line, no traceback
    err = capsys.readouterr().err
    assert err.startswith("error: no checkpoint found in") and "Traceback" not in err
    assert not (tmp_path / "out").exists()


def test_cli_writes_the_travel_checkpoint_and_lists_its_files(runs, tmp_path, capsys):
    assert main([str(runs["root"] / "cut"), str(tmp_path / "out"), "--dtype", "float16", "--max-shard-mb", "0.006"]) == 0
    out = capsys.readouterr().out
    step = tmp_path / "out" / f"step_{CUT:06d}"
    files = sorted(step.iterdir()) + [tmp_path / "out" / "latest"]
    for p in files:
        assert f"{p.stat().st_size:>12,d}  {p}" in out
    assert f"{len(files)} files" in out and "weights in float16" in out
    assert load_file(str(sorted(step.glob("model-*"))[0]))["encoder.0.bias"].dtype == torch.float16
    assert all(p.stat().st_size <= 6000 for p in step.glob("*.safetensors"))


# ------------------------------------------------------------------------------------------------
# resume


def test_travel_resume_continues_the_run_with_fresh_adam_and_a_ramped_lr(runs, tmp_path, caplog):
    run_dir = tmp_path / "run"
    _seed_run_dir(run_dir, runs["travel"])
    batches: dict[int, torch.Tensor] = {}
    t = _trainer(run_dir, model_seed=7, batches=batches, rewarmup_steps=4)  # other init: the weights must come from the file
    with caplog.at_level(logging.WARNING, logger="clar_rl.training._trainer"):
        assert t.restore() == CUT
    assert "optimizer state was dropped" in caplog.text and "re-warmed linearly over 4 steps" in caplog.text
    assert len(t.optimizer.state) == 0
    assert t.scheduler.last_epoch == CUT and t.sampler.state_dict() == runs["cut_sampler"]
    assert [g["lr"] for g in t.optimizer.param_groups] == pytest.approx([_schedule_lr(CUT)] * 2, rel=1e-12)
    restored = torch.get_rng_state()  # before Net() below draws from it
    rng = load_checkpoint(runs["full"], Net(), restore_rng=False).rng_state["per_rank"][0]["torch"]
    assert torch.equal(restored, rng)
    for name, v in t.model.state_dict().items():
        want = runs["cut_state"][name]
        want = want.to(torch.bfloat16).to(want.dtype) if name in dict(t.model.named_parameters()) else want
        assert v.dtype == runs["cut_state"][name].dtype and torch.equal(v, want), name

    res = t.fit(resume=True)
    assert res.resumed_from == CUT and res.step == TOTAL
    assert sorted(batches) == list(range(CUT + 1, TOTAL + 1))
    for step, x in batches.items():  # the sampler continued: the uninterrupted run's batches
        assert torch.equal(x, runs["ref_batches"][step]), step
    assert len(t.optimizer.state) == sum(1 for _ in t.model.parameters())
    assert all(s["exp_avg"].abs().sum() > 0 for s in t.optimizer.state.values())
    rows = LossHistory(run_dir / "losses.csv").read()
    assert [r["step"] for r in rows] == list(range(CUT + 1, TOTAL + 1))
    for k, row in enumerate(rows):  # LR of the k-th step after the resume: schedule * (k+1)/4, then the schedule
        ramp = (k + 1) / 4 if k < 4 else 1.0
        assert row["lr"] == pytest.approx(_schedule_lr(CUT + k) * ramp, rel=1e-12), row
        assert row["lr"] == pytest.approx(runs["ref_rows"][CUT + k]["lr"] * ramp, rel=1e-12), row
    ckpt = load_checkpoint(run_dir, Net(), restore_rng=False)
    assert ckpt.step == TOTAL and ckpt.extra["rewarmup"] == {"start": CUT, "steps": 4}
    assert list(ckpt.path.glob("optimizer-*.safetensors")) and travel_record(ckpt.path) is None  # a full one again


def test_a_full_resume_inside_the_ramp_continues_it_exactly(runs, tmp_path):
    """Travel resume with a 6-step ramp, crash after the step-12 checkpoint, full resume (whose
    own rewarmup_steps differ): the same rows and weights as the travel resume left alone."""
    whole, broken = tmp_path / "whole", tmp_path / "broken"
    for d in (whole, broken):
        _seed_run_dir(d, runs["travel"])
    a = _trainer(whole, rewarmup_steps=6)
    a.fit(resume=True)
    with pytest.raises(RuntimeError, match="simulated crash"):
        _trainer(broken, rewarmup_steps=6, checkpoint_every=2, crash_at=CUT + 3).fit(resume=True)
    inside = latest_checkpoint(broken)
    assert inside.name == f"step_{CUT + 2:06d}" and travel_record(inside) is None
    b = _trainer(broken, rewarmup_steps=50, checkpoint_every=2)
    res = b.fit(resume=True)
    assert res.resumed_from == CUT + 2 and b.rewarmup == (CUT, 6)
    assert LossHistory(broken / "losses.csv").read() == LossHistory(whole / "losses.csv").read()
    for k, v in a.model.state_dict().items():
        assert torch.equal(v, b.model.state_dict()[k]), k


def test_plain_checkpoints_carry_no_ramp_and_zero_disables_it(runs, tmp_path):
    assert set(load_checkpoint(runs["full"], Net(), restore_rng=False).extra) == {"elapsed_s", "total_steps"}
    run_dir = tmp_path / "run"
    _seed_run_dir(run_dir, runs["travel"])
    t = _trainer(run_dir, rewarmup_steps=0)
    t.fit(resume=True)
    rows = LossHistory(run_dir / "losses.csv").read()
    assert [r["lr"] for r in rows] == pytest.approx([_schedule_lr(s) for s in range(CUT, TOTAL)], rel=1e-12)
    assert t.rewarmup is None
    with pytest.raises(ValueError, match="rewarmup_steps must be an integer >= 0"):
        _trainer(tmp_path / "bad", rewarmup_steps=-1)


# ------------------------------------------------------------------------------------------------
# the pre-training driver


def test_pretraining_resumes_from_a_carried_travel_checkpoint(tmp_path, capsys):
    """model=tiny on the tiny disk data set: stop at step 2, export with the CLI, seed a new run
    dir with it (as a GPU script does), resume=true (optim.rewarmup_steps may differ) and finish."""
    pytest.importorskip("clar_rl.models")
    from clar_rl.stages.pretrain import _run as pretrain_run
    from clar_rl.stages.pretrain import PretrainRunConfig
    from test_train import _compose, _write_dataset

    ds = _write_dataset(tmp_path / "data")

    def overrides(run_dir, *extra):
        return ["model=tiny", "teacher.text=none", f"data.path={ds}", "data.num_points=128", f"run_dir={run_dir}",
                "optim.total_steps=4", "optim.warmup_steps=1", "optim.batch_size=4", "checkpoint.every_n_steps=2",
                "device=cpu", "progress=false", "log_every_n_steps=1", *extra]

    first = pretrain_run.run(_compose(overrides(tmp_path / "gpu1", "optim.stop_at_step=2")))
    assert first.step == 2
    assert main([str(tmp_path / "gpu1"), str(tmp_path / "carried")]) == 0
    assert "optimizer state dropped" in capsys.readouterr().out
    run_dir = tmp_path / "gpu2"
    shutil.copytree(tmp_path / "carried", run_dir / "checkpoints")
    res = pretrain_run.run(_compose(overrides(run_dir, "resume=true", "optim.rewarmup_steps=3")))
    assert res.resumed_from == 2 and res.step == 4 and not res.interrupted
    rows = LossHistory(run_dir / "losses.csv").read()
    assert [r["step"] for r in rows] == [3, 4] and all(r["loss"] == r["loss"] for r in rows)
    lr = lambda s: 1e-3 * cosine_warmup_factor(s, 1, 4, 0.01)  # noqa: E731 - the recipe's schedule
    assert [r["lr"] for r in rows] == pytest.approx([lr(2) / 3, lr(3) * 2 / 3], rel=1e-12)
    log_text = (run_dir / "pretrain.log").read_text()
    assert "optimizer state was dropped" in log_text and "re-warmed linearly over 3 steps" in log_text
    manifest = json.loads((latest_checkpoint(run_dir) / "manifest.json").read_text())
    assert "travel" not in manifest and manifest["encoder"]["state_prefix"] == "encoder."
    assert (run_dir / ".hydra" / "config.yaml").is_file()
    with pytest.raises(ValueError, match="optim.rewarmup_steps must be an integer >= 0"):
        PretrainRunConfig(optim={"rewarmup_steps": -2})
