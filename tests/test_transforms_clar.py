"""PatchGroup and CLAREncode as TorchRL transforms."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs

from clar_rl.core import keys
from clar_rl.envs import make_metaworld_env
from clar_rl.models import CLAREncoder, CLAREncoderConfig
from clar_rl.transforms import point_cloud_transforms
from clar_rl.transforms import CLAREncode, PatchGroup
from clar_rl.transforms import CloudSpec


def _cloud(b=2, n=256, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(b, n, 3, generator=g)


def test_patch_group_patches_are_centre_relative_members_of_the_cloud():
    pts = _cloud()
    td = PatchGroup(16, 8)(TensorDict({keys.POINT_CLOUD: pts}, batch_size=[2]))
    patches, centers = td[keys.PATCHES], td[keys.PATCH_CENTERS]
    assert patches.shape == (2, 16, 8, 3) and centers.shape == (2, 16, 3)
    absolute = patches + centers.unsqueeze(-2)
    for b in range(2):
        # exact differences (torch.cdist's matmul form is off by ~1e-3 for float32 self-distances)
        d = (absolute[b].reshape(-1, 1, 3) - pts[b].unsqueeze(0)).abs().amax(-1).min(1).values
        assert d.max() < 1e-6  # every patch point is a cloud point
        # the nearest neighbour of a centre is itself: first patch point is the centre
        assert torch.allclose(patches[b, :, 0], torch.zeros(16, 3), atol=1e-7)


def test_patch_group_rejects_bad_shapes():
    with pytest.raises(ValueError, match="fewer than group_size"):
        PatchGroup(4, 64)(TensorDict({keys.POINT_CLOUD: _cloud(n=32)}, batch_size=[2]))
    with pytest.raises(ValueError, match=r"\(\*B, N, C>=3\)"):
        PatchGroup(4, 4)(TensorDict({keys.POINT_CLOUD: torch.zeros(2, 32, 2)}, batch_size=[2]))


def test_clar_encode_in_an_env_passes_check_env_specs_and_is_frozen():
    enc = CLAREncoder(CLAREncoderConfig.preset("tiny"))
    env = TransformedEnv(make_metaworld_env("reach", seed=0), point_cloud_transforms("reach", CloudSpec(cameras=("corner",), height=48, width=48, num_points=128)))
    env.append_transform(CLAREncode(enc, patch_tokens_key=keys.PATCH_TOKENS))
    check_env_specs(env)
    td = env.rollout(2)
    feat = td["next", keys.FEATURE]
    assert feat.shape == (2, enc.out_dim) and not feat.requires_grad
    assert td["next", keys.PATCH_TOKENS].shape == (2, enc.config.num_groups, enc.config.trans_dim)
    assert all(not p.requires_grad for p in enc.parameters())


def test_clar_encode_matches_the_encoder_and_trains_when_not_frozen():
    enc = CLAREncoder(CLAREncoderConfig.preset("tiny")).eval()
    pts = _cloud(n=128)
    expected = enc(pts)[0]
    t = CLAREncode(enc, frozen=False)
    out = t(TensorDict({keys.POINT_CLOUD: torch.cat([pts, torch.rand(2, 128, 3)], -1)}, batch_size=[2]))  # rgb ignored
    assert torch.allclose(out[keys.FEATURE], expected, atol=1e-6)
    out[keys.FEATURE].sum().backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in enc.parameters())


def test_clar_encode_from_checkpoint_restores_the_pretrained_encoder(tmp_path):
    from clar_rl.models import encoder_record
    from clar_rl.storage.checkpoint import save_checkpoint

    torch.manual_seed(0)
    model = torch.nn.Module()
    model.encoder = CLAREncoder(CLAREncoderConfig.preset("tiny"))
    model.head = torch.nn.Linear(4, 4)
    save_checkpoint(tmp_path / "ckpt", model=model, step=5, config={"model": {"preset": "tiny", "depth": None}},
                    manifest_extra={"encoder": encoder_record(model.encoder.config)})
    t = CLAREncode.from_checkpoint(tmp_path / "ckpt")
    for (n1, p1), (n2, p2) in zip(model.encoder.state_dict().items(), t.encoder.state_dict().items()):
        assert n1 == n2 and torch.equal(p1, p2)
    with pytest.raises(FileNotFoundError, match="no CLAR checkpoint"):
        CLAREncode.from_checkpoint(tmp_path / "missing")


def test_shipped_pretrained_checkpoint_loads_and_encodes():
    """The checkpoint pre-trained on the H100 (assets/) loads as a frozen CLAREncode; checksums of
    its encoder shards are verified on load."""
    from pathlib import Path

    ckpt = Path(__file__).resolve().parents[1] / "assets" / "checkpoints" / "clar_small_metaworld35" / "step_001002"
    t = CLAREncode.from_checkpoint(ckpt)
    assert t.encoder.config.trans_dim == 192 and t.encoder.config.depth == 6
    pts = torch.rand(2, 1024, 3) * 0.3 + torch.tensor([0.0, 0.6, 0.1])
    f = t(TensorDict({keys.POINT_CLOUD: pts}, batch_size=[2]))[keys.FEATURE]
    assert f.shape == (2, 192) and torch.isfinite(f).all()
    assert not torch.allclose(f[0], f[1])


def _bn_encoder(seed=0):
    """The small preset's structure at tiny size, with drop-path on: train mode makes features random
    and moves the PatchEmbed BatchNorm running statistics."""
    torch.manual_seed(seed)
    return CLAREncoder(CLAREncoderConfig.preset("tiny", drop_path_rate=0.5))


def test_frozen_clar_encode_stays_frozen_under_a_parent_train():
    """Compose(...).train() (what TorchRL trainers and loss modules call) must not unfreeze it:
    features stay deterministic and equal to eval features; weights and buffers do not move."""
    from torchrl.envs.transforms import Compose

    enc = _bn_encoder()
    before = {k: v.clone() for k, v in enc.state_dict().items()}
    assert any("running_mean" in k for k in before)
    td = TensorDict({keys.POINT_CLOUD: _cloud(n=128)}, batch_size=[2])
    expected = enc.eval()(td[keys.POINT_CLOUD])[0]
    chain = Compose(PatchGroup(16, 16), CLAREncode(enc))
    chain.train()
    assert chain.training and not enc.training
    a = chain(td.clone())[keys.FEATURE]
    b = chain(td.clone())[keys.FEATURE]
    torch.testing.assert_close(a, b, rtol=0, atol=0)  # no drop-path noise
    torch.testing.assert_close(a, expected, rtol=0, atol=0)  # = eval features
    for k, v in enc.state_dict().items():
        assert torch.equal(v, before[k]), k  # BatchNorm running stats untouched
    assert not any(p.requires_grad for p in enc.parameters())
    enc.train()  # even the encoder's own .train() is undone at the next call
    torch.testing.assert_close(chain(td.clone())[keys.FEATURE], expected, rtol=0, atol=0)


def test_unfrozen_clar_encode_follows_the_parent_mode():
    from torchrl.envs.transforms import Compose

    enc = _bn_encoder()
    t = CLAREncode(enc, frozen=False)
    chain = Compose(t)
    chain.train()
    assert enc.training and all(p.requires_grad for p in enc.parameters())
    chain.eval()
    assert not enc.training
    t.frozen = True  # freezing later is the same as frozen=True
    chain.train()
    assert not enc.training and not any(p.requires_grad for p in enc.parameters())


def test_clar_encode_names_its_missing_input_key():
    t = CLAREncode(preset="tiny")
    td = TensorDict({"observation": torch.zeros(2, 4)}, batch_size=[2])
    with pytest.raises(KeyError, match=r"'point_cloud'.*point_cloud_transforms.*in_key="):
        t(td)


def test_checkpoint_carries_the_encoder_config_and_loads_without_the_recipe_config(tmp_path):
    """A checkpoint written with the encoder record needs no run config at all; its weights and
    config (including non-preset fields) come back."""
    from clar_rl.models import encoder_record
    from clar_rl.storage.checkpoint import save_checkpoint

    cfg = CLAREncoderConfig.preset("tiny", feature_dim=24, input_center=(0.0, 0.6, 0.0), input_scale=2.0)
    torch.manual_seed(1)
    model = torch.nn.Module()
    model.encoder = CLAREncoder(cfg)
    ckpt = save_checkpoint(tmp_path / "ckpt", model=model, step=3, config={"unrelated": 1},
                           manifest_extra={"encoder": encoder_record(cfg)})
    t = CLAREncode.from_checkpoint(tmp_path / "ckpt", frozen=True, out_key="f")
    assert t.encoder.config == cfg and t.feature_dim == 24
    for k, v in model.encoder.state_dict().items():
        assert torch.equal(v, t.encoder.state_dict()[k]), k
    pts = _cloud(n=128)
    torch.testing.assert_close(t(TensorDict({keys.POINT_CLOUD: pts}, batch_size=[2]))["f"], model.encoder.eval()(pts)[0])
    assert CLAREncoder.from_checkpoint(ckpt).config == cfg


def test_checkpoint_without_manifest_says_so(tmp_path):
    from clar_rl.storage.checkpoint import save_checkpoint

    model = torch.nn.Module()
    model.encoder = CLAREncoder(CLAREncoderConfig.preset("tiny"))
    ckpt = save_checkpoint(tmp_path / "ckpt", model=model, step=1, config={"model": {"preset": "tiny"}})
    (ckpt / "manifest.json").unlink()
    with pytest.raises(FileNotFoundError, match=r"has no manifest\.json"):
        CLAREncode.from_checkpoint(ckpt)


def test_checkpoint_without_the_encoder_record_is_refused_as_older(tmp_path):
    """A pre-training checkpoint written before the encoder record (its encoder config only in the
    run config) is not read: the one older-artifact error, naming the manifest."""
    from clar_rl.storage.checkpoint import save_checkpoint
    from clar_rl.storage.store import OlderArtifact

    model = torch.nn.Module()
    model.encoder = CLAREncoder(CLAREncoderConfig.preset("tiny"))
    ckpt = save_checkpoint(tmp_path / "ckpt", model=model, step=1, config={"model": {"preset": "tiny"}})
    with pytest.raises(OlderArtifact, match=r"manifest\.json: written by an older clar_rl \(it records no 'encoder' "
                                            r"record\); not read: re-create it with python recipes/pretrain\.py"):
        CLAREncode.from_checkpoint(ckpt)

