"""Many trained encoders in one step (clar_rl.policies.StackedEncoder), the grouping cache, the
state encoder and Lift3D's cloud normalisation.

The reference for stacked training is the plain thing: each task's policy built alone (one encoder,
one head, the same seed) and stepped on that task's batches by the same ``train_step``. The
comparison runs in float64: parameters whose true gradient is zero (a bias right before a
BatchNorm or LayerNorm) get float rounding noise as their gradient, which Adam divides by its own
running scale and so turns into full-size steps; in float64 that noise is ~1e-16 instead of ~1e-8,
so whatever differs beyond it is a real difference.
"""

from __future__ import annotations

import copy


import numpy as np
import pytest
import torch
from tensordict import TensorDict

from clar_rl.core import keys
from clar_rl.models._encoder import DropPath
from clar_rl.ops import group_patches
from clar_rl.policies import (
    BCPolicy,
    CLARFeature,
    DP3Encoder,
    PointNetEncoder,
    StackedEncoder,
    StackedHead,
    StateEncoder,
    build_encoder,
    cached_group_index,
    normalize_cloud,
)
from clar_rl.stages.bc import BCConfig, EncoderConfig, build_policy, train_step
from clar_rl.stages.bc._training import _param_groups

TASKS = ["reach", "lever-pull", "hammer"]
#: clar: the shipped checkpoint fine-tuned with its own encoder lr; the others trained from scratch
KINDS = {
    "clar": dict(kind="clar", frozen=False, lr=1e-4),
    "clar_scratch": dict(kind="clar_scratch", preset="tiny", checkpoint=None),
    "pointnet": dict(kind="pointnet"),
    "dp3": dict(kind="dp3", normalize="lift3d"),
}


def _no_drop_path(module: torch.nn.Module) -> None:
    # drop-path draws per task under vmap and per call alone: no common stream to compare
    for m in module.modules():
        if isinstance(m, DropPath):
            m.p = 0.0


def _batch(policy: BCPolicy, g: torch.Generator, T: int, B: int = 4, N: int = 128) -> TensorDict:
    """(T, B) float64 rows, a different cloud distribution per task (cross-talk would show)."""
    shift = torch.arange(T, dtype=torch.float64).view(T, 1, 1, 1) * 0.2
    pts = torch.rand(T, B, N, 3, generator=g, dtype=torch.float64) * 0.6 - 0.3 + shift
    b = TensorDict({keys.POINT_CLOUD: pts, keys.ROBOT_STATE: torch.randn(T, B, 4, generator=g, dtype=torch.float64),
                    "action": torch.rand(T, B, 4, generator=g, dtype=torch.float64) * 2 - 1}, batch_size=[T, B])
    index = policy.encoder.group_index(pts.reshape(T * B, N, 3).float())
    for k, v in (index or {}).items():  # the cached grouping, as prepare_data stores it (int16)
        b.set(k, v.to(torch.int16).reshape(T, B, *v.shape[1:]))
    return b


