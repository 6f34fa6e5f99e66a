"""Behaviour cloning: head, policy, tiny end-to-end run, resume, mismatch errors, eval recipe."""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch
from torch import nn

from clar_rl.core import keys
from clar_rl.data.demos import DemoConfig, MissingDemos, collect_demos
from clar_rl.policies import BCPolicy, DP3Encoder, PointNetEncoder, StackedHead
from clar_rl.stages.bc import _training as bc_mod
from clar_rl.stages.bc import (
    BCConfig,
    ConfigMismatch,
    EncoderConfig,
    evaluate_run,
    load_policy,
    train_bc,
    wilson_interval,
)
from clar_rl.transforms import CloudSpec

DEMO = dict(steps=60, cameras=["corner"], height=48, width=48, num_points=128, envs_per_task=4, device="cpu")


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    out = tmp_path_factory.mktemp("bc") / "demos"
    collect_demos(DemoConfig(tasks=["reach"], out_dir=str(out), episodes=3, **DEMO), progress=False)
    return out


def tiny_cfg(demos, run_dir, **kw) -> BCConfig:
    base = dict(
        tasks=["reach"], demos=str(demos), num_train=2, num_val=1,
        encoder=EncoderConfig(kind="clar_scratch", preset="tiny", frozen=True, checkpoint=None),
        hidden=[32, 32], epochs=2, eval_every=1, eval_episodes=2, eval_steps=10, run_dir=str(run_dir),
        progress=False, device="cpu", render_device="cpu", stop_when_all_succeeded=False,
    )
    base.update(kw)
    return BCConfig(**base)


# ---------------------------------------------------------------------------------------------- head
def test_stacked_head_equals_batchnorm_mlp():
    torch.manual_seed(0)
    head = StackedHead(1, 10, (16, 16), 4)
    ref = nn.Sequential(nn.BatchNorm1d(10), nn.Linear(10, 16), nn.ReLU(), nn.Linear(16, 16), nn.ReLU(), nn.Linear(16, 4))
    with torch.no_grad():
        for i, lin in enumerate([ref[1], ref[3], ref[5]]):
            lin.weight.copy_(head.weights[i][0].T)
            lin.bias.copy_(head.biases[i][0, 0])
    x = torch.randn(8, 10) * 3 + 1
    for _ in range(3):  # train mode: batch statistics, running stats updated identically
        torch.testing.assert_close(head(x.unsqueeze(0))[0], ref(x))
    torch.testing.assert_close(head.running_mean[0], ref[0].running_mean)
    torch.testing.assert_close(head.running_var[0], ref[0].running_var)
    head.eval(), ref.eval()
    torch.testing.assert_close(head(x.unsqueeze(0))[0], ref(x))


def test_stacked_heads_are_independent_and_start_small():
    torch.manual_seed(0)
    head = StackedHead(3, 6, (8,), 4)
    x = torch.randn(3, 5, 6)
    assert head(x).abs().max() < 0.1  # last layer scaled by 0.01
    y = torch.randn(3, 5, 4)
    loss = ((head(x) - y) ** 2).mean(dim=(1, 2))
    g_all = torch.autograd.grad(loss.sum(), head.weights[0])[0]
    x2 = x.clone()
    x2[1:] = torch.randn(2, 5, 6)  # other heads' data change
    loss2 = ((head(x2) - y) ** 2).mean(dim=(1, 2))
    g0 = torch.autograd.grad(loss2[0], head.weights[0])[0]
    torch.testing.assert_close(g_all[0], g0[0])  # head 0's gradient depends on its own batch only
    with pytest.raises(ValueError, match="expected"):
        head(torch.randn(2, 5, 6))


def test_baseline_encoders_shapes():
    pts = torch.randn(3, 64, 3)
    assert PointNetEncoder()(pts).shape == (3, 256)
    dp3 = DP3Encoder()
    assert dp3(pts).shape == (3, 64)
    assert [m.normalized_shape[0] for m in dp3.modules() if isinstance(m, nn.LayerNorm)] == [64, 128, 256, 64]
    with pytest.raises(ValueError, match="choices"):
        bc_mod.build_encoder("resnet")


def test_policy_in_env_rollout():
    """BCPolicy is a tensordict module: TorchRL's env.rollout drives it on a point-cloud env."""
    from torchrl.envs import TransformedEnv

    from clar_rl.envs import make_metaworld_env
    from clar_rl.transforms import point_cloud_transforms

    env = TransformedEnv(make_metaworld_env("reach", seed=3),
                         point_cloud_transforms("reach", CloudSpec(cameras=("corner",), height=48, width=48, num_points=128), device="cpu"))
    enc = PointNetEncoder()
    policy = BCPolicy(enc, StackedHead(1, enc.out_dim + 4, (16,))).eval()
    td = env.rollout(3, policy)
    env.close()
    assert td["action"].shape == (3, 4)
    assert td["next", keys.POINT_CLOUD].shape == (3, 128, 3)


