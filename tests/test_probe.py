"""The linear probe: ridge against numpy's lstsq, exact linear maps, episode splits, bad input,
and the recipe end to end on tiny demos with the shipped checkpoint."""

from __future__ import annotations

import csv
import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from clar_rl.stages.probe import episode_split, fit_ridge, linear_probe, position_rmse, probe_encoders, probe_targets

REPO = Path(__file__).resolve().parents[1]
CHECKPOINT = REPO / "assets" / "checkpoints" / "clar_small_metaworld35" / "step_001002"


def _episodes(num_episodes: int, frames: int) -> torch.Tensor:
    """Per-frame episode ids, episodes interleaved (as a shuffled or strided store could give them)."""
    return torch.arange(num_episodes).repeat(frames)


def test_ridge_equals_lstsq_on_the_augmented_system():
    g = np.random.default_rng(0)
    n, d, k, alpha = 40, 6, 3, 0.37
    x = g.normal(size=(n, d)) * np.array([1, 2, 3, 0.5, 1, 4]) + 5.0
    y = g.normal(size=(n, k))
    # mean_i ||x_i W + b - y_i||^2 + alpha ||W||^2  ==  ||A [W; b] - B||^2 / n  with the
    # penalty rows sqrt(n alpha) I on W only (the bias column is unpenalised)
    a = np.block([[x, np.ones((n, 1))], [math.sqrt(n * alpha) * np.eye(d), np.zeros((d, 1))]])
    b = np.vstack([y, np.zeros((d, k))])
    ref, *_ = np.linalg.lstsq(a, b, rcond=None)
    fit = fit_ridge(torch.from_numpy(x), torch.from_numpy(y), alpha)
    np.testing.assert_allclose(fit.weight.numpy(), ref[:d], rtol=0, atol=1e-10)
    np.testing.assert_allclose(fit.bias.numpy(), ref[d], rtol=0, atol=1e-10)
    # one call for a grid gives each alpha's own fit
    fits = fit_ridge(torch.from_numpy(x), torch.from_numpy(y), [1e-3, alpha])
    np.testing.assert_allclose(fits[1].weight.numpy(), ref[:d], rtol=0, atol=1e-10)
    assert not np.allclose(fits[0].weight.numpy(), ref[:d])


def test_probe_recovers_an_exactly_linear_map_and_beats_the_mean():
    g = torch.Generator().manual_seed(1)
    episode = _episodes(8, 20)
    feats = torch.randn(episode.numel(), 16, generator=g) * 3 + 1
    w = torch.randn(16, 3, generator=g, dtype=torch.float64) * 0.05
    targets = {"hand": feats.double() @ w + torch.tensor([0.0, 0.6, 0.2], dtype=torch.float64),
               "object": feats.double() @ w.flip(1) - 0.1}
    r = linear_probe(feats, targets, episode, num_val=2, num_test=2, alphas=[1e-10, 1e-2, 1.0])
    assert r["test"]["hand"] < 1e-6 and r["test"]["object"] < 1e-6 and r["test"]["overall"] < 1e-6
    assert r["alpha"] == {"hand": 1e-10, "object": 1e-10}  # the least penalty fits an exact map best
    mean = linear_probe(None, targets, episode, num_val=2, num_test=2)
    assert mean["test"]["hand"] > 0.1
    # the mean baseline is the train episodes' mean, scored on the test episodes
    split = episode_split(episode, 2, 2)
    ref = position_rmse(targets["hand"][split["train"]].mean(0).expand(len(split["test"]), 3), targets["hand"][split["test"]])
    assert mean["test"]["hand"] == pytest.approx(ref, rel=1e-12)
    assert r["episodes"] == {"train": 4, "val": 2, "test": 2} and r["frames"] == {"train": 80, "val": 40, "test": 40}


def test_overall_rmse_is_over_both_targets():
    episode = _episodes(4, 5)
    y = {"hand": torch.zeros(20, 3), "object": torch.zeros(20, 3)}
    y["hand"][episode == 3] = torch.tensor([0.3, 0.0, 0.4])  # the test episode: hand 0.5 m away, object 0 m
    r = linear_probe(None, y, episode, num_val=1, num_test=1)
    assert r["test"]["hand"] == pytest.approx(0.5) and r["test"]["object"] == 0.0
    assert r["test"]["overall"] == pytest.approx(math.sqrt(0.25 / 2))