@pytest.mark.parametrize("kind", list(KINDS))
def test_stacked_training_equals_one_task_runs(kind):
    enc_cfg = EncoderConfig(**KINDS[kind])
    cfg = BCConfig(tasks=TASKS, encoder=enc_cfg, hidden=[32, 32])
    stacked = build_policy(cfg)
    assert isinstance(stacked.encoder, StackedEncoder) and stacked.encoder.num_tasks == 3
    alone = []
    for t, task in enumerate(TASKS):
        one = build_policy(BCConfig(tasks=[task], encoder=enc_cfg, hidden=[32, 32]))
        assert not isinstance(one.encoder, StackedEncoder)
        # the head's init draws differ with the head count: give the one-task head slice t
        one.head.load_state_dict({k: v[t:t + 1] if v.ndim else v for k, v in stacked.head.state_dict().items()})
        alone.append(one)
    for p in [stacked, *alone]:
        _no_drop_path(p)
        p.double().train()
    enc_params = dict(stacked.encoder.net.m.named_parameters())
    enc_buffers = dict(stacked.encoder.net.m.named_buffers())
    for t, one in enumerate(alone):  # every task's encoder starts where it would start alone
        for name, p in one.encoder.named_parameters():
            assert torch.equal(enc_params[name][t], p), name
    init = {n: p.detach().clone() for n, p in enc_params.items()}
    opt = torch.optim.Adam(_param_groups(cfg, stacked))
    opts = [torch.optim.Adam(_param_groups(dataclass_one(cfg, task), one)) for task, one in zip(TASKS, alone)]
    assert [g["lr"] for g in opt.param_groups] == [1e-3, enc_cfg.lr or 1e-3]  # fine-tuning: its own encoder lr
    g = torch.Generator().manual_seed(0)
    for step in range(3):
        batch = _batch(stacked, g, len(TASKS))
        losses = train_step(stacked, opt, batch)
        for t, one in enumerate(alone):
            loss_t = train_step(one, opts[t], batch[t:t + 1])
            torch.testing.assert_close(losses[t:t + 1], loss_t, rtol=1e-10, atol=0)
            if step == 0:  # exactly the gradient the task gets alone
                for name, p in one.encoder.named_parameters():
                    torch.testing.assert_close(enc_params[name].grad[t], p.grad, rtol=1e-9, atol=1e-12, msg=name)
    for t, one in enumerate(alone):
        for name, p in one.encoder.named_parameters():
            torch.testing.assert_close(enc_params[name][t], p, rtol=0, atol=1e-8, msg=name)
        for name, b in one.encoder.named_buffers():  # BatchNorm statistics per task
            torch.testing.assert_close(enc_buffers[name][t], b, rtol=0, atol=1e-8, msg=name)
        for name, p in one.head.state_dict().items():
            if p.ndim:
                torch.testing.assert_close(stacked.head.state_dict()[name][t], p[0], rtol=0, atol=1e-8, msg=name)
    moved = [max(float((enc_params[n][t].detach() - init[n][t]).abs().max()) for n in init) for t in range(3)]
    assert min(moved) > 1e-5, moved  # the encoders were trained
    w = next(n for n in init if init[n].ndim >= 3)
    assert not torch.allclose(enc_params[w][0], enc_params[w][1])  # ... each on its own task


def dataclass_one(cfg: BCConfig, task: str) -> BCConfig:
    import dataclasses

    return dataclasses.replace(cfg, tasks=[task])


@pytest.mark.parametrize("kind", ["clar_scratch", "dp3"])
def test_stacked_eval_encodes_each_row_with_its_own_task_encoder(kind):
    torch.manual_seed(0)
    encs = [build_encoder(kind, preset="tiny").requires_grad_(True) for _ in range(3)]  # three different inits
    stacked = StackedEncoder(encs).eval()
    for e in encs:
        e.eval()
    pts = torch.rand(7, 64, 3) - 0.5
    tid = torch.tensor([2, 0, 2, 2, 0, 2, 0])  # task 1 has no rows, unequal counts, interleaved
    with torch.no_grad():
        out = stacked.forward_rows(pts, tid)
        ref = torch.cat([encs[int(t)](pts[i:i + 1]) for i, t in enumerate(tid)])
        torch.testing.assert_close(out, ref, rtol=1e-5, atol=1e-6)
        every = torch.tensor([1, 0, 2, 1, 1])
        torch.testing.assert_close(stacked.forward_rows(pts[:5], every),
                                   torch.cat([encs[int(t)](pts[i:i + 1]) for i, t in enumerate(every)]), rtol=1e-5, atol=1e-6)
        # the policy: each row acts with its own task's encoder and head
        head = StackedHead(3, stacked.out_dim + 4, (8,)).eval()
        policy = BCPolicy(stacked, head, frozen_encoder=False).eval()
        rs = torch.rand(7, 4)
        act = policy(TensorDict({keys.POINT_CLOUD: pts, keys.ROBOT_STATE: rs, keys.TASK_ID: tid}, [7])).get("action")
        for i, t in enumerate(tid.tolist()):
            hi = StackedHead(1, head.in_dim, (8,)).eval()
            hi.load_state_dict({k: v[t:t + 1] if v.ndim else v for k, v in head.state_dict().items()})
            one = BCPolicy(encs[t], hi, frozen_encoder=False).eval()
            a = one(TensorDict({keys.POINT_CLOUD: pts[i:i + 1], keys.ROBOT_STATE: rs[i:i + 1]}, [1])).get("action")
            torch.testing.assert_close(act[i:i + 1], a, rtol=1e-5, atol=1e-6)
    with pytest.raises(RuntimeError, match="eval mode"):
        stacked.train().forward_rows(pts, tid)
    with pytest.raises(ValueError, match=r"task_id must lie in \[0, 3\)"):
        stacked.eval().forward_rows(pts, tid + 1)
    with pytest.raises(ValueError, match="one architecture"):
        StackedEncoder([PointNetEncoder(), DP3Encoder()])


