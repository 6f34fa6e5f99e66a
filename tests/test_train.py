"""clar_rl.training: schedule, weight-decay groups, sampler, autocast, loss history, exact resume
(after a crash and after SIGINT), DDP (2 gloo processes via torchrun) and the pre-training run's
config / wiring (clar_rl.stages.pretrain._run; recipes/pretrain.py end to end). Uses a small stand-in for
``CLARPretrainer`` (same forward contract)."""

from __future__ import annotations

import json
import math
import os
import runpy
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F
from tensordict import TensorDict
from torch import nn

from clar_rl.stages.pretrain import _run as pretrain_run
from clar_rl.stages.pretrain import PretrainRunConfig
from clar_rl.storage.checkpoint import latest_checkpoint
from clar_rl.training import (
    Callbacks,
    Checkpointing,
    LossHistory,
    ResumableSampler,
    Runtime,
    Trainer,
    TrainSteps,
    autocast_context,
    build_optimizer,
    cosine_warmup_factor,
    cosine_with_warmup,
    split_weight_decay_params,
)

REPO = Path(__file__).resolve().parents[1]
RECIPES = REPO / "recipes"




class StandIn(nn.Module):
    """forward(TensorDict) -> TensorDict of scalars with ``loss``, like ``CLARPretrainer``.
    Dropout and a batch-contrastive term make resume exactness depend on the RNG and the sampler."""

    def __init__(self, d_in: int = 6, width: int = 32, dropout: float = 0.2):
        super().__init__()
        self.encoder = nn.Sequential(nn.Linear(d_in, width), nn.LayerNorm(width), nn.GELU(), nn.Dropout(dropout), nn.Linear(width, width))
        self.pos_embed = nn.Sequential(nn.Linear(3, 16), nn.GELU(), nn.Linear(16, width))
        self.cls_token = nn.Parameter(torch.zeros(1, 1, width))
        self.head = nn.Linear(width, 1)
        self.logit_scale = nn.Parameter(torch.tensor(math.log(1 / 0.07)))

    def forward(self, batch):
        x = batch["x"]
        h = self.encoder(x) + self.pos_embed(x[:, :3]) + self.cls_token[0]
        loss_mse = F.mse_loss(self.head(h), batch["y"])
        z = F.normalize(h, dim=-1)
        logits = self.logit_scale.exp().clamp(max=100) * (z @ z.T) / 10
        loss_nce = F.cross_entropy(logits, torch.arange(len(x)))
        loss = loss_mse + 0.1 * loss_nce
        return TensorDict(loss=loss, loss_mse=loss_mse, loss_nce=loss_nce,
                          logit_scale=self.logit_scale.exp().detach(), num_rows=torch.tensor(len(x)), batch_size=[])


def _data(n: int = 64) -> TensorDict:
    g = torch.Generator().manual_seed(1)
    return TensorDict(x=torch.randn(n, 6, generator=g), y=torch.randn(n, 1, generator=g), batch_size=[n])


TOTAL = 20


def _trainer(run_dir, *, model_seed=0, hooks=(), total=TOTAL, stop_at_step=None, checkpoint_every=10,
             compile=False) -> Trainer:
    torch.manual_seed(model_seed)
    model = StandIn()
    opt = build_optimizer(model, lr=1e-2, weight_decay=0.05)
    sched = cosine_with_warmup(opt, warmup_steps=3, total_steps=total, min_lr_ratio=0.1)
    return Trainer(model, opt, sched, _data(), run_dir,
                   TrainSteps(total, 8, stop_at_step=stop_at_step, seed=3, grad_clip=1.0),
                   Checkpointing(every=checkpoint_every, max_shard_bytes=20_000, plot=False),
                   Runtime(device="cpu", compile=compile, log_every=1, progress=False), Callbacks(hooks=hooks))


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """An uninterrupted 20-step run: its per-step CSV rows and final weights."""
    run_dir = tmp_path_factory.mktemp("reference")
    t = _trainer(run_dir)
    res = t.fit()
    assert res.step == TOTAL and not res.interrupted
    return LossHistory(run_dir / "losses.csv").read(), {k: v.clone() for k, v in t.model.state_dict().items()}


def _assert_same_run(run_dir, trainer, reference):
    rows, state = reference
    got = LossHistory(Path(run_dir) / "losses.csv").read()
    assert [r["step"] for r in got] == list(range(1, TOTAL + 1))
    for a, b in zip(got, rows):
        assert a == b, (a, b)  # exact float equality on every column (loss, components, lr, grad_norm)
    for k, v in trainer.model.state_dict().items():
        assert torch.equal(v, state[k]), k


# ------------------------------------------------------------------------------------------------


