"""The pre-training proxy (clar_rl.experiments.pretrain_proxy): end to end at tiny size (pre-training,
probe, three BC rows), resumed from its outputs, a given checkpoint scored without pre-training,
the random-init checkpoint equal to the probe's encoder, the readouts, and configs refused naming
the field."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[1]
SHIPPED = REPO / "assets" / "checkpoints" / "clar_small_metaworld35" / "step_001002"


def _cfg(out: Path, *overrides: str):
    from hydra import compose, initialize_config_dir

    sys.path.insert(0, str(REPO / "recipes" / "experiments"))
    import pretrain_proxy as recipe  # recipes/experiments/pretrain_proxy.py

    with initialize_config_dir(str(REPO / "recipes" / "config"), version_base=None):
        cfg = compose("pretrain_proxy_tiny", overrides=[f"out_dir={out}", *overrides])
    return recipe, cfg


def test_proxy_end_to_end_then_resumed_and_a_given_checkpoint(tmp_path, monkeypatch):
    from clar_rl.models import CLAREncoder
    from clar_rl.stages.probe import probe_encoders

    out = tmp_path / "proxy"
    recipe, cfg = _cfg(out)
    res = recipe.main(cfg)
    vdir = out / "variants" / "default"
    # pre-trained at the configured size, on the proxy's own data set
    assert Path(res["checkpoint"]).name == "step_000003"
    assert (out / "pretrain_data" / "manifest.json").exists()
    # the table: the four rows, probe errors of every position target, BC per task and pooled
    md = (vdir / "proxy.md").read_text()
    assert md == res["table"]
    for row in ("pre-trained (frozen)", "random init (frozen)", "train mean", "state (ceiling)"):
        assert f"| {row} |" in md
    for col in ("hand cm", "object cm", "goal cm", "reach best / final %", "handle-press best / final %"):
        assert col in md
    saved = json.loads((vdir / "proxy.json").read_text())
    assert set(saved["bc"]) == {"pretrained", "random", "state"}
    for row in saved["bc"].values():  # every row evaluated on the same number of rollouts
        assert row["best"]["rollouts"] == row["final"]["rollouts"] == 2 * 2
    for target in ("hand", "object", "goal"):
        for row in ("checkpoint", "random", "mean"):
            assert saved["probe"]["reach"][row]["test"][target] > 0
    # BC's random row loads exactly the probe's random-init encoder
    random = CLAREncoder.from_checkpoint(res["random_checkpoint"])
    ref = probe_encoders(res["checkpoint"], seed=0)["random"].encoder
    assert all(torch.equal(a, b) for a, b in zip(random.state_dict().values(), ref.state_dict().values()))
    bc_random = json.loads((out / "bc" / Path(res["random_checkpoint"]).name / "head" / "run.json").read_text())
    assert bc_random["identity"]["encoder.checkpoint"] == res["random_checkpoint"]
    # every BC row used the same evaluation seeds
    seeds = {r: json.loads(Path(p, "results.json").read_text())["tasks"]["reach"]["eval_seeds"]
             for r, p in (("pre", vdir / "bc"), ("state", out / "bc" / "state"))}
    assert seeds["pre"] == seeds["state"]
    # the evaluation horizons come from the demos' slowest expert, are recorded in each run and printed
    assert set(res["eval_task_steps"]) == {"reach", "handle-press"}
    for t, h in res["eval_task_steps"].items():
        e = res["expert_steps"][t]
        assert h == (10 if e["never"] or e["max"] < 0 else min(10, -(-3 * (e["max"] + 1) // 2)))
        assert bc_random["identity"]["eval_task_steps"][t] == h
    assert bc_random["identity"]["frame_stride"] == 2 and bc_random["identity"]["frames_after_success"] == 10
    assert "evaluation horizon per task" in md and "BC stage seconds" in md and "eval_s" in md

    # a rerun trains nothing: pre-training, features and BC runs are read back
    import clar_rl.stages.bc._training as bc
    import clar_rl.stages.pretrain._run as pretrain_run

    def boom(*a, **k):
        raise AssertionError("recomputed although complete")

    monkeypatch.setattr(pretrain_run, "run", boom)
    monkeypatch.setattr(bc, "_train", boom)
    again = recipe.main(cfg)
    assert json.loads(json.dumps(again["bc"])) == json.loads(json.dumps(res["bc"]))
    assert again["probe"] == res["probe"]
    monkeypatch.undo()

    # a given checkpoint is scored without pre-training; the shared rows (state, demos) are reused
    _, cfg2 = _cfg(out, "name=shipped", f"checkpoint={SHIPPED}", "~data", "~pretrain", "rows=[pretrained]")
    monkeypatch.setattr(pretrain_run, "run", boom)
    res2 = recipe.main(cfg2)
    assert res2["checkpoint"] == str(SHIPPED) and set(res2["bc"]) == {"pretrained"}
    assert "pretrain_s" not in res2["timings"]
    # the same name for another checkpoint is refused, naming the field
    _, cfg3 = _cfg(out, "name=shipped", f"checkpoint={res['checkpoint']}", "~data", "~pretrain", "rows=[pretrained]")
    with pytest.raises(ValueError, match=r"variant 'shipped' .* other checkpoint"):
        recipe.main(cfg3)


def test_readouts_shapes_and_values():
    from clar_rl.models import CLAREncoder, CLAREncoderConfig
    from clar_rl.policies import CLARFeature, build_encoder
    from clar_rl.policies import clar_readout

    torch.manual_seed(0)
    enc = CLAREncoder(CLAREncoderConfig.preset("tiny")).eval()
    D = enc.config.trans_dim
    tokens, centers = torch.randn(2, 16, D), torch.randn(2, 16, 3)
    assert torch.equal(clar_readout(enc, tokens, centers, "head"), enc.pool(tokens))
    mm = clar_readout(enc, tokens, centers, "maxmean")
    assert torch.equal(mm, torch.cat([tokens.amax(1), tokens.mean(1)], -1))
    m = clar_readout(enc, tokens, centers, "moments")
    assert m.shape == (2, 4 * D)
    # the first moments: channel d's token-weighted mean of the patch centres, (d, xyz) row-major
    d = 5
    ref = (tokens[0, :, d, None] * centers[0]).mean(0)
    assert torch.allclose(m[0, D + 3 * d: D + 3 * d + 3], ref, atol=1e-6)
    # the keypoints: channel d's softmax over the patches, the centres averaged with it; a channel
    # firing at one patch only points at that patch's centre
    k = clar_readout(enc, tokens, centers, "keypoints")
    ref = (torch.softmax(tokens[1, :, d], 0)[:, None] * centers[1]).sum(0)
    assert k.shape == (2, 4 * D) and torch.allclose(k[1, D + 3 * d: D + 3 * d + 3], ref, atol=1e-6)
    peaked = torch.zeros(1, 16, D)
    peaked[0, 7, d] = 50.0
    assert torch.allclose(clar_readout(enc, peaked, centers[:1], "keypoints")[0, D + 3 * d: D + 3 * d + 3], centers[0, 7],
                          atol=1e-4)
    points = torch.rand(3, 64, 3)
    for readout, dim in (("head", enc.out_dim), ("maxmean", 2 * D), ("max", D), ("mean", D), ("moments", 4 * D),
                         ("keypoints", 4 * D)):
        f = CLARFeature(enc, readout=readout)
        assert f.out_dim == dim and f(points).shape == (3, dim)
    with pytest.raises(ValueError, match=r"unknown CLAR readout 'cls'; choices: head, maxmean"):
        CLARFeature(enc, readout="cls")
    with pytest.raises(ValueError, match=r"readout 'mean' is a CLAR option; encoder kind 'pointnet'"):
        build_encoder("pointnet", readout="mean")


def test_bc_config_readout_is_checked_and_part_of_the_identity():
    from clar_rl.stages.bc import BCConfig

    with pytest.raises(ValueError, match=r"unknown encoder.readout 'cls'; choices: head, maxmean, max, mean, moments"):
        BCConfig(encoder={"kind": "clar", "readout": "cls"})
    with pytest.raises(ValueError, match=r"encoder.readout='mean' reads CLAR tokens: it needs encoder.kind clar"):
        BCConfig(encoder={"kind": "state", "checkpoint": None, "readout": "mean"})
    assert "encoder.readout" not in BCConfig().identity()  # runs made before the option keep their identity
    assert BCConfig(encoder={"kind": "clar", "readout": "moments"}).identity()["encoder.readout"] == "moments"


def test_proxy_config_names_the_bad_field(tmp_path):
    from clar_rl.experiments.pretrain_proxy import ProxyConfig

    with pytest.raises(ValueError, match=r"rows must be a list of \['pretrained', 'random', 'state'\] \(empty: the probe only\)"):
        ProxyConfig(out_dir=str(tmp_path), rows=["best"])
    with pytest.raises(ValueError, match=r"bc.encoder is set by the proxy"):
        ProxyConfig(out_dir=str(tmp_path), bc={"encoder": {"kind": "dp3"}})
    with pytest.raises(ValueError, match=r"checkpoint is given, so nothing is pre-trained: drop the pretrain"):
        ProxyConfig(out_dir=str(tmp_path), checkpoint=str(SHIPPED), pretrain={"optim": {"total_steps": 5}})
    with pytest.raises(ValueError, match=r"unknown pre-training config fields \['optim.steps'\]"):
        ProxyConfig(out_dir=str(tmp_path), pretrain={"optim": {"steps": 5}})
    with pytest.raises(FileNotFoundError, match=r"checkpoint: no CLAR checkpoint"):
        ProxyConfig(out_dir=str(tmp_path), checkpoint=str(tmp_path / "none"))
    with pytest.raises(ValueError, match=r"unknown proxy config fields \['probe.stride'\]"):
        ProxyConfig(out_dir=str(tmp_path), checkpoint=str(SHIPPED), probe={"stride": 2})


def test_layout_loss_is_the_chamfer_of_the_global_features_decoding_and_reaches_the_pooled_feature():
    from tensordict import TensorDict

    from clar_rl.core import keys
    from clar_rl.models import CLARPretrainConfig, CLARPretrainer, CLAREncoderConfig
    from clar_rl.ops import chamfer_l2

    torch.manual_seed(0)
    cfg = CLARPretrainConfig(use_global=False, use_local=False, layout_weight=2.0, layout_points=8)
    pre = CLARPretrainer(cfg, CLAREncoderConfig.preset("tiny")).train()
    g = torch.Generator().manual_seed(0)
    batch = TensorDict({keys.POINT_CLOUD: torch.rand(3, 128, 3, generator=g)}, [3])
    out = pre(batch, generator=torch.Generator().manual_seed(1))
    # the loss is the Chamfer distance of the head's points to the cloud's patch centres
    enc = pre.encoder.eval()
    pre.eval()
    out_eval = pre(batch, generator=torch.Generator().manual_seed(1))
    centers, patches, net = enc.group(batch[keys.POINT_CLOUD])
    pred = pre.layout_head(enc.pool(enc.encode(enc.embed(patches), net)))
    assert pred.shape == (3, 8, 3)
    torch.testing.assert_close(out_eval["loss_layout"], chamfer_l2(pred, net).mean())
    torch.testing.assert_close(out_eval["loss"], 1.5 * out_eval["loss_mae"] + 2.0 * out_eval["loss_layout"])
    # it trains the pooled feature's linear layer, which the MAE loss alone never reaches
    pre.train()
    out["loss_layout"].backward()
    assert pre.encoder.head.weight.grad is not None and (pre.encoder.head.weight.grad != 0).any()
    pre.zero_grad(set_to_none=True)
    pre(batch, generator=torch.Generator().manual_seed(1))["loss_mae"].backward()
    assert pre.encoder.head.weight.grad is None
    # off by default: no head, no loss key (earlier checkpoints and loss logs unchanged)
    plain = CLARPretrainer(CLARPretrainConfig(use_global=False, use_local=False), CLAREncoderConfig.preset("tiny"))
    assert plain.layout_head is None and "loss_layout" not in plain(batch).keys()
    with pytest.raises(ValueError, match=r"layout_weight must be a finite number >= 0"):
        CLARPretrainConfig(layout_weight=-1.0)


def test_frame_mask_keeps_every_kth_frame_up_to_the_first_success_plus_margin():
    from clar_rl.stages.bc import frame_mask

    success = torch.zeros(3, 10, dtype=torch.bool)
    success[0, 4:] = True  # first success at 4
    success[1, 8] = True   # at 8
    keep = frame_mask(success, stride=2, after_success=2)
    assert keep[0].nonzero().squeeze(1).tolist() == [0, 2, 4, 6]
    assert keep[1].nonzero().squeeze(1).tolist() == [0, 2, 4, 6, 8]
    assert keep[2].nonzero().squeeze(1).tolist() == [0, 2, 4, 6, 8]  # never succeeds: every 2nd frame
    assert frame_mask(success) is None
    assert frame_mask(success, after_success=0)[0].tolist() == [True] * 5 + [False] * 5


def test_rollout_skipping_finished_slots_gives_the_full_batchs_outcome_and_a_state_pool_renders_nothing():
    from clar_rl.core import keys
    from clar_rl.envs.backend import Backend
    from clar_rl.rollout import TaskPool, eval_seeds
    from clar_rl.transforms import CloudSpec

    def policy(td):  # reads the cloud and the state, row by row: to the goal, nudged by the cloud
        st, rs, pc = td.get(keys.STATE), td.get(keys.ROBOT_STATE), td.get(keys.POINT_CLOUD)
        a = torch.tanh((st[:, 36:39] - rs[:, :3]) * 10) + 0.05 * torch.tanh(pc.mean(1) * 10)
        td.set("action", torch.cat([a, torch.ones(len(rs), 1)], -1).clamp(-1, 1).float())
        return td

    tasks = ["reach"] * 3 + ["handle-press"] * 2
    seeds = eval_seeds("reach", 3) + eval_seeds("handle-press", 2)
    small = CloudSpec(height=32, width=32, num_points=128)
    with TaskPool(tasks, cloud=small, max_steps=40, device="cpu", backend=Backend("cpu")) as pool:
        # every slot to its horizon; finished slots no longer stepped; nor rendered nor given to the policy
        runs = [pool.rollout(policy, seeds, 40, slot_steps=[40, 40, 40, 20, 20], skip_finished=skip,
                             stop_when_all_succeeded=stop) for stop, skip in ((False, False), (True, False), (False, True))]
        with pytest.raises(ValueError, match=r"slot_steps must give every slot \(5\) a horizon in \[1, 40\]"):
            pool.rollout(policy, seeds, 40, slot_steps=[41] * 5)
        with pytest.raises(ValueError, match=r"skip_finished .* takes neither record nor on_step"):
            pool.rollout(policy, seeds, 40, skip_finished=True, record=["action"])
    assert runs[0].success.any()  # the check means something: some slots succeed, some do not
    for run in runs[1:]:
        assert torch.equal(runs[0].success, run.success) and torch.equal(runs[0].first_success, run.first_success)
    assert runs[0].steps == 40 and runs[2].steps <= runs[1].steps
    assert bool((runs[0].first_success[3:] < 20).all() | (runs[0].first_success[3:] == -1).all())
    with TaskPool(["reach"], cloud=small, max_steps=5, device="cpu", backend=Backend("cpu"), render=False) as pool:
        obs = pool.reset(eval_seeds("reach", 1))
        assert keys.POINT_CLOUD not in obs.keys() and obs.get(keys.STATE).shape == (1, 39)


def test_bc_config_frames_and_horizons_are_checked_and_part_of_the_identity():
    from clar_rl.stages.bc import BCConfig

    base = BCConfig(tasks=["reach", "handle-press"])
    for k in ("eval_task_steps", "frame_stride", "frames_after_success"):
        assert k not in base.identity()  # runs made before the options keep their identity
    c = BCConfig(tasks=["reach", "handle-press"], eval_task_steps={"reach": 50}, frame_stride=2, frames_after_success=0,
                 eval_skip_finished=True)
    assert c.identity()["eval_task_steps"] == {"reach": 50} and c.identity()["frame_stride"] == 2
    assert c.identity()["frames_after_success"] == 0 and "eval_skip_finished" not in c.identity()  # speed only
    with pytest.raises(ValueError, match=r"eval_task_steps names tasks \['assembly'\]"):
        BCConfig(tasks=["reach"], eval_task_steps={"assembly": 50})
    with pytest.raises(ValueError, match=r"eval_task_steps.reach must be an integer in \[1, 100\]"):
        BCConfig(tasks=["reach"], eval_steps=100, eval_task_steps={"reach": 150})
    with pytest.raises(ValueError, match=r"frame_stride must be an integer >= 1"):
        BCConfig(frame_stride=0)