def test_drop_path_draws_per_task_under_vmap():
    enc = build_encoder("clar_scratch", preset="tiny")
    for m in enc.modules():
        if isinstance(m, DropPath):
            m.p = 0.5
    stacked = StackedEncoder([enc, enc]).train()
    pts = (torch.rand(1, 4, 64, 3) - 0.5).expand(2, -1, -1, -1)  # same weights, same clouds
    out = stacked(*stacked.prepare(pts))
    assert not torch.allclose(out[0], out[1])
    assert torch.equal(stacked.eval()(*stacked.prepare(pts))[0], stacked(*stacked.prepare(pts))[1])


@pytest.mark.parametrize("normalize", ["none", "lift3d"])
def test_grouping_cache_gives_the_features_of_grouping_on_the_fly(tmp_path, normalize):
    torch.manual_seed(0)
    enc = build_encoder("clar_scratch", preset="tiny", normalize=normalize).eval()
    pts = torch.rand(6, 128, 3) - 0.5
    index = cached_group_index(enc, pts, tmp_path, {"task": "x"}, torch.device("cpu"), batch=4)
    assert {v.dtype for v in index.values()} == {torch.int16}  # 128 points: a quarter of a float32 cloud
    assert len(list(tmp_path.glob("*/manifest.json"))) == 1  # one clar_rl.storage.store.FeatureCache entry
    again = cached_group_index(enc, pts, tmp_path, {"task": "x"}, torch.device("cpu"))  # read from the file
    assert all(torch.equal(index[k], again[k]) for k in index)
    with torch.no_grad():
        assert torch.equal(enc.forward_prepared(*enc.prepare(pts, index)), enc(pts))
        if normalize == "none":  # the encoder's own full pass (FPS + KNN inside) gives the same feature
            assert torch.equal(enc(pts), enc.encoder(pts)[0])
    # the indices rebuild group_patches' patches bit for bit
    cloud = normalize_cloud(pts, normalize)
    c = enc.encoder.config
    _, patches, _ = group_patches(cloud, c.num_groups, c.group_size)
    assert torch.equal(enc.prepare(pts, index)[0], patches * c.input_scale)
    other = cached_group_index(enc, pts, tmp_path, {"task": "y"}, torch.device("cpu"))
    assert all(torch.equal(index[k], other[k]) for k in index) and len(list(tmp_path.glob("*/manifest.json"))) == 2
    assert cached_group_index(PointNetEncoder(), pts, tmp_path, {}, torch.device("cpu")) is None  # nothing to cache


def test_lift3d_normalisation():
    pts = torch.rand(2, 50, 3, dtype=torch.float64) * torch.tensor([0.3, 0.8, 0.2], dtype=torch.float64) + 0.4
    got = normalize_cloud(pts, "lift3d")
    for b in range(2):  # Lift3D / PointNet's pc_normalize, in numpy
        pc = pts[b].numpy()
        pc = pc - pc.mean(axis=0)
        pc = pc / np.max(np.sqrt(np.sum(pc ** 2, axis=1)))
        np.testing.assert_allclose(got[b].numpy(), pc, rtol=1e-12, atol=1e-12)
    assert torch.equal(normalize_cloud(pts, "none"), pts)
    enc = PointNetEncoder(normalize="lift3d").double()
    moved = pts * 2.5 + torch.tensor([0.1, -0.7, 0.3], dtype=torch.float64)  # where and how big: discarded
    torch.testing.assert_close(enc(moved), enc(pts))
    assert not torch.allclose(PointNetEncoder().double()(moved), PointNetEncoder().double()(pts))
    with pytest.raises(ValueError, match="choices: none, lift3d"):
        normalize_cloud(pts, "sphere")
    with pytest.raises(ValueError, match="normalize must be 'none'"):
        build_encoder("state", normalize="lift3d")


def test_state_encoder_reads_the_current_hand_gripper_and_object_poses():
    state = torch.arange(2 * 39, dtype=torch.float32).reshape(2, 39)
    enc = build_encoder("state")
    assert isinstance(enc, StateEncoder) and enc.in_key == keys.STATE and enc.out_dim == 21
    # the current frame (0:18) and the goal (36:39), not the previous frame (18:36)
    assert torch.equal(enc(state), torch.cat([state[:, :18], state[:, 36:39]], -1))
    no_goal = build_encoder("state", state_goal=False)
    assert no_goal.out_dim == 18 and torch.equal(no_goal(state), state[:, :18])
    assert not list(enc.parameters())
    with pytest.raises(ValueError, match="39-D 'state'"):
        enc(torch.zeros(2, 18))
    policy = BCPolicy(enc, StackedHead(1, 21 + 4, (8,))).eval()
    assert policy.in_keys == [keys.STATE, keys.ROBOT_STATE]
    td = policy(TensorDict({keys.STATE: state, keys.ROBOT_STATE: torch.zeros(2, 4)}, [2]))
    assert td.get("action").shape == (2, 4)