def test_episode_split_never_shares_an_episode():
    episode = _episodes(7, 9)[torch.randperm(63, generator=torch.Generator().manual_seed(0))]
    split = episode_split(episode, 2, 3)
    sets = {k: set(episode[v].tolist()) for k, v in split.items()}
    assert sets == {"train": {0, 1}, "val": {2, 3}, "test": {4, 5, 6}}
    frames = torch.cat(list(split.values()))
    assert sorted(frames.tolist()) == list(range(63))  # every frame once, whole episodes only
    for k, v in split.items():
        assert (torch.isin(episode, torch.tensor(sorted(sets[k])))).sum() == v.numel()


def test_bad_input_is_refused_naming_the_problem():
    episode = _episodes(4, 5)
    feats = torch.randn(20, 4)
    ok = {"hand": torch.randn(20, 3), "object": torch.randn(20, 3)}
    with pytest.raises(ValueError, match=r"target 'object' has shape \(19, 3\)"):
        linear_probe(feats, {**ok, "object": torch.randn(19, 3)}, episode, num_val=1, num_test=1)
    with pytest.raises(ValueError, match=r"episode has shape \(21,\)"):
        linear_probe(feats, ok, _episodes(3, 7), num_val=1, num_test=1)
    with pytest.raises(ValueError, match=r"at least num_val \+ num_test \+ 1 = 5 episodes.*got 4"):
        linear_probe(feats, ok, episode, num_val=2, num_test=2)
    with pytest.raises(ValueError, match=r"num_test must be an integer >= 1"):
        episode_split(episode, 1, 0)
    with pytest.raises(ValueError, match=r"alphas must be a non-empty list of positive"):
        linear_probe(feats, ok, episode, num_val=1, num_test=1, alphas=[0.0])
    with pytest.raises(ValueError, match=r"non-finite"):
        linear_probe(torch.full((20, 4), float("nan")), ok, episode, num_val=1, num_test=1)
    with pytest.raises(ValueError, match=r"39-D 'state'"):
        probe_targets(torch.zeros(5, 18))


def test_probe_config_names_the_bad_field(tmp_path):
    from clar_rl.stages.probe import ProbeConfig

    with pytest.raises(ValueError, match=r"num_test must be an integer >= 1"):
        ProbeConfig(tasks=["reach"], checkpoint=str(CHECKPOINT), num_test=0)
    with pytest.raises(ValueError, match=r"episodes must be an integer >= 11"):
        ProbeConfig(tasks=["reach"], checkpoint=str(CHECKPOINT), episodes=10)
    with pytest.raises(FileNotFoundError, match=r"checkpoint: no CLAR checkpoint"):
        ProbeConfig(tasks=["reach"], checkpoint=str(tmp_path / "none"))
    with pytest.raises(ValueError, match=r"tasks is empty"):
        ProbeConfig(tasks=[], checkpoint=str(CHECKPOINT))


def test_targets_are_the_hand_object_goal_and_object_quaternion_columns_of_the_state():
    state = torch.arange(2 * 39, dtype=torch.float32).reshape(2, 39)
    t = probe_targets(state)
    assert t["hand"].tolist() == [[0, 1, 2], [39, 40, 41]]
    assert t["object"].tolist() == [[4, 5, 6], [43, 44, 45]]
    assert t["goal"].tolist() == [[36, 37, 38], [75, 76, 77]]
    assert "object_rot" not in t  # columns 7:11 are not unit quaternions here (MetaWorld writes zeros for some tasks)
    state[:, 7:11] = torch.tensor([0.0, 0.6, 0.0, 0.8])
    torch.testing.assert_close(probe_targets(state)["object_rot"], torch.tensor([[0.0, 0.6, 0.0, 0.8]] * 2, dtype=torch.float64))