def test_cosine_warmup_matches_closed_form():
    p = nn.Parameter(torch.zeros(1))
    opt = torch.optim.AdamW([p], lr=2e-3)
    W, T, m = 5, 25, 0.1
    sched = cosine_with_warmup(opt, W, T, m)
    lrs = []
    for _ in range(T + 5):
        lrs.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()

    def closed(s):
        if s < W:
            return (s + 1) / W
        return m + (1 - m) * 0.5 * (1 + math.cos(math.pi * min(1.0, (s - W) / (T - W))))

    for s, lr in enumerate(lrs):
        assert lr == pytest.approx(2e-3 * closed(s), rel=1e-12, abs=0), s
    assert lrs[0] == pytest.approx(2e-3 / 5)  # first step already learns
    assert lrs[W - 1] == pytest.approx(2e-3) and lrs[W] == pytest.approx(2e-3)  # peak
    assert lrs[15] == pytest.approx(2e-3 * (m + (1 - m) * 0.5))  # half way through the cosine
    assert lrs[T] == pytest.approx(2e-3 * m) and lrs[T + 4] == pytest.approx(2e-3 * m)
    assert cosine_warmup_factor(0, 0, 10) == 1.0  # no warm-up


def test_weight_decay_groups():
    model = StandIn()
    model.teacher = nn.Linear(4, 4).requires_grad_(False)
    model.bn = nn.BatchNorm1d(4)
    decay, no_decay = split_weight_decay_params(model)
    decay_names = {n for n, _ in decay}
    no_decay_names = {n for n, _ in no_decay}
    assert decay_names == {"encoder.0.weight", "encoder.4.weight", "head.weight"}
    assert no_decay_names == {
        "encoder.0.bias", "encoder.1.weight", "encoder.1.bias", "encoder.4.bias",
        "pos_embed.0.weight", "pos_embed.0.bias", "pos_embed.2.weight", "pos_embed.2.bias",
        "cls_token", "head.bias", "logit_scale", "bn.weight", "bn.bias",
    }
    opt = build_optimizer(model, lr=1e-3, weight_decay=0.05, betas=(0.9, 0.95))
    groups = {g["group_name"]: g for g in opt.param_groups}
    assert groups["decay"]["weight_decay"] == 0.05 and groups["no_decay"]["weight_decay"] == 0.0
    assert set(groups["decay"]["param_names"]) == decay_names
    assert set(groups["no_decay"]["param_names"]) == no_decay_names
    assert groups["decay"]["betas"] == (0.9, 0.95)
    n_opt = sum(len(g["params"]) for g in opt.param_groups)
    assert n_opt == sum(p.requires_grad for p in model.parameters())  # frozen teacher left out


def test_sampler_is_resumable_and_shards_by_rank():
    s = ResumableSampler(30, 4, seed=5)
    first = [s.next_batch() for _ in range(10)]  # crosses into epoch 1
    assert s.epoch == 1
    assert len(set(torch.cat(first[:7]).tolist())) == 28  # no repeats within an epoch
    state = s.state_dict()
    cont = [s.next_batch() for _ in range(9)]
    r = ResumableSampler(30, 4, seed=5)
    r.load_state_dict(state)
    assert all(torch.equal(a, b) for a, b in zip(cont, [r.next_batch() for _ in range(9)]))
    assert not torch.equal(ResumableSampler(30, 4, seed=6).next_batch(), ResumableSampler(30, 4, seed=5).next_batch())
    # 2 ranks with batch b see, together, exactly the samples of 1 rank with batch 2b
    one = ResumableSampler(64, 8, seed=1)
    ranks = [ResumableSampler(64, 4, seed=1, rank=r, world_size=2) for r in range(2)]
    for _ in range(20):
        joint = torch.cat([rk.next_batch() for rk in ranks])
        assert sorted(joint.tolist()) == sorted(one.next_batch().tolist())
    with pytest.raises(ValueError, match="fewer than batch_size"):
        ResumableSampler(10, 8, world_size=2, rank=0)


def test_autocast_context():
    a = torch.randn(4, 4)
    with autocast_context("cpu"):
        assert (a @ a).dtype == torch.float32  # never implicit on CPU
    with autocast_context("cpu", enabled=True):
        assert (a @ a).dtype == torch.bfloat16
    with autocast_context(torch.device("cuda"), enabled=False):
        assert (a @ a).dtype == torch.float32