# ---------------------------------------------------------------------------------------------- runs
def test_head_fits_demo_actions(demos, tmp_path):
    cfg = tiny_cfg(demos, tmp_path / "fit", hidden=[64, 64])
    policy = bc_mod.build_policy(cfg)
    data, _ = bc_mod.prepare_data(cfg, policy.encoder, torch.device("cpu"))
    opt = torch.optim.Adam(bc_mod._param_groups(cfg, policy))
    losses = [bc_mod.train_epoch(policy, opt, data, cfg, e, torch.device("cpu")) for e in range(12)]
    assert losses[-1] <= 0.5 * losses[0], losses


def test_tiny_run_writes_results_and_checkpoints(demos, tmp_path):
    run = tmp_path / "run"
    res = train_bc(tiny_cfg(demos, run))
    for name in ("results.json", "results.csv", "results.md", "history.csv", "success.png", "config.json"):
        assert (run / name).exists(), name
    assert (run / "checkpoints" / "latest").exists() and (run / "best" / "latest").exists()
    r = res["tasks"]["reach"]
    assert r["episodes"] == 2 and 0 <= r["best_success"] <= 1 and r["final_epoch"] == 2
    assert r["best_success"] >= r["final_success"]
    assert r["final_val_mse"] > 0
    assert json.loads((run / "results.json").read_text())["tasks"]["reach"]["final_success"] == r["final_success"]
    assert res["eval_backend"] == "cpu" and "cpu physics" in (run / "results.md").read_text()
    # the stand-alone evaluation (recipes/eval.py) of the last checkpoint = the run's final evaluation
    ev = bc_mod.evaluate(bc_mod.EvalConfig(run_dir=str(run), which="last", render_device="cpu", device="cpu",
                                           progress=False))
    assert ev["tasks"]["reach"]["success_rate"] == r["final_success"]
    assert ev["backend"] == "cpu" and "cpu physics" in (run / "eval_last" / "eval.md").read_text()
    with pytest.raises(ValueError, match="backend must be one of"):
        evaluate_run(run, which="last", backend="bogus", progress=False)
    # a checkpoint made under another config: a clear error naming the fields
    with pytest.raises(ConfigMismatch, match="hidden"):
        train_bc(tiny_cfg(demos, run, hidden=[16, 16], resume=True))
    with pytest.raises(ConfigMismatch, match="encoder.kind"):
        load_policy(run, cfg=tiny_cfg(demos, run, encoder=EncoderConfig(kind="dp3")))
    with pytest.raises(ConfigMismatch, match="tasks"):
        evaluate_run(run, expect={"tasks": ["lever-pull"]}, progress=False)
    with pytest.raises(FileExistsError, match="resume=true"):
        train_bc(tiny_cfg(demos, run))


def test_interrupted_run_resumes_to_the_same_result(demos, tmp_path, monkeypatch, kill_bc_in_epoch):
    full = train_bc(tiny_cfg(demos, tmp_path / "full", epochs=3))
    kill_bc_in_epoch(tiny_cfg(demos, tmp_path / "cut", epochs=3), 2)
    real = bc_mod.train_epoch
    epochs_run = []

    def counting(policy, opt, data, cfg, epoch, device, **kw):
        epochs_run.append(epoch)
        return real(policy, opt, data, cfg, epoch, device, **kw)

    monkeypatch.setattr(bc_mod, "train_epoch", counting)
    cut = sorted((tmp_path / "cut" / "checkpoints").glob("step_*"))[-1]
    cut_timings = json.loads(json.loads((cut / "state.json").read_text())["extra"]["timings"])
    resumed = train_bc(tiny_cfg(demos, tmp_path / "cut", epochs=3, resume=True))
    assert epochs_run == [2]  # resumed from the epoch-2 checkpoint, not from scratch
    # wall clock counts the interrupted part too
    assert cut_timings["train_s"] > 0 and resumed["timings"]["train_s"] > cut_timings["train_s"]
    assert resumed["timings"]["eval_s"] > cut_timings["eval_s"] > 0
    assert resumed["tasks"] == full["tasks"]
    a, _ = load_policy(tmp_path / "full", which="last")
    b, _ = load_policy(tmp_path / "cut", which="last")
    for (n, x), (_, y) in zip(a.state_dict().items(), b.state_dict().items()):
        torch.testing.assert_close(x, y, msg=n)
    # a complete run asked again returns its recorded results (timings included) without training
    # or evaluating: no evaluation pool is started
    epochs_run.clear()
    monkeypatch.setattr(bc_mod, "make_eval_pool", lambda *a, **k: pytest.fail("a complete run started a pool"))
    again = train_bc(tiny_cfg(demos, tmp_path / "cut", epochs=3, resume=True))
    assert epochs_run == [] and again == json.loads((tmp_path / "cut" / "results.json").read_text())
    assert again["timings"] == resumed["timings"]