def test_rotation_error_is_the_angle_between_quaternions_whatever_their_sign_and_length():
    from clar_rl.stages.probe import rotation_rms_deg

    half = math.radians(10.0) / 2
    q = torch.tensor([[math.cos(half), 0.0, 0.0, math.sin(half)]], dtype=torch.float64)  # 10 degrees about z
    ident = torch.tensor([[1.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
    assert rotation_rms_deg(ident, q) == pytest.approx(10.0)
    assert rotation_rms_deg(-3.0 * ident, q) == pytest.approx(10.0)  # -q is the same rotation; length is ignored
    assert rotation_rms_deg(torch.cat([q, ident]), torch.cat([ident, ident])) == pytest.approx(math.sqrt(50.0))


def test_probe_scores_an_orientation_in_degrees_and_keeps_it_out_of_the_overall_position_error():
    g = torch.Generator().manual_seed(3)
    episode = _episodes(8, 20)
    angle = torch.rand(episode.numel(), generator=g, dtype=torch.float64) * 0.6
    quat = torch.stack([torch.cos(angle / 2), 0 * angle, 0 * angle, torch.sin(angle / 2)], -1)
    quat[::2] *= -1  # mixed signs: the probe aligns them to the train mean first
    feats = torch.stack([torch.cos(angle / 2), torch.sin(angle / 2)], -1).float()
    hand = torch.randn(episode.numel(), 3, generator=g, dtype=torch.float64)
    r = linear_probe(feats, {"hand": hand, "object_rot": quat}, episode, num_val=2, num_test=2, alphas=[1e-10])
    assert r["test"]["object_rot"] < 1e-2  # degrees: an exact linear map of the aligned quaternion
    assert r["test"]["overall"] == pytest.approx(r["test"]["hand"])
    mean = linear_probe(None, {"hand": hand, "object_rot": quat}, episode, num_val=2, num_test=2)
    assert 5.0 < mean["test"]["object_rot"] < 20.0  # angles spread over 0-34 degrees around the mean


def test_random_encoder_has_the_checkpoints_architecture_and_not_its_weights():
    enc = probe_encoders(str(CHECKPOINT), seed=0)
    trained, random = enc["checkpoint"], enc["random"]
    assert random.encoder.config == trained.encoder.config
    sd_t, sd_r = trained.state_dict(), random.state_dict()
    assert sd_t.keys() == sd_r.keys() and all(sd_t[k].shape == sd_r[k].shape for k in sd_t)
    assert not torch.equal(sd_t["encoder.head.weight"], sd_r["encoder.head.weight"])
    again = probe_encoders(str(CHECKPOINT), seed=0)["random"].state_dict()
    assert all(torch.equal(sd_r[k], again[k]) for k in sd_r)  # seeded


def test_recipe_end_to_end_on_tiny_demos(tmp_path, monkeypatch):
    from hydra import compose, initialize_config_dir

    from clar_rl.data.demos import load_demos

    sys.path.insert(0, str(REPO / "recipes" / "experiments"))
    import probe as recipe  # recipes/experiments/probe.py

    demos, out = tmp_path / "demos", tmp_path / "out"
    with initialize_config_dir(str(REPO / "recipes" / "config"), version_base=None):
        cfg = compose("probe_tiny", overrides=[f"demos={demos}", f"out_dir={out}", f"checkpoint={CHECKPOINT}"])
    res = recipe.main(cfg)
    rows = list(csv.DictReader(open(out / "probe.csv")))
    assert [r["task"] for r in rows] == ["reach", "handle-press", "all"]
    for r in rows:
        for k, v in r.items():
            if k == "task":
                continue
            if k.startswith("object_rot") and r["task"] == "handle-press":  # its state holds no orientation
                assert math.isnan(float(v)), (k, v)
            else:
                assert math.isfinite(float(v)), (k, v)
        assert float(r["hand_ratio"]) == pytest.approx(float(r["hand_checkpoint"]) / float(r["hand_random"]))
    md = (out / "probe.md").read_text()
    assert "| reach |" in md and "all tasks (pooled)" in md
    saved = json.loads((out / "probe.json").read_text())
    assert saved["results"]["reach"]["checkpoint"]["episodes"] == {"train": 3, "val": 1, "test": 1}
    # the mean baseline, recomputed from the stored demos: train episodes 0-2, test episode 4, every 3rd frame
    d = load_demos(demos, "reach")[:, ::3]
    hand = d.get("state")[..., :3].double()
    ref = position_rmse(hand[:3].reshape(-1, 3).mean(0).expand(hand.shape[1], 3), hand[4])
    assert res["results"]["reach"]["mean"]["test"]["hand"] == pytest.approx(ref, rel=1e-9)
    # features were cached beside the demos, and a rerun reads them back (no encoder call) to the same table
    assert len(list((demos / "reach" / "features").glob("*/manifest.json"))) == 2  # two clar_rl.storage.store.FeatureCache entries
    import clar_rl.stages.bc._data as bc_data

    def no_encoder_call(*a, **k):
        raise AssertionError("features recomputed although cached")

    monkeypatch.setattr(bc_data, "compute_features", no_encoder_call)
    assert recipe.main(cfg)["table"] == res["table"]