def test_loss_history_truncate_and_plot(tmp_path):
    h = LossHistory(tmp_path / "losses.csv")
    for s in range(1, 11):
        h.append(s, {"loss": 1.0 / s, "loss_mae": 0.1 * s})
    h.append(11, {"loss": 0.05, "loss_mae": 1.0, "extra": 3.0})  # a new column rewrites the header
    assert h.fields == ["step", "loss", "loss_mae", "extra"]
    assert LossHistory(tmp_path / "losses.csv").read()[2]["loss"] == 1.0 / 3  # exact round trip
    assert h.truncate(6) == 6
    h2 = LossHistory(tmp_path / "losses.csv")  # reopened (as after a restart)
    h2.append(7, {"loss": 0.5, "loss_mae": 0.7})
    rows = h2.read()
    assert [r["step"] for r in rows] == [1, 2, 3, 4, 5, 6, 7] and "extra" not in rows[-1]
    png = h2.plot(tmp_path / "loss_curves.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_resume_after_crash_is_exact(tmp_path, reference):
    def crash(trainer, step, batch, out):
        if step == 13:
            raise RuntimeError("simulated crash")

    with pytest.raises(RuntimeError, match="simulated crash"):
        _trainer(tmp_path, hooks=[crash]).fit()
    assert latest_checkpoint(tmp_path).name == "step_000010"
    assert len(LossHistory(tmp_path / "losses.csv").read()) == 12  # rows 11-12 must be dropped on resume

    torch.manual_seed(12345)  # a "new process": other global RNG state, other initial weights
    t = _trainer(tmp_path, model_seed=7)
    res = t.fit(resume=True)
    assert res.resumed_from == 10 and res.step == TOTAL and not res.interrupted
    _assert_same_run(tmp_path, t, reference)
    assert sorted(p.name for p in (tmp_path / "checkpoints").glob("step_*")) == ["step_000010", "step_000020"]


def test_sigint_checkpoints_then_resume_is_exact(tmp_path, reference):
    def interrupt(trainer, step, batch, out):
        if step == 7:
            os.kill(os.getpid(), signal.SIGINT)

    # A process started in the background by a non-interactive shell (as CI may be) inherits an
    # ignored SIGINT: install Python's usual handler for this test, so "restored" has one meaning.
    outer = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        res = _trainer(tmp_path, hooks=[interrupt]).fit()
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # handler restored
    finally:
        signal.signal(signal.SIGINT, outer)
    assert res.interrupted and res.signal == signal.SIGINT and res.step == 7
    assert latest_checkpoint(tmp_path).name == "step_000007"

    t = _trainer(tmp_path, model_seed=1)
    res = t.fit(resume=True)
    assert res.resumed_from == 7 and res.step == TOTAL
    _assert_same_run(tmp_path, t, reference)


def test_stop_at_step_cuts_the_schedule_and_resumes_to_the_same_run(tmp_path, reference):
    """stop_at_step=6 ends at step 6 (checkpointed) with the 20-step schedule's learning rates, and
    a resume without it ends exactly like the uninterrupted 20-step run."""
    res = _trainer(tmp_path, stop_at_step=6).fit()
    assert res.step == 6 and res.total_steps == TOTAL and not res.interrupted
    assert latest_checkpoint(tmp_path).name == "step_000006"
    rows = LossHistory(tmp_path / "losses.csv").read()
    assert [r["step"] for r in rows] == [1, 2, 3, 4, 5, 6]
    assert [r["lr"] for r in rows] == [r["lr"] for r in reference[0][:6]]  # not a 6-step schedule
    t = _trainer(tmp_path, model_seed=5)
    res = t.fit(resume=True)
    assert res.resumed_from == 6 and res.step == TOTAL
    _assert_same_run(tmp_path, t, reference)


@pytest.mark.parametrize("bad", [0, TOTAL + 1])
def test_stop_at_step_outside_the_schedule_is_refused(tmp_path, bad):
    with pytest.raises(ValueError, match=r"stop_at_step must be in \[1, total_steps=20\]"):
        _trainer(tmp_path, stop_at_step=bad)


def test_fresh_run_refuses_existing_checkpoints(tmp_path):
    _trainer(tmp_path, total=2, checkpoint_every=0).fit()
    with pytest.raises(FileExistsError, match="resume"):
        _trainer(tmp_path, total=2).fit()
    # resume of a finished run is a no-op that reports the final step
    assert _trainer(tmp_path, total=2).fit(resume=True).step == 2


DDP_SCRIPT = textwrap.dedent(
    """
    import json, sys
    import torch, torch.nn as nn, torch.nn.functional as F
    from clar_rl.training import (Checkpointing, Runtime, Trainer, TrainSteps, build_optimizer, cosine_with_warmup,
                                  init_distributed, cleanup_distributed)

    class Reg(nn.Module):  # no dropout / batchnorm / batch-coupled loss: DDP == big batch
        def __init__(self):
            super().__init__()
            self.net = nn.Sequential(nn.Linear(6, 16), nn.Tanh(), nn.LayerNorm(16), nn.Linear(16, 1))
        def forward(self, b):
            return {"loss": F.mse_loss(self.net(b["x"]), b["y"])}

    def main(out_dir, batch):
        info = init_distributed(device="cpu")
        torch.manual_seed(0)
        model = Reg()
        g = torch.Generator().manual_seed(1)
        data = {"x": torch.randn(64, 6, generator=g), "y": torch.randn(64, 1, generator=g)}
        opt = build_optimizer(model, 1e-2, 0.05)
        sched = cosine_with_warmup(opt, 2, 6)
        t = Trainer(model, opt, sched, data, out_dir + "/run", TrainSteps(6, batch, seed=0),
                    Checkpointing(every=3, plot=False), Runtime(device="cpu", dist=info, log_every=2, progress=False))
        res = t.fit()
        torch.save(model.state_dict(), f"{out_dir}/rank{info.rank}.pt")
        json.dump({"rank": info.rank, "world_size": info.world_size, "backend": info.backend, "step": res.step},
                  open(f"{out_dir}/info{info.rank}.json", "w"))
        cleanup_distributed()

    if __name__ == "__main__":
        torch.set_num_threads(1)
        main(sys.argv[1], int(sys.argv[2]))
    """
)


def test_ddp_two_gloo_ranks_match_one_process_with_double_batch(tmp_path):
    script = tmp_path / "ddp_worker.py"
    script.write_text(DDP_SCRIPT)
    two, one = tmp_path / "two", tmp_path / "one"
    two.mkdir(), one.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("RANK", "WORLD_SIZE", "LOCAL_RANK")}
    env["OMP_NUM_THREADS"] = "1"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nnodes=1", "--nproc_per_node=2",
           str(script), str(two), "4"]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    # Meanwhile, the 1-process reference with batch 2b runs here (no torchrun env: not distributed).
    runpy.run_path(str(script))["main"](str(one), 8)
    out, _ = proc.communicate(timeout=180)
    assert proc.returncode == 0, out[-4000:]

    infos = [json.loads((two / f"info{r}.json").read_text()) for r in range(2)]
    assert [(i["rank"], i["world_size"], i["backend"], i["step"]) for i in infos] == [(0, 2, "gloo", 6), (1, 2, "gloo", 6)]
    r0, r1 = (torch.load(two / f"rank{r}.pt") for r in range(2))
    single = torch.load(one / "rank0.pt")
    for k in r0:
        assert torch.equal(r0[k], r1[k]), k  # ranks stay identical
        torch.testing.assert_close(r0[k], single[k], rtol=1e-5, atol=1e-6)  # = one process, batch 2b
    # logged losses are averaged over ranks = the big-batch loss
    l2 = [r["loss"] for r in LossHistory(two / "run" / "losses.csv").read()]
    l1 = [r["loss"] for r in LossHistory(one / "run" / "losses.csv").read()]
    assert len(l2) == 6 and l2 == pytest.approx(l1, rel=1e-5)
    # the checkpoint holds both ranks' RNG states
    state = json.loads((latest_checkpoint(two / "run") / "state.json").read_text())
    assert len(state["rng"]["per_rank"]) == 2 and state["rng"]["world_size"] == 2