def test_missing_demos_error_says_how_to_collect(tmp_path):
    cfg = tiny_cfg(tmp_path / "no_demos", tmp_path / "run")
    with pytest.raises(MissingDemos, match="python recipes/collect.py .*tasks=\\[reach\\]"):
        train_bc(cfg)


def test_config_validation():
    # a trained encoder over several tasks: one encoder per task in one run (tests/test_stacked_encoders.py)
    assert not BCConfig(tasks=["reach", "lever-pull"], encoder=EncoderConfig(kind="dp3")).encoder.is_frozen
    with pytest.raises(ValueError, match=r"unknown encoder.kind 'resnet'; choices: clar, clar_scratch, pointnet, dp3, state"):
        EncoderConfig(kind="resnet")
    with pytest.raises(ValueError, match=r"unknown encoder.normalize 'unit'; choices: none, lift3d"):
        EncoderConfig(kind="pointnet", normalize="unit")
    with pytest.raises(ValueError, match="kind=state has no weights"):
        EncoderConfig(kind="state", frozen=False)
    assert EncoderConfig(kind="state").is_frozen
    with pytest.raises(ValueError, match="unknown BC config fields"):
        BCConfig.from_dict({"taks": ["reach"]})
    lo, hi = wilson_interval(0, 25)
    assert lo == 0 and 0.1 < hi < 0.15  # Wilson: 0/25 -> [0, 13.3 %]
    lo, hi = wilson_interval(25, 25)
    assert hi == 1 and 0.86 < lo < 0.87


# ---------------------------------------------------------------------------------------------- augmentation
def _spy_clouds(monkeypatch) -> list[torch.Tensor]:
    """The (T, B, N, 3) clouds every training batch feeds the encoder."""
    seen: list[torch.Tensor] = []
    real = BCPolicy.encode_tasks

    def spy(self, batch):
        if keys.POINT_CLOUD in batch.keys():
            seen.append(batch.get(keys.POINT_CLOUD).detach().clone())
        return real(self, batch)

    monkeypatch.setattr(BCPolicy, "encode_tasks", spy)
    return seen


