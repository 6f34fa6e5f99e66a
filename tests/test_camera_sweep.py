"""The camera sweep end to end on the CPU: a tiny BC run evaluated with its camera moved, resumed, refused."""

from __future__ import annotations

import csv
import json
import sys
from pathlib import Path

import pytest
import torch

from clar_rl.data.demos import DemoConfig, collect_demos
from clar_rl.experiments.camera_sweep import CameraSweepConfig, run_camera_sweep, sweep_offsets
from clar_rl.ops import CameraOffset
from clar_rl.experiments import camera_sweep
from clar_rl.stages.bc import BCConfig, EncoderConfig, evaluate_run, train_bc, wilson_interval

REPO = Path(__file__).resolve().parents[1]
DEMO = dict(steps=60, cameras=["corner"], height=32, width=32, num_points=64, envs_per_task=2, device="cpu")


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    root = tmp_path_factory.mktemp("sweep")
    collect_demos(DemoConfig(tasks=["reach"], out_dir=str(root / "demos"), episodes=2, **DEMO), progress=False)
    cfg = BCConfig(
        tasks=["reach"], demos=str(root / "demos"), num_train=1, num_val=1,
        encoder=EncoderConfig(kind="clar_scratch", preset="tiny", frozen=True, checkpoint=None),
        hidden=[16, 16], epochs=1, eval_every=1, eval_episodes=2, eval_steps=10, run_dir=str(root / "run"),
        progress=False, device="cpu", render_device="cpu", stop_when_all_succeeded=False,
    )
    train_bc(cfg)
    return root / "run"


def _cfg(run, out, **kw):
    base = dict(run_dir=str(run), which="last", azimuth_deg=[0, 30], elevation_deg=[0, 10], distance_scale=[1],
                fovy_deg=[0], episodes=2, steps=10, device="cpu", render_device="cpu", progress=False, out_dir=str(out))
    base.update(kw)
    return CameraSweepConfig(**base)


def test_grid_points_are_each_axis_alone_or_the_product_without_repeats(tmp_path):
    axes = sweep_offsets(_cfg(tmp_path, tmp_path, fovy_deg=[0, 5]))
    assert axes == [CameraOffset(), CameraOffset(azimuth_deg=30), CameraOffset(elevation_deg=10), CameraOffset(fovy_deg=5)]
    product = sweep_offsets(_cfg(tmp_path, tmp_path, grid="product"))
    assert len(product) == 4 and CameraOffset(azimuth_deg=30, elevation_deg=10) in product
    with pytest.raises(ValueError, match="grid must be one of"):
        _cfg(tmp_path, tmp_path, grid="diagonal")