# ------------------------------------------------------------------------------------------------
# recipe


def _compose(overrides):
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(RECIPES / "config"), version_base=None):
        return compose("pretrain", overrides=overrides, return_hydra_config=False)


@pytest.mark.parametrize(
    "ablation, flags",
    [("full", (True, True, True)), ("no_mae", (False, True, True)), ("no_local", (True, True, False)),
     ("no_local_no_contrastive", (True, False, False))],
)
def test_pretrain_config_presets(ablation, flags):
    cfg = _compose([f"ablation={ablation}", "model=tiny", "data.path=/data/x"])
    assert (cfg.ablation.use_mae, cfg.ablation.use_global, cfg.ablation.use_local) == flags
    assert cfg.model.preset == "tiny" and cfg.mask_ratio == 0.6
    assert dict(cfg.loss_weights) == {"mae": 1.5, "pi": 0.5, "pt": 0.5, "local": 0.5}
    assert cfg.optim.lr == 1e-3 and cfg.optim.weight_decay == 0.05 and cfg.checkpoint.max_shard_mb == 15
    assert cfg.teacher.image == "scratch" and cfg.teacher.text == "minilm"
    assert cfg.device == "auto" and cfg.compile is False and cfg.resume is False and cfg.rerun.enabled is False


def test_compile_takes_a_torch_compile_mode(tmp_path, monkeypatch):
    seen = []
    monkeypatch.setattr(torch, "compile", lambda module, **kw: seen.append(kw) or module)
    _trainer(tmp_path / "a", compile="reduce-overhead")
    _trainer(tmp_path / "b", compile=True)
    _trainer(tmp_path / "c")
    assert seen == [{"mode": "reduce-overhead", "dynamic": False}, {"mode": None, "dynamic": False}]
    with pytest.raises(ValueError, match=r"compile must be True, False or one of \['default', 'reduce-overhead'"):
        _trainer(tmp_path / "d", compile="fast")
    cfg = _compose(["model=tiny", "data.path=/data/x", "compile=reduce-overhead"])
    assert PretrainRunConfig.from_dict(cfg).compile == "reduce-overhead"
    with pytest.raises(ValueError, match=r"compile must be true, false or a torch.compile mode \['default'"):
        PretrainRunConfig.from_dict(_compose(["model=tiny", "data.path=/data/x", "compile=fast"]))


