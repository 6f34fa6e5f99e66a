"""clar_rl.stages.demo (recipes/demo.py): the config has the YAML's defaults and refuses bad fields
by name; a tiny CPU run writes the recording, picture, summary and manifest."""

from __future__ import annotations

import csv
import dataclasses
import json
from pathlib import Path

import pytest

from clar_rl.stages.demo import DemoRunConfig, run

REPO = Path(__file__).resolve().parents[1]


def test_config_has_the_yaml_defaults():
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    with initialize_config_dir(str(REPO / "recipes" / "config"), version_base=None):
        raw = OmegaConf.to_container(compose("demo"), resolve=True)
    raw.pop("hydra", None)
    assert dataclasses.asdict(DemoRunConfig.from_dict(raw)) == dataclasses.asdict(DemoRunConfig()) == raw


@pytest.mark.parametrize("bad, message", [
    ({"task": "reech"}, r"reech"),
    ({"cameras": ["nope"]}, r"nope"),
    ({"steps": 501}, r"steps must be an integer in \[1, 500\]"),
    ({"num_envs": 0}, r"num_envs must be an integer >= 1"),
    ({"rerun": "yes"}, r"rerun must be true or false"),
    ({"episodes": 3}, r"unknown demo config fields \['episodes'\]"),
])
def test_bad_fields_are_refused_by_name(bad, message):
    with pytest.raises(ValueError, match=message):
        DemoRunConfig.from_dict(bad)


def test_tiny_demo_writes_recording_picture_summary_and_manifest(tmp_path):
    pytest.importorskip("rerun")
    cfg = DemoRunConfig(task="reach", cameras=["corner"], height=24, width=24, num_points=64, colors=False, steps=3,
                        num_envs=2, device="cpu", out_dir=str(tmp_path / "demo"), picture_step=50)
    out = run(cfg)
    root = tmp_path / "demo"
    # picture_step beyond the episode: the last step's cloud is drawn
    assert out["files"] == ["cloud.png", "demo.rrd", "summary.csv", "summary.md"]
    assert all((root / f).stat().st_size > 0 for f in out["files"])
    rows = list(csv.DictReader(open(root / "summary.csv")))
    assert [int(r["env"]) for r in rows] == [0, 1] and len(out["rows"]) == 2
    for r, o in zip(rows, out["rows"]):
        assert 0 < o["min_valid_points"] <= o["mean_valid_points"] <= 64 and int(r["min_valid_points"]) == o["min_valid_points"]
    assert "| env | success |" in (root / "summary.md").read_text()
    manifest = json.loads((root / "manifest.json").read_text())
    assert manifest["kind"] == "demo" and manifest["config"] == dataclasses.asdict(cfg)
    assert manifest["counts"] == {"steps": 3, "envs": 2}