def test_sweep_end_to_end_writes_tables_and_plot_and_resumes(run, tmp_path, monkeypatch):
    out = tmp_path / "sweep"
    res = run_camera_sweep(_cfg(run, out, elevation_deg=[0]))  # 2 points: the base camera and azimuth +30
    recs = {r["label"]: r for r in res["points"]}
    assert sorted(recs) == ["az+0_el+0_d1_fov+0", "az+30_el+0_d1_fov+0"]
    base, moved = recs["az+0_el+0_d1_fov+0"], recs["az+30_el+0_d1_fov+0"]
    # same seeds at every point; the base camera equals a plain evaluation (its override is the model's pose)
    assert base["tasks"]["reach"]["seeds"] == moved["tasks"]["reach"]["seeds"]
    # how the run was trained (no augmentation, the named camera) is recorded with every point
    assert base["training"] == moved["training"] == {"augment": None, "camera_randomization": None}
    assert "trained with" not in res["table"]
    plain = evaluate_run(run, which="last", episodes=2, steps=10, device="cpu", render_device="cpu",
                         progress=False, out_dir=tmp_path / "plain")
    assert base["tasks"]["reach"]["success"] == plain["tasks"]["reach"]["success"]
    # the moved pose is the base rotated by 30 degrees about z through the target (0, 0.6, 0)
    p0, p1 = torch.tensor(base["pose"]["xpos"]), torch.tensor(moved["pose"]["xpos"])
    c, s = 3 ** 0.5 / 2, 0.5
    rz = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    t = torch.tensor([0.0, 0.6, 0.0], dtype=torch.float64)
    assert torch.allclose(p1.double(), t + rz @ (p0.double() - t), atol=1e-9)
    # files: one json per point, csv rows per task + pooled, markdown with intervals, a PNG
    assert sorted(p.name for p in (out / "points").glob("*.json")) == [f"{k}.json" for k in sorted(recs)]
    rows = list(csv.DictReader((out / "camera_sweep.csv").open()))
    assert len(rows) == 4 and {r["task"] for r in rows} == {"reach", "all"}
    for r in rows:
        lo, hi = wilson_interval(int(r["successes"]), int(r["n"]))
        assert (float(r["ci95_low"]), float(r["ci95_high"])) == (round(lo, 4), round(hi, 4))
    md = (out / "camera_sweep.md").read_text()
    assert "Wilson" in md and md.count("\n| ") == 3  # header + 2 points
    assert (out / "camera_sweep.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # resume: the stored points are read back, only the new one is evaluated
    calls = []
    real = camera_sweep.evaluate_run

    def spy(*a, **k):
        calls.append(k["camera_poses"])
        return real(*a, **k)

    monkeypatch.setattr(camera_sweep, "evaluate_run", spy)
    again = run_camera_sweep(_cfg(run, out))  # adds elevation +10
    assert len(calls) == 1 and len(again["points"]) == 3
    assert {r["label"]: r for r in again["points"]}["az+30_el+0_d1_fov+0"] == moved
    # another sweep's out_dir is refused naming the field
    with pytest.raises(ValueError, match="steps"):
        run_camera_sweep(_cfg(run, out, steps=5))
    assert json.loads((out / "points" / "az+30_el+0_d1_fov+0.json").read_text()) == moved


def test_a_sweep_of_the_selected_checkpoint(run, tmp_path):
    """which=selected sweeps the checkpoint chosen without the evaluation rollouts (issue 34)."""
    res = run_camera_sweep(_cfg(run, tmp_path / "sel", which="selected", azimuth_deg=[0], elevation_deg=[0]))
    (point,) = res["points"]
    plain = evaluate_run(run, which="selected", episodes=2, steps=10, device="cpu", render_device="cpu",
                         progress=False, out_dir=tmp_path / "plain")
    assert point["tasks"]["reach"]["success"] == plain["tasks"]["reach"]["success"]
    assert json.loads(next((tmp_path / "sel" / "points").glob("*.json")).read_text())["sweep"]["which"] == "selected"


def test_recipe_builds_the_config_from_hydra(run, tmp_path):
    from hydra import compose, initialize_config_dir

    sys.path.insert(0, str(REPO / "recipes" / "experiments"))
    import camera_sweep as recipe  # recipes/experiments/camera_sweep.py

    with initialize_config_dir(str(REPO / "recipes" / "config"), version_base=None):
        cfg = compose("camera_sweep", overrides=[f"run_dir={run}", "azimuth_deg=[-90,0,90]", "grid=product"])
    built = recipe.build(cfg)
    assert built.azimuth_deg == [-90, 0, 90] and built.grid == "product" and built.which == "best"
    assert len(sweep_offsets(built)) == 3 * 4 * 3 * 3
    assert built.extra == {}
    # the config's own example: a mapping given on the command line, recorded as is
    with initialize_config_dir(str(REPO / "recipes" / "config"), version_base=None):
        cfg = compose("camera_sweep", overrides=[f"run_dir={run}", "extra={encoder: clar_frozen, seed: 0}"])
    assert recipe.build(cfg).extra == {"encoder": "clar_frozen", "seed": 0}
    with pytest.raises(ValueError, match="extra must be a mapping"):
        CameraSweepConfig(run_dir=str(run), extra="clar_frozen")


def test_a_run_on_several_cameras_needs_the_camera_named(run, tmp_path, monkeypatch):
    real = camera_sweep.run_checkpoint

    def two_cameras(*a, **k):
        path, cfg, identity = real(*a, **k)
        return path, cfg, {**identity, "eval_cameras": ["corner", "corner2"]}

    monkeypatch.setattr(camera_sweep, "run_checkpoint", two_cameras)
    with pytest.raises(ValueError, match=r"camera=<name>"):
        run_camera_sweep(_cfg(run, tmp_path / "x"))


def test_compare_sweeps_puts_each_sweep_in_a_column(run, tmp_path):
    from clar_rl.experiments.camera_sweep import compare_sweeps

    a = run_camera_sweep(_cfg(run, tmp_path / "a", elevation_deg=[0]))
    b = run_camera_sweep(_cfg(run, tmp_path / "b", azimuth_deg=[0], elevation_deg=[0, 10]))
    files = compare_sweeps({"enc_a": a["out_dir"], "enc_b": b["out_dir"]}, tmp_path / "cmp")
    md = Path(files["md"]).read_text()
    assert "| azimuth_deg | elevation_deg | distance_scale | fovy_deg | enc_a | enc_b |" in md
    rows = [line for line in md.splitlines() if line.startswith("| ") and "azimuth_deg" not in line]
    cells = [[c.strip() for c in row.strip("|").split("|")] for row in rows]
    # sorted by offset: base, el+10 (enc_b only), az+30 (enc_a only); a point a sweep lacks: an empty cell
    assert [c[:2] for c in cells] == [["0", "0"], ["0", "10"], ["30", "0"]]
    assert all(cells[0][4:]) and cells[1][4] == "" and cells[1][5] and cells[2][4] and cells[2][5] == ""
    got = list(csv.DictReader(open(files["csv"])))
    assert sorted((r["sweep"], r["label"]) for r in got) == sorted(
        [("enc_a", "az+0_el+0_d1_fov+0"), ("enc_a", "az+30_el+0_d1_fov+0"),
         ("enc_b", "az+0_el+0_d1_fov+0"), ("enc_b", "az+0_el+10_d1_fov+0")])
    assert Path(files["png"]).read_bytes()[:4] == b"\x89PNG"
    with pytest.raises(FileNotFoundError, match="no sweep points"):
        compare_sweeps({"x": tmp_path / "empty"}, tmp_path / "cmp2")


def test_a_sweep_records_how_its_run_was_trained(tmp_path):
    """A run trained with augmentation on demos from randomised cameras: every point names both."""
    rand = {"azimuth_deg": [-20, 20], "seed": 1}
    collect_demos(DemoConfig(tasks=["reach"], out_dir=str(tmp_path / "demos"), episodes=2, camera_randomization=rand,
                             **DEMO), progress=False)
    cfg = BCConfig(
        tasks=["reach"], demos=str(tmp_path / "demos"), num_train=1, num_val=1,
        encoder=EncoderConfig(kind="clar_scratch", preset="tiny", frozen=True, checkpoint=None),
        hidden=[16, 16], epochs=1, eval_every=1, eval_episodes=1, eval_steps=5, run_dir=str(tmp_path / "run"),
        progress=False, device="cpu", render_device="cpu", stop_when_all_succeeded=False, augment={"dropout": 0.2},
    )
    train_bc(cfg)
    res = run_camera_sweep(_cfg(tmp_path / "run", tmp_path / "sweep", azimuth_deg=[0], elevation_deg=[0], episodes=1, steps=5))
    (point,) = res["points"]
    assert point["training"]["augment"]["dropout"] == 0.2
    assert point["training"]["camera_randomization"]["azimuth_deg"] == [-20.0, 20.0]
    assert "trained with augment {" in res["table"] and "camera_randomization {'azimuth_deg': [-20.0, 20.0]" in res["table"]