def test_compiled_pretraining_step_groups_outside_the_graph(tmp_path, monkeypatch):
    """The driver's batches carry the grouping (computed eagerly after the subsampling), so the
    compiled forward + backward of the real tiny pre-trainer is one graph: ``fullgraph=True`` turns
    any graph break into an error. ``aot_eager`` traces forward and backward like inductor does,
    without generating code (slow on a small CPU); its losses match the eager run's."""
    from clar_rl.core import keys

    real_compile = torch.compile
    monkeypatch.setattr(torch, "compile", lambda module, mode=None, dynamic=None: real_compile(
        module, backend="aot_eager", fullgraph=True, dynamic=dynamic))
    cfg = PretrainRunConfig.from_dict(_compose(["model=tiny", "teacher.text=none", "data.path=/data/x", "data.num_points=128"]))
    rows, seen = [], []
    for compile_ in (False, True):
        torch.manual_seed(0)
        model = pretrain_run.build_model(cfg, [])
        opt = build_optimizer(model, lr=1e-3, weight_decay=0.05)
        hook = lambda trainer, step, batch, out: seen.append(batch)  # noqa: E731
        trainer = Trainer(model, opt, None, _contract_samples(), tmp_path / str(compile_), TrainSteps(2, 4, seed=1),
                          Checkpointing(every=0, plot=False),
                          Runtime(device="cpu", compile=compile_, log_every=1, progress=False),
                          Callbacks(pretrain_run.make_prepare_batch(cfg, torch.device("cpu"), model), hooks=[hook]))
        assert trainer.fit().step == 2
        rows.append(LossHistory(tmp_path / str(compile_) / "losses.csv").read())
    torch._dynamo.reset()
    batch = seen[-1]
    assert batch[keys.POINT_CLOUD].shape == (4, 128, 3)  # subsampled first, then grouped
    c = model.encoder.config
    assert batch[keys.PATCH_INDEX].shape == (4, c.num_groups, c.group_size)
    center_idx, idx = model.encoder.group_indices(batch[keys.POINT_CLOUD])
    assert torch.equal(batch[keys.PATCH_CENTER_INDEX], center_idx) and torch.equal(batch[keys.PATCH_INDEX], idx)
    for eager, compiled in zip(*rows):
        for k in ("loss", "loss_mae", "loss_pi", "loss_local"):
            assert compiled[k] == pytest.approx(eager[k], rel=1e-4, abs=1e-6), (k, eager["step"])


def test_build_optimizer_fuses_adamw_on_cuda_only():
    model = nn.Linear(3, 2)
    assert not build_optimizer(model, 1e-3, 0.05).defaults["fused"]  # CPU: torch's default path
    assert build_optimizer(model, 1e-3, 0.05, fused=False).defaults["fused"] is False
    if torch.cuda.is_available():
        assert build_optimizer(model.cuda(), 1e-3, 0.05).defaults["fused"] is True


def test_pretrain_run_maps_config_onto_model_builder():
    cfg = PretrainRunConfig.from_dict(_compose(["ablation=no_local", "model=small", "model.trans_dim=256", "teacher.image=open_clip",
                                                "teacher.image_checkpoint=/w/clip.bin", "teacher.text=none", "data.path=/d"]))
    mc = pretrain_run.model_config(cfg)
    assert mc["encoder"] == {"preset": "small", "trans_dim": 256}
    assert mc["pretrain"] == {"mask_ratio": 0.6, "alpha": 1.5, "beta": 0.5, "gamma": 0.5, "theta": 0.5,
                              "use_mae": True, "use_global": True, "use_local": False}
    assert mc["image_teacher"] == {"kind": "open_clip", "checkpoint_path": "/w/clip.bin"}
    assert mc["text_teacher"] == {"kind": "none"}


def test_pretrain_run_with_stand_in(tmp_path):
    n = 48
    g = torch.Generator().manual_seed(0)
    data = TensorDict(x=torch.randn(n, 6, generator=g), y=torch.randn(n, 1, generator=g),
                      point_cloud=torch.randn(n, 40, 3, generator=g), batch_size=[n])

    class CloudStandIn(StandIn):
        clamped = 0

        def forward(self, batch):
            assert batch["point_cloud"].shape[1:] == (32, 3)  # data.num_points subsampling
            return super().forward(batch)

        def clamp_parameters_(self):
            self.clamped += 1

    models = []

    def model_builder(cfg, tasks):
        models.append(CloudStandIn())
        return models[-1]

    run_dir = tmp_path / "run"
    base = ["data.path=unused", "data.num_points=32", f"run_dir={run_dir}", "optim.total_steps=6",
            "optim.warmup_steps=2", "optim.batch_size=8", "checkpoint.every_n_steps=3", "progress=false",
            "log_every_n_steps=2", "device=cpu", "rerun.enabled=true", "rerun.every_n_steps=3"]
    res = pretrain_run.run(_compose(base), model_builder=model_builder, data_builder=lambda cfg: (data, []))
    assert res.step == 6 and not res.interrupted
    for name in ("losses.csv", "loss_curves.png", "summary.json", "pretrain.rrd"):
        assert (run_dir / name).is_file(), name
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["completed"] and set(summary["final"]) >= {"loss", "loss_mse", "lr", "grad_norm"}
    assert models[-1].clamped == 6  # after_optimizer_step wired to clamp_parameters_
    assert latest_checkpoint(run_dir).name == "step_000006"
    # resume=true with a longer schedule continues the same run dir
    res = pretrain_run.run(_compose(base[:3] + ["optim.total_steps=8"] + base[4:] + ["resume=true", "rerun.enabled=false",
                                                                                     "resume_allow_changes=[optim.total_steps]"]),
                           model_builder=model_builder, data_builder=lambda cfg: (data, []))
    assert res.resumed_from == 6 and res.step == 8
    assert [r["step"] for r in LossHistory(run_dir / "losses.csv").read()] == list(range(1, 9))
    # optim.stop_at_step ends a run early (a budget cut from a longer schedule); lifting it on
    # resume is no config change
    run2 = tmp_path / "run2"
    cut = [f"run_dir={run2}"] + base[3:] + ["optim.stop_at_step=4", "rerun.enabled=false"]
    res = pretrain_run.run(_compose(base[:2] + cut), model_builder=model_builder, data_builder=lambda cfg: (data, []))
    assert res.step == 4 and res.total_steps == 6 and latest_checkpoint(run2).name == "step_000004"
    assert not json.loads((run2 / "summary.json").read_text())["completed"]
    res = pretrain_run.run(_compose(base[:2] + cut[:-2] + ["resume=true", "rerun.enabled=false"]),
                           model_builder=model_builder, data_builder=lambda cfg: (data, []))
    assert res.resumed_from == 4 and res.step == 6