def _stored_batches(cfg, train_rows, epoch=0):
    """The stored clouds of each batch of ``epoch``, in the order train_epoch draws them."""
    n, bs = train_rows.batch_size[0], cfg.batch_size
    order = bc_mod._epoch_order(cfg, epoch, n, 1)[0]
    pc = train_rows.get(keys.POINT_CLOUD)
    return [pc[order[i * bs:(i + 1) * bs]] for i in range(n // bs)]


def _one_epoch(cfg, monkeypatch):
    cpu = torch.device("cpu")
    policy = bc_mod.build_policy(cfg)
    data, _ = bc_mod.prepare_data(cfg, policy.encoder, cpu)
    seen = _spy_clouds(monkeypatch)
    bc_mod.train_epoch(policy, torch.optim.Adam(bc_mod._param_groups(cfg, policy)), data, cfg, 0, cpu)
    monkeypatch.undo()
    return policy, data, [s[0] for s in seen]


def test_augment_is_off_by_default_and_keeps_runs_as_they_were(demos, tmp_path):
    cfg = tiny_cfg(demos, tmp_path / "off")
    assert not cfg.augment.enabled and "augment" not in cfg.identity()  # recorded only when on
    assert BCConfig(**{**cfg.to_dict(), "augment": None}).augment == cfg.augment
    data, _ = bc_mod.prepare_data(cfg, bc_mod.build_policy(cfg).encoder, torch.device("cpu"))
    assert keys.FEATURE in data[0].train.keys() and keys.POINT_CLOUD not in data[0].train.keys()  # cached features


def test_augment_changes_each_training_batch_as_specified_and_is_seeded(demos, tmp_path, monkeypatch):
    enc = EncoderConfig(kind="pointnet")
    off = tiny_cfg(demos, tmp_path / "a", encoder=enc)
    _, data, seen = _one_epoch(off, monkeypatch)
    stored = _stored_batches(off, data[0].train)
    assert len(seen) == len(stored) > 1 and all(torch.equal(a, b) for a, b in zip(seen, stored))  # off: as stored
    on = tiny_cfg(demos, tmp_path / "b", encoder=enc, augment={"jitter_rot_deg": 10.0, "jitter_trans_m": 0.02})
    assert on.identity()["augment"]["jitter_rot_deg"] == 10.0
    p1, _, seen1 = _one_epoch(on, monkeypatch)

    def dist(x):
        return (x[:, :, None] - x[:, None]).norm(dim=-1)

    for a, b in zip(seen1, stored):  # each cloud a small rigid motion of the stored one at that index
        assert not torch.equal(a, b)
        torch.testing.assert_close(dist(a), dist(b), atol=2e-5, rtol=0)
        assert float((a.mean(1) - b.mean(1)).abs().max()) <= 0.02 + 1e-5
    p2, _, seen2 = _one_epoch(on, monkeypatch)  # the same seed: the same draws and weights
    assert all(torch.equal(a, b) for a, b in zip(seen1, seen2))
    for (n, x), (_, y) in zip(p1.state_dict().items(), p2.state_dict().items()):
        assert torch.equal(x, y), n
    _, _, seen3 = _one_epoch(dataclasses.replace(on, seed=1), monkeypatch)
    assert not torch.equal(seen3[0], seen1[0])


def test_augment_with_a_frozen_encoder_encodes_augmented_clouds_per_batch(demos, tmp_path, monkeypatch):
    cfg = tiny_cfg(demos, tmp_path / "frozen", augment={"dropout": 0.25})
    assert cfg.encoder.is_frozen
    before = {k: v.clone() for k, v in bc_mod.build_policy(cfg).encoder.state_dict().items()}
    policy, data, seen = _one_epoch(cfg, monkeypatch)
    assert keys.FEATURE not in data[0].train.keys() and keys.PATCH_INDEX not in data[0].train.keys()
    for a, b in zip(seen, _stored_batches(cfg, data[0].train)):  # dropout: points of the stored cloud, some repeated
        assert not torch.equal(a, b)
        assert bool(((a[:, :, None] - b[:, None]).abs().amax(-1) == 0).any(-1).all())
    for k, v in policy.encoder.state_dict().items():
        assert torch.equal(v, before[k]), k  # frozen: unchanged weights and buffers


def test_augmented_run_records_it_and_refuses_another_on_resume(demos, tmp_path):
    run = tmp_path / "aug_run"
    train_bc(tiny_cfg(demos, run, epochs=1, augment={"dropout": 0.1}))
    ident = json.loads((run / "run.json").read_text())["identity"]
    assert ident["augment"]["dropout"] == 0.1
    with pytest.raises(ConfigMismatch, match=r"augment.dropout: stored 0.1, requested 0.2"):
        train_bc(tiny_cfg(demos, run, epochs=2, augment={"dropout": 0.2}, resume=True))
    with pytest.raises(ConfigMismatch, match="augment"):  # dropping it is a change too
        train_bc(tiny_cfg(demos, run, epochs=2, resume=True))
    with pytest.raises(ValueError, match="encoder.kind=state reads no cloud"):
        tiny_cfg(demos, run, encoder=EncoderConfig(kind="state"), augment={"dropout": 0.1})


def test_state_encoder_sees_the_goal_unless_state_goal_is_false(demos, tmp_path):
    from clar_rl.policies import StateEncoder

    s = torch.arange(39.0).reshape(1, 39)
    assert torch.equal(StateEncoder()(s), torch.cat([s[:, :18], s[:, 36:39]], -1)) and StateEncoder().out_dim == 21
    assert torch.equal(StateEncoder(goal=False)(s), s[:, :18]) and StateEncoder(goal=False).out_dim == 18
    with pytest.raises(ValueError, match="encoder.state_goal must be true or false"):
        EncoderConfig(kind="state", state_goal="yes")
    run = tmp_path / "state"
    train_bc(tiny_cfg(demos, run, epochs=1, encoder=EncoderConfig(kind="state", state_goal=False)))
    policy, run_cfg, ident = bc_mod._load_run_policy(run, which="last", cfg=None, device="cpu")
    assert policy.encoder.out_dim == 18 and run_cfg.encoder.state_goal is False and ident["encoder.state_goal"] is False
    # resuming it under the new default (with the goal) is refused, naming the field
    with pytest.raises(ConfigMismatch, match=r"encoder.state_goal: stored False, requested True"):
        train_bc(tiny_cfg(demos, run, epochs=2, encoder=EncoderConfig(kind="state"), resume=True))
    new = tmp_path / "state_goal"
    train_bc(tiny_cfg(demos, new, epochs=1, encoder=EncoderConfig(kind="state")))
    assert json.loads((new / "run.json").read_text())["identity"]["encoder.state_goal"] is True
    assert "encoder state (frozen)" in (new / "results.md").read_text()  # no weights: never "trained"
    assert bc_mod._load_run_policy(new, which="last", cfg=None, device="cpu")[0].encoder.out_dim == 21