def test_stacked_attention_is_batched_by_vmap_and_matches_the_fused_kernel():
    """The stacked copy runs attention as plain matmuls (the fused kernels fail under vmap on CUDA
    and have no batching rule on the CPU, where torch fell back to a loop over tasks with a
    warning); the same maths as the fused kernel."""
    import warnings

    from clar_rl.models import Attention

    torch.manual_seed(0)
    encs = [build_encoder("clar_scratch", preset="tiny") for _ in range(2)]
    stacked = StackedEncoder(encs).eval()
    assert [m.fused for m in stacked.modules() if isinstance(m, Attention)] and \
        not any(m.fused for m in stacked.modules() if isinstance(m, Attention))
    pts = torch.rand(2, 3, 128, 3) - 0.5
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no "performance drop ... batching rule" fallback
        out = stacked(*stacked.prepare(pts))
    for t in range(2):
        torch.testing.assert_close(out[t], encs[t].eval()(pts[t]), rtol=1e-5, atol=1e-5)
    attn = Attention(32, 4)
    x = torch.randn(5, 7, 32)
    fused = attn(x)
    attn.fused = False
    torch.testing.assert_close(attn(x), fused, rtol=1e-5, atol=1e-6)


def test_compiled_stacked_step_equals_the_eager_one():
    """``compile_forward`` (``bc.compile``) traces the vmapped training call (eager backend here: the
    trace, not a code generator); outputs and gradients equal the eager step's, and the evaluation's
    ``forward_rows`` stays eager."""
    cfg = BCConfig(tasks=TASKS[:2], encoder=EncoderConfig(**KINDS["clar_scratch"]), run_dir="x")
    grads, outs = {}, {}
    for compiled in (False, True):
        torch.manual_seed(0)
        policy = build_policy(cfg).double().train()
        _no_drop_path(policy)
        if compiled:
            policy.encoder.compile_forward(backend="eager")
        batch = _batch(policy, torch.Generator().manual_seed(1), T=2)
        prepared = policy.encoder.prepare(batch[keys.POINT_CLOUD])
        out = policy.encoder(*prepared)
        out.square().sum().backward()
        outs[compiled] = out.detach()
        grads[compiled] = {n: p.grad.clone() for n, p in policy.encoder.named_parameters() if p.grad is not None}
        assert (policy.encoder._compiled_run is not None) is compiled
        if compiled:  # a deep copy (the EMA model, the selected heads) runs its own weights, compiled too
            twin = copy.deepcopy(policy.encoder)
            with torch.no_grad():
                for p in twin.parameters():
                    p.mul_(0.5)
            assert not torch.allclose(twin(*prepared), out.detach())
    torch.testing.assert_close(outs[True], outs[False], rtol=1e-10, atol=1e-12)
    assert grads[True].keys() == grads[False].keys() and grads[True]
    for n in grads[False]:
        torch.testing.assert_close(grads[True][n], grads[False][n], rtol=1e-9, atol=1e-12, msg=n)


def test_bc_compile_is_refused_where_it_cannot_act_and_is_not_recorded():
    scratch = dict(tasks=TASKS[:2], encoder=EncoderConfig(**KINDS["clar_scratch"]), run_dir="x")
    assert BCConfig(**scratch, compile=True).compile is True
    assert "compile" not in BCConfig(**scratch, compile=True).identity()  # speed only
    refused = {
        "pointnet": dict(scratch, encoder=EncoderConfig(**KINDS["pointnet"])),
        "frozen clar": dict(scratch, encoder=EncoderConfig(kind="clar")),
        "one task": dict(scratch, tasks=TASKS[:1]),
    }
    for what, fields in refused.items():
        with pytest.raises(ValueError, match=r"compile=true .*encoder.kind in \['clar', 'clar_scratch'\]"):
            BCConfig(**fields, compile=True)
    with pytest.raises(ValueError, match="compile"):
        BCConfig(**scratch, compile="yes")