def _contract_samples(n: int = 12, num_points: int = 160, views: int = 2, hw: int = 32) -> TensorDict:
    """Random pre-training samples in the docs/CONTRACTS.md layout, seen by cameras 1.5 m above."""
    from clar_rl.ops import fovy_intrinsics

    g = torch.Generator().manual_seed(0)
    intr = fovy_intrinsics(45.0, hw, hw).expand(n, views, 3, 3).clone()
    extr = torch.eye(4).expand(n, views, 4, 4).clone()
    extr[..., :3, 3] = torch.tensor([0.2, 0.8, 1.5])
    return TensorDict(
        {
            "point_cloud": torch.rand(n, num_points, 3, generator=g) * 0.4 + torch.tensor([0.0, 0.6, 0.0]),
            "point_cloud_colors": torch.rand(n, num_points, 3, generator=g),
            "views": TensorDict(
                {
                    "rgb": torch.randint(0, 255, (n, views, hw, hw, 3), dtype=torch.uint8, generator=g),
                    "depth": torch.full((n, views, hw, hw), 1.5),
                    "intrinsics": intr,
                    "extrinsics": extr,
                },
                batch_size=[n, views],
            ),
            "task_id": torch.zeros(n, dtype=torch.long),
        },
        batch_size=[n],
    )


def test_pretrain_recipe_end_to_end_with_clar_pretrainer(tmp_path, monkeypatch):
    """The real model (tiny preset, scratch image tower, no text teacher) and the real data reader,
    on a small synthetic data set in the builder's on-disk format. Run A goes through the Hydra
    command line; run B crashes after its step-2 checkpoint and is resumed (resume=true): its CSV
    must equal A's bit for bit."""
    pytest.importorskip("clar_rl.models")
    data_mod = pytest.importorskip("clar_rl.data")
    samples = _contract_samples()
    ds = tmp_path / "data"
    tasks = [{"name": "reach", "descriptions": ["reach the goal"]}]
    writer = data_mod.ShardedDatasetWriter(ds, config={"synthetic": True}, seed=0, tasks=tasks, num_samples=12, shard_size=6)
    writer.open()
    for k in range(2):
        writer.write_shard(k, samples[6 * k : 6 * (k + 1)].clone())
    assert writer.finalize()

    def overrides(run_dir, *extra):
        return ["model=tiny", "teacher.text=none", f"data.path={ds}", "data.num_points=128", f"run_dir={run_dir}",
                "optim.total_steps=4", "optim.warmup_steps=1", "optim.batch_size=4", "checkpoint.every_n_steps=2",
                "device=cpu", "progress=false", "log_every_n_steps=1", *extra]

    env = {k: v for k, v in os.environ.items() if k not in ("RANK", "WORLD_SIZE", "LOCAL_RANK")}
    env["OMP_NUM_THREADS"] = "1"  # same thread count as this process: bit-identical float reductions
    p = subprocess.run([sys.executable, str(RECIPES / "pretrain.py"), *overrides(tmp_path / "a")], env=env,
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-4000:]
    for name in ("losses.csv", "loss_curves.png", "summary.json", ".hydra/config.yaml", ".hydra/overrides.yaml"):
        assert (tmp_path / "a" / name).is_file(), name
    log_text = (tmp_path / "a" / "pretrain.log").read_text()  # the recipe's log, not an empty file
    assert "clar_rl pre-training" in log_text and "step 4/4" in log_text and "done: step 4/4" in log_text
    manifest = json.loads((latest_checkpoint(tmp_path / "a") / "manifest.json").read_text())
    assert manifest["encoder"]["config"]["trans_dim"] == 64 and manifest["encoder"]["state_prefix"] == "encoder."
    from clar_rl.transforms import CLAREncode

    assert CLAREncode.from_checkpoint(tmp_path / "a").encoder.config.trans_dim == 64  # from the run dir alone
    rows = LossHistory(tmp_path / "a" / "losses.csv").read()
    assert [r["step"] for r in rows] == [1, 2, 3, 4]
    assert {"loss", "loss_mae", "loss_pi", "loss_pt", "loss_local", "local_valid_fraction", "logit_scale"} <= set(rows[-1])
    assert all(math.isfinite(r["loss"]) for r in rows)

    def crash(cfg, run_dir):
        def hook(trainer, step, batch, out):
            if step == 3:
                raise RuntimeError("simulated crash")
        return hook

    with monkeypatch.context() as m:
        m.setattr(pretrain_run, "rerun_hook", crash)
        with pytest.raises(RuntimeError, match="simulated crash"):
            pretrain_run.run(_compose(overrides(tmp_path / "b", "rerun.enabled=true")))
    torch.manual_seed(99)
    res = pretrain_run.run(_compose(overrides(tmp_path / "b", "resume=true")))
    assert res.resumed_from == 2 and res.step == 4
    assert LossHistory(tmp_path / "b" / "losses.csv").read() == rows
    summary = json.loads((tmp_path / "b" / "summary.json").read_text())
    assert summary["final"]["loss"] == rows[-1]["loss"] and summary["resumed_from"] == 2


