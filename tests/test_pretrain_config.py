"""clar_rl.stages.pretrain.PretrainRunConfig: the recipe's YAML and the dataclass agree, a stored
config resumes only under the same values (an older clar_rl's is refused), and bad values are
refused naming the field."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from clar_rl.stages.pretrain import RESUME_IGNORED, RESUME_NEVER_ALLOWED, PretrainRunConfig
from clar_rl.storage.store import differences
from clar_rl.training import ConfigMismatchError, check_resume_config

REPO = Path(__file__).resolve().parents[1]
SHIPPED = REPO / "assets" / "checkpoints" / "clar_small_metaworld35" / "step_001002" / "manifest.json"


def _compose(overrides=()):
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(REPO / "recipes" / "config"), version_base=None):
        return compose("pretrain", overrides=list(overrides))


def test_yaml_defaults_equal_the_dataclass_defaults():
    """One set of defaults: recipes/config/pretrain.yaml composed as is = PretrainRunConfig()
    (but run_dir, which the recipe names after the time), and from_dict keeps every value."""
    from omegaconf import OmegaConf

    composed = _compose()
    plain = OmegaConf.to_container(composed, resolve=True)
    assert PretrainRunConfig.from_dict(composed).to_dict() == plain
    diffs = differences(PretrainRunConfig().to_dict(), plain)
    assert [d.field for d in diffs] == ["run_dir"], diffs
    for preset in ("tiny", "base"):
        assert PretrainRunConfig(model={"preset": preset}).to_dict()["model"] == plain["model"] | {"preset": preset}


def test_a_stored_config_resumes_only_unchanged_and_an_older_one_is_refused():
    """A config this code stored resumes (fields resume ignores aside) and a real change is
    refused; the shipped checkpoint's config, stored by an older clar_rl (no data.source or
    data.stream), is refused as older, naming what it lacks: it loads as an encoder, never resumes."""
    from clar_rl.storage.store import OlderArtifact

    saved = PretrainRunConfig(model={"preset": "small"}).to_dict()
    check = dict(ignore=RESUME_IGNORED, never_allow=RESUME_NEVER_ALLOWED)
    assert check_resume_config(saved, {**saved, "progress": False}, **check) == []
    changed = {**saved, "optim": {**saved["optim"], "lr": 2e-3}}
    with pytest.raises(ConfigMismatchError, match=r"optim\.lr: stored 0\.001, requested 0\.002"):
        check_resume_config(saved, changed, **check)
    old = json.loads(SHIPPED.read_text())["config"]
    with pytest.raises(OlderArtifact, match=r"step_001002: written by an older clar_rl \(its run config lacks "
                                            r"data\.source, data\.stream\); not read: re-create it with a fresh run"):
        check_resume_config(old, PretrainRunConfig.from_dict(old).to_dict(), checkpoint=SHIPPED.parent, **check)


@pytest.mark.parametrize(
    "overrides, message",
    [
        ({"optim": {"lr": 0}}, r"optim\.lr must be a finite number > 0"),
        ({"optim": {"total_steps": 2.5}}, r"optim\.total_steps must be an integer >= 1, or null for device_defaults; got 2\.5"),
        ({"optim": {"betas": [0.9]}}, r"optim\.betas must be two numbers"),
        ({"optim": {"lrate": 1e-3}}, r"unknown pre-training config fields \['optim\.lrate'\]; valid: \['lr', 'weight_decay'"),
        ({"epochs": 3}, r"unknown pre-training config fields \['epochs'\]; valid: \['model', 'ablation'"),
        ({"model": {"preset": "huge"}}, r"model\.preset must be one of base, small, tiny; got 'huge'"),
        ({"model": {"preset": "tiny", "width": 8}}, r"unknown model field model\.width; valid: preset, num_groups"),
        ({"mask_ratio": 1.0}, r"mask_ratio must be in \(0, 1\)"),
        ({"device": "gpu"}, r"device must be auto, cpu, cuda or cuda:N; got 'gpu'"),
        ({"resume": "yes"}, r"resume must be true or false, got 'yes'"),
        ({"ablation": {"use_mae": 1}}, r"ablation\.use_mae must be true or false"),
        ({"data": {"num_points": 0}}, r"data\.num_points must be an integer >= 1; got 0"),
        ({"device_defaults": {"cpu": {"total_steps": 3}}}, r"device_defaults\.cpu\.warmup_steps, device_defaults\.cpu\.batch_size, device_defaults\.cpu\.checkpoint_every "
                                                         r"are missing: give all of"),
        ({"teacher": "scratch"}, r"teacher must be a TeacherSettings or a mapping of its fields; got 'scratch'"),
        ({"data": {"source": "s3"}}, r"data\.source must be one of disk, stream; got 's3'"),
    ],
)
def test_bad_values_are_refused_naming_the_field(overrides, message):
    with pytest.raises(ValueError, match=message):
        PretrainRunConfig.from_dict(overrides)


def test_hydra_overrides_are_checked_the_same_way():
    with pytest.raises(ValueError, match=r"optim\.batch_size must be an integer >= 1"):
        PretrainRunConfig.from_dict(_compose(["optim.batch_size=0"]))
    cfg = PretrainRunConfig.from_dict(_compose(["model=tiny", "+model.mlp_ratio=2.0", "ablation=no_mae"]))
    assert cfg.model["mlp_ratio"] == 2.0 and cfg.ablation.name == "no_mae" and cfg.ablation.use_mae is False