# ------------------------------------------------------------------------------------------------
# DDP with the real pre-trainer, resume checks, errors users hit


def _write_dataset(root, n=16, num_points=160, seed=0):
    """A small data set in the builder's on-disk format (``clar_rl.data.ShardedDatasetWriter``)."""
    data_mod = pytest.importorskip("clar_rl.data")
    samples = _contract_samples(n=n, num_points=num_points)
    if seed:
        g = torch.Generator().manual_seed(seed)
        samples["views", "rgb"] = torch.randint(0, 255, samples["views", "rgb"].shape, dtype=torch.uint8, generator=g)
    tasks = [{"name": "reach", "descriptions": ["reach the goal"]}]
    half = n // 2
    writer = data_mod.ShardedDatasetWriter(root, config={"synthetic": True, "seed": seed}, seed=seed, tasks=tasks,
                                           num_samples=n, shard_size=half)
    writer.open()
    for k in range(2):
        writer.write_shard(k, samples[half * k : half * (k + 1)].clone())
    assert writer.finalize()
    return root


DDP_PRETRAIN_SCRIPT = textwrap.dedent(
    """
    import json, sys
    import torch
    from hydra import compose, initialize_config_dir

    from clar_rl.stages.pretrain import _run as pretrain_run

    recipes, out, overrides = sys.argv[1], sys.argv[2], sys.argv[3:]
    with initialize_config_dir(config_dir=recipes + "/config", version_base=None):
        cfg = compose("pretrain", overrides=overrides)
    models = []

    def builder(cfg, tasks):
        models.append(pretrain_run.build_model(cfg, tasks))
        return models[-1]

    torch.set_num_threads(1)
    res = pretrain_run.run(cfg, model_builder=builder)
    import os
    rank = int(os.environ.get("RANK", "0"))
    # parameters (BatchNorm running statistics are per rank between DDP's buffer broadcasts)
    torch.save({k: v.detach().cpu() for k, v in models[-1].named_parameters()}, f"{out}/rank{rank}.pt")
    json.dump({"step": res.step}, open(f"{out}/info{rank}.json", "w"))
    """
)


def test_ddp_pretraining_of_the_real_clar_model_with_two_gloo_ranks(tmp_path):
    """The README's torchrun command with the real CLARPretrainer (tiny) and the default
    ddp.find_unused_parameters=true: it crashed at step 1 ("Expected to mark a variable ready only
    once"). Both ranks must finish with identical parameters, equal to rank 0's checkpoint.
    (Buffers are not compared: DDP broadcasts rank 0's at the start of each forward, so after the
    last step each rank holds its own BatchNorm running statistics; the checkpoint has rank 0's.)"""
    pytest.importorskip("clar_rl.models")
    ds = _write_dataset(tmp_path / "data")
    script = tmp_path / "ddp_pretrain.py"
    script.write_text(DDP_PRETRAIN_SCRIPT)
    run_dir = tmp_path / "run"
    overrides = ["model=tiny", "teacher.text=none", f"data.path={ds}", "data.num_points=128", f"run_dir={run_dir}",
                 "optim.total_steps=3", "optim.warmup_steps=1", "optim.batch_size=4", "checkpoint.every_n_steps=3",
                 "device=cpu", "progress=false", "log_every_n_steps=1"]
    env = {k: v for k, v in os.environ.items() if k not in ("RANK", "WORLD_SIZE", "LOCAL_RANK")}
    env["OMP_NUM_THREADS"] = "1"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nnodes=1", "--nproc_per_node=2",
           str(script), str(RECIPES), str(tmp_path), *overrides]
    p = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=240)
    assert p.returncode == 0, (p.stdout + p.stderr)[-4000:]
    assert [json.loads((tmp_path / f"info{r}.json").read_text())["step"] for r in range(2)] == [3, 3]
    r0, r1 = (torch.load(tmp_path / f"rank{r}.pt") for r in range(2))
    assert r0.keys() == r1.keys() and len(r0) > 50
    from safetensors.torch import load_file

    ckpt = latest_checkpoint(run_dir)
    saved = {}
    for f in sorted(ckpt.glob("model-*.safetensors")):
        saved.update(load_file(str(f)))
    for k in r0:
        assert torch.equal(r0[k], r1[k]), k  # DDP kept the ranks identical
        if k in saved:
            assert torch.equal(r0[k], saved[k]), k
    first = LossHistory(run_dir / "losses.csv").read()[0]
    assert math.isfinite(first["loss"]) and first["loss_mae"] > 0 and first["loss_local"] != 0


def _stand_in_run(overrides, data):
    return pretrain_run.run(_compose(overrides), model_builder=lambda cfg, tasks: StandIn(),
                      data_builder=lambda cfg: (data, []))


def test_resume_refuses_a_changed_config_naming_each_field_and_keeps_the_record(tmp_path):
    data = _data(48)
    data["point_cloud"] = torch.randn(48, 40, 3, generator=torch.Generator().manual_seed(0))
    run_dir = tmp_path / "run"
    base = ["data.path=unused", f"run_dir={run_dir}", "optim.total_steps=4", "optim.warmup_steps=1", "optim.batch_size=8",
            "checkpoint.every_n_steps=2", "progress=false", "device=cpu", "model=small"]
    _stand_in_run(base, data)
    record = run_dir / ".hydra" / "config.yaml"
    before = record.read_bytes()
    assert b"total_steps: 4" in before
    # a changed lr and total_steps: refused, both named with both values
    with pytest.raises(ValueError, match=r"(?s)optim\.lr: stored 0\.001, requested 0\.002.*optim\.total_steps: "
                                         r"stored 4, requested 6.*resume_allow_changes=\[optim\.lr,optim\.total_steps\]"):
        _stand_in_run(base + ["resume=true", "optim.lr=2e-3", "optim.total_steps=6"], data)
    # another model preset: says which preset the checkpoint has; cannot be allowed
    with pytest.raises(ValueError, match=r"model preset 'small': resume with model=small"):
        _stand_in_run(base + ["resume=true", "model=tiny", "resume_allow_changes=[model]"], data)
    # a fresh run into a run dir with checkpoints is refused
    with pytest.raises(FileExistsError, match="resume=true"):
        _stand_in_run(base, data)
    assert record.read_bytes() == before  # no refused run touched the run's record
    assert [r["step"] for r in LossHistory(run_dir / "losses.csv").read()] == [1, 2, 3, 4]
    # an explicit, allowed change: accepted, recorded, the previous record kept
    res = _stand_in_run(base + ["resume=true", "optim.total_steps=6", "resume_allow_changes=[optim.total_steps]"], data)
    assert res.resumed_from == 4 and res.step == 6
    assert (run_dir / ".hydra" / "config.before_step_000004.yaml").read_bytes() == before
    assert b"total_steps: 6" in record.read_bytes()
    assert "resume_allow_changes: optim.total_steps changed from 4 to 6" in (run_dir / "pretrain.log").read_text()


def test_pretraining_without_data_path_names_the_option_and_the_build_command(tmp_path):
    """Through the Hydra command line: a clear error, and no (empty) run directory left behind."""
    env = {k: v for k, v in os.environ.items() if k not in ("RANK", "WORLD_SIZE", "LOCAL_RANK")}
    for extra, needle in (([], "data.path is not set"), ([f"data.path={tmp_path / 'nope'}"], "does not exist")):
        cwd = tmp_path / f"cwd{len(extra)}"
        cwd.mkdir()
        p = subprocess.run([sys.executable, str(RECIPES / "pretrain.py"), "model=tiny", "run_dir=runs/demo", "device=cpu", *extra],
                           env=env, cwd=cwd, capture_output=True, text=True, timeout=120)
        assert p.returncode != 0
        assert needle in p.stderr and "python recipes/build_pretrain_data.py out_dir=" in p.stderr, p.stderr[-2000:]
        assert list(cwd.iterdir()) == []  # no runs/demo, no .hydra, no log file


def test_cpu_runs_get_cpu_sized_defaults():
    cfg = PretrainRunConfig.from_dict(_compose(["data.path=/d"]))
    sized, filled = cfg.with_device_sizes(torch.device("cpu"))
    assert filled == {"optim.total_steps": 60, "optim.warmup_steps": 6, "optim.batch_size": 8, "checkpoint.every_n_steps": 30}
    assert sized.optim.total_steps == 60 and sized.checkpoint.every_n_steps == 30
    assert cfg.optim.total_steps is None and cfg.checkpoint.every_n_steps is None  # the caller's config is left as it was
    gpu = PretrainRunConfig.from_dict(_compose(["data.path=/d", "optim.total_steps=123"]))
    sized, filled = gpu.with_device_sizes(torch.device("cuda", 0))
    assert filled == {"optim.warmup_steps": 1000, "optim.batch_size": 128, "checkpoint.every_n_steps": 1000}
    assert sized.optim.total_steps == 123  # a value given on the command line is kept


def test_no_internal_notes_in_user_facing_code():
    """No TODO / FIXME / XXX notes in src/ or recipes/ (they end up in users' tracebacks)."""
    import re

    pattern = re.compile(r"\b(TODO|FIXME|XXX)\b(?!X)")
    hits = []
    for root in (REPO / "src", REPO / "recipes"):
        for f in sorted(root.rglob("*")):
            if f.suffix in (".py", ".yaml") and f.is_file():
                for i, line in enumerate(f.read_text().splitlines(), 1):
                    if pattern.search(line):
                        hits.append(f"{f.relative_to(REPO)}:{i}: {line.strip()}")
    assert not hits, "\n".join(hits)
