"""The table runners (clar_rl.experiments.tables, through recipes/experiments/tables.py) on tiny sizes: the GPU protocol's code paths
(ParallelEnv workers, several tasks in one padded pool, stacked heads, trained encoders, language,
cross-camera evaluation) run end to end on the CPU and write their tables."""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "recipes" / "experiments"))


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("tables")

    def make(table, folder=None, **over):
        import tables  # recipes/experiments/tables.py

        ov = [f"table={table}", f"out_dir={root / (folder or table)}", f"demo.out_dir={root / 'demos'}"]
        ov += [f"{k}={v}" for k, v in over.items()]
        with initialize_config_dir(str(REPO / "recipes" / "config"), version_base=None):
            cfg = compose("experiments_tiny", overrides=ov)
        config = tables.build(cfg)
        return (config.demo, config.bc, dataclasses.asdict(config)), root / (folder or table)

    return make


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory):
    """A CLAR pre-training checkpoint of the tiny preset (what recipes/pretrain.py writes for the encoder)."""
    from torch import nn

    from clar_rl.models import CLAREncoder, CLAREncoderConfig, encoder_record
    from clar_rl.storage.checkpoint import save_checkpoint

    cfg = CLAREncoderConfig.preset("tiny")
    model = nn.Module()
    model.encoder = CLAREncoder(cfg)
    return save_checkpoint(tmp_path_factory.mktemp("ckpt"), model=model, step=1,
                           manifest_extra={"encoder": encoder_record(cfg)})


def test_main_table_two_tasks_parallel_workers(tiny):
    """A trained encoder per task (stacked) over two tasks, evaluations in ParallelEnv workers; the
    run resumes, and its saved policy re-evaluates to the run's own final evaluation."""
    from clar_rl.experiments import tables
    from clar_rl.stages.bc._training import evaluate_run

    (demo, bc, d), out = tiny("main")
    res = tables.main_table(demo, bc, d["seeds"], out, groups=d["groups"], rows=["dp3"])
    md = (out / "main_table.md").read_text()
    assert "paper CLAR" in md and "82.6" in md and "DP3 encoder, trained end to end" in md
    assert "expert (same evaluation seeds)" in md and "Mean of the last 3 evaluations" in md and "Selected (" in md
    assert [(r["row"], r["group"]) for r in res["rows"]] == [("dp3", "easy"), ("dp3", "medium"), ("dp3", "mean")]
    assert res["rows"][-1]["rollouts"] == 4  # 2 tasks x 2 rollouts, pooled
    assert [e["rollouts"] for e in res["expert"]] == [2, 2, 4]
    assert {"collect_s", "expert_eval_s", "dp3.train_s", "dp3.eval_s", "dp3.features_s"} <= set(res["timings"])
    data = json.loads((out / "main_table.json").read_text())
    assert [t["task"] for t in data["tasks"]] == ["handle-press", "coffee-button"]
    run = out / "dp3_seed0"
    results = json.loads((run / "results.json").read_text())
    assert results["config"]["encoder"]["kind"] == "dp3" and results["config"]["tasks"] == ["handle-press", "coffee-button"]
    ev = evaluate_run(run, which="last", render_device="cpu", device="cpu", progress=False)
    assert {t: r["success_rate"] for t, r in ev["tasks"].items()} == {t: r["final_success"] for t, r in results["tasks"].items()}
    # rerunning resumes everything: demos, runs and the expert's evaluation are complete, same numbers
    again = tables.main_table(demo, bc, d["seeds"], out, groups=d["groups"], rows=["dp3"])
    assert again["rows"] == res["rows"] and again["expert"] == res["expert"]
    with pytest.raises(ValueError, match=r"main-table rows must be a non-empty list of \['clar_frozen'"):
        tables.main_table(demo, bc, d["seeds"], out, groups=d["groups"], rows=["resnet"])


def test_main_table_every_row(tiny, tiny_checkpoint):
    """Every row of the main table end to end on the CPU: CLAR frozen and fine-tuned (its own encoder
    lr), CLAR from random init trained end to end, PointNet, DP3 (with and without Lift3D's
    normalisation) and the state; best, final and the last-3 mean; the expert's own success."""
    import csv

    from clar_rl.experiments import tables

    (demo, bc, d), out = tiny("main", "main_rows", **{"bc.num_workers": 1, "clar_checkpoint": str(tiny_checkpoint)})
    rows = list(tables.MAIN_ROWS)
    assert d["main_rows"] == rows and d["seeds"] == [0]
    res = tables.main_table(demo, bc, d["seeds"], out, groups=d["groups"], rows=d["main_rows"],
                            checkpoint=d["clar_checkpoint"], preset=d["scratch_preset"], finetune_lr=d["finetune_lr"])
    assert [r["row"] for r in res["rows"] if r["group"] == "mean"] == rows
    md = (out / "main_table.md").read_text()
    for row, (label, _, _) in tables.MAIN_ROWS.items():
        assert md.count(f"| {label} |") == 4, row  # best, final, last-3, selected blocks
        enc = json.loads((out / f"{row}_seed0" / "results.json").read_text())["config"]["encoder"]
        want = tables.row_encoder(row, bc.encoder, checkpoint=str(tiny_checkpoint), preset="tiny",
                                  finetune_lr=d["finetune_lr"])
        assert enc == dataclasses.asdict(want), row
    assert json.loads((out / "clar_finetuned_seed0" / "results.json").read_text())["config"]["encoder"]["lr"] == 1e-4
    for r in res["rows"]:
        assert 0 <= r["best"] <= 1 and 0 <= r["last3"] <= 1 and r["final"] <= r["best"] and r["rollouts"] == (
            4 if r["group"] == "mean" else 2)
        assert r["selected"] <= r["best"]  # chosen on the validation demos, then evaluated: never above the maximum
    # last-3 mean = the mean of the run's last (here: both) evaluations, from its history; selected = the
    # evaluation at the epoch of the lowest validation MSE
    hist = list(csv.DictReader(open(out / "state_seed0" / "history.csv")))
    rows = [h for h in hist if h["task"] == "handle-press"]
    rates = [float(h["success_rate"]) for h in rows]
    easy = next(r for r in res["rows"] if r["row"] == "state" and r["group"] == "easy")
    assert len(rates) == 2 and easy["last3"] == pytest.approx(sum(rates) / 2)
    assert easy["selected"] == float(min(rows, key=lambda h: float(h["val_mse"]))["success_rate"])
    # the expert on the same seeds, over the demos' full episode: it solves handle-press
    full = dataclasses.replace(bc, tasks=["handle-press"], demos=demo.out_dir, eval_steps=None)
    expert = tables.expert_success(full, ["handle-press"], out / "expert_full.json")
    assert expert["handle-press"]["n"] == 2 and expert["handle-press"]["success_rate"] == 1.0


def test_main_table_state_row_both_protocols_without_clouds(tiny, tmp_path):
    """The state row's table on demos collected without rendering, under both protocols: the paper's
    runs keep their names, ours is its own run; every measure is printed for both."""
    from clar_rl.experiments import tables

    (demo, bc, d), out = tiny("main", "state_protocols", **{"demo.clouds": "false", "demo.out_dir": tmp_path / "demos",
                                                            "demo.num_workers": 1, "bc.num_workers": 1,
                                                            "main_rows": "[state]", "protocols": "[paper,ours]"})
    res = tables.main_table(demo, bc, d["seeds"], out, groups=d["groups"], rows=d["main_rows"], protocols=d["protocols"])
    assert [(r["row"], r["protocol"]) for r in res["rows"] if r["group"] == "mean"] == [("state", "paper"), ("state", "ours")]
    paper, ours = (json.loads((out / f"{n}_seed0" / "results.json").read_text()) for n in ("state", "state_ours"))
    assert paper["protocol"] == "paper" and ours["protocol"] == "ours" and ours["protocol_settings"]["ema"] > 0
    md = (out / "main_table.md").read_text()
    assert md.count("| state (hand, gripper, object poses, goal), ours protocol |") == 4 and "protocol `ours`" in md
    with pytest.raises(ValueError, match=r"demo.clouds=false collects no point clouds, but rows \['dp3'\] read them"):
        tables.main_table(demo, bc, d["seeds"], out, groups=d["groups"], rows=["dp3"])
    with pytest.raises(ValueError, match="protocols must be distinct names"):
        tables.main_table(demo, bc, d["seeds"], out, groups=d["groups"], rows=["state"], protocols=["mine"])


@pytest.mark.slow
def test_multitask_and_ablation_tables(tiny):
    from clar_rl.experiments import tables

    (demo, bc, d), out = tiny("multitask")
    res = tables.multitask_table(demo, bc, d["seeds"], out, tasks=d["multitask_tasks"])
    assert [r["task"] for r in res["rows"]] == ["handle-press", "coffee-button", "mean"]
    assert "Instructions per task" in (out / "multitask_table.md").read_text()
    assert "| ours selected | (95 % CI) |" in (out / "multitask_table.md").read_text()  # issue 34: in every table
    assert all(r["selected"] is not None for r in res["rows"])
    (demo, bc, d), out = tiny("ablation", **{"bc.encoder.preset": "tiny"})
    res = tables.ablation_table(demo, bc, d["seeds"], out, {"full": None}, tasks=d["ablation_tasks"])
    rows = {r["row"]: r for r in res["rows"]}
    assert rows["full"]["note"].startswith("not run") and rows["full"]["best"] is None
    assert rows["no_pretraining"]["best"] is not None  # CLAR trained from scratch with the head
    assert rows["no_pretraining_frozen"]["best"] is not None and rows["no_pretraining_frozen"]["note"] == "random init, frozen"
    assert rows["no_pretraining_frozen"]["rollouts"] == 2 and rows["no_pretraining_frozen"]["paper"] is None
    assert "not run" in (out / "ablation_table.md").read_text()
    assert "| ours selected | (95 % CI) |" in (out / "ablation_table.md").read_text()
    assert rows["no_pretraining"]["selected"] is not None and rows["full"]["selected"] is None
    assert (out / "ablation_table.csv").read_text().count("\n") == 1 + len(tables.ABLATION_ROWS)
    with pytest.raises(ValueError, match=r"unknown ablation rows \['no_teacher'\]; choices: \['full'"):
        tables.ablation_table(demo, bc, d["seeds"], out, {}, tasks=d["ablation_tasks"], rows=["full", "no_teacher"])


@pytest.mark.slow
def test_baselines_and_perspective_tables(tiny):
    from clar_rl.experiments import tables

    (demo, bc, d), out = tiny("baselines")
    res = tables.baselines_table(demo, bc, d["seeds"], out, tasks=d["baseline_tasks"], kinds=("pointnet", "dp3"))
    assert [r["encoder"] for r in res["rows"]] == ["pointnet", "dp3"]
    assert "| ours selected | (95 % CI) |" in (out / "baselines_table.md").read_text()
    assert all(r["selected"] is not None for r in res["rows"])
    (demo, bc, d), out = tiny("perspective")
    res = tables.perspective_table(demo, bc, d["seeds"], out, tasks=d["perspective_tasks"])
    assert [(r["train"], r["test"]) for r in res["rows"]] == [("corner", "corner2"), ("corner2", "corner")]
    assert "corner -> corner2" in (out / "perspective_table.md").read_text()
    assert all(r["cross_selected"] is not None and r["same_selected"] is not None for r in res["rows"])
    assert (out / "train_corner_seed0" / "eval_selected_corner2" / "eval.json").exists()
    # one direction at a time (e.g. two processes), then both: the cross evaluations are read back
    one = tables.perspective_table(demo, bc, d["seeds"], out, tasks=d["perspective_tasks"], directions=["reverse"])
    assert [(r["train"], r["test"]) for r in one["rows"]] == [("corner2", "corner")]
    assert one["rows"] == res["rows"][1:] and one["timings"]["cross_eval_s"] == 0.0
    with pytest.raises(ValueError, match=r"non-empty subset of \['forward', 'reverse'\]"):
        tables.perspective_table(demo, bc, d["seeds"], out, tasks=d["perspective_tasks"], directions=["sideways"])


def test_tables_config_has_the_yaml_defaults_and_refuses_bad_tables():
    """One set of defaults (experiments.yaml = TablesConfig's, but the table-named out_dir); a bad
    table, a collect_only the table cannot do, or an unknown field is refused before any work."""
    from omegaconf import OmegaConf

    from clar_rl.experiments.tables import TablesConfig
    from clar_rl.storage.store import differences

    with initialize_config_dir(str(REPO / "recipes" / "config"), version_base=None):
        raw = OmegaConf.to_container(compose("experiments", overrides=["table=ablation"]), resolve=True)
    config = TablesConfig.from_dict(raw)
    assert config.table == "ablation" and config.out_dir == "outputs/experiments/ablation"
    assert config.demo.out_dir == config.bc.demos == "data/demos_protocol" and config.bc.epochs == 150
    default = TablesConfig(demo=config.demo, bc=config.bc)
    assert [d.field for d in differences(dataclasses.asdict(default), dataclasses.asdict(config))] == ["out_dir", "table"]
    for bad, message in (({"table": "mian"}, r"unknown table 'mian'; choices: main, perspective, multitask"),
                         ({"table": "perspective", "collect_only": True}, r"collect_only supports tables main, multitask"),
                         ({"tabel": "main"}, r"unknown experiments config fields \['tabel'\]"),
                         ({"seeds": []}, r"seeds is empty"),
                         ({"bc": {**raw["bc"], "compile": True}}, r"bc.compile is chosen per row by the tables.*compile=true"),
                         ({"compile": "yes"}, r"compile")):
        with pytest.raises(ValueError, match=message):
            TablesConfig.from_dict({**raw, **bad})


def test_tables_compile_reaches_the_trained_clar_rows_only():
    """``compile=true`` compiles the rows whose stacked step traces (trained clar / clar_scratch over
    2+ tasks), and leaves the frozen, state, pointnet and dp3 rows (and one-task or multitask runs) eager."""
    from clar_rl.experiments import tables
    from clar_rl.stages.bc import BCConfig, EncoderConfig, stacked_step_compiles

    base = BCConfig(tasks=["reach", "assembly"], demos="d", run_dir="r")
    compiled = {row for row in tables.MAIN_ROWS
                if stacked_step_compiles(tables.row_encoder(row, EncoderConfig(), preset="tiny"), 2, False)}
    assert compiled == {"clar_finetuned", "clar_scratch"}
    trained = tables.row_encoder("clar_finetuned", EncoderConfig())
    assert not stacked_step_compiles(trained, 1, False)
    assert not stacked_step_compiles(trained, 2, True)
    for tasks, multitask in ((["reach"], False), (base.tasks, True)):  # BCConfig refuses what does not compile
        with pytest.raises(ValueError, match="compile=true compiles the stacked step"):
            BCConfig(tasks=tasks, demos="d", run_dir="r", encoder=trained, multitask=multitask, compile=True)
    # what the row's run gets is a valid BCConfig
    BCConfig(tasks=base.tasks, demos="d", run_dir="r", encoder=trained, compile=True)


def test_run_with_collect_only_collects_the_tables_demos_and_nothing_else(tiny):
    from clar_rl.experiments import tables

    (demo, bc, d), out = tiny("baselines")
    config = tables.TablesConfig(demo=demo, bc=bc, table="baselines", baseline_tasks=["handle-press"],
                                 collect_only=True, out_dir=str(out / "collect_only"))
    stats = tables.run(config)
    assert stats["handle-press"]["kept"] == demo.episodes and set(stats) - {"handle-press"} <= {"_seconds"}
    assert not (out / "collect_only").exists()  # no table, no run


@pytest.mark.slow
def test_perspective_table_with_augmentation_and_randomised_demo_cameras(tiny, tmp_path):
    """The robustness options flow from the table's config into its demos, runs and table."""
    from clar_rl.experiments import tables
    from clar_rl.storage.manifest import read_manifest

    # its own folders: the plain perspective test's runs in "perspective" would be resumed (and refused)
    (demo, bc, d), out = tiny("perspective", "perspective_robust", **{"bc.augment.dropout": 0.1,
                                                                     "demo.out_dir": tmp_path / "demos",
                                              "demo.camera_randomization": "{azimuth_deg:[-20,20]}"})
    res = tables.perspective_table(demo, bc, d["seeds"], out, tasks=d["perspective_tasks"], directions=["forward"])
    assert [(r["train"], r["test"]) for r in res["rows"]] == [("corner", "corner2")]
    assert read_manifest(tmp_path / "demos_corner")["identity"]["camera_randomization"]["azimuth_deg"] == [-20.0, 20.0]
    run = json.loads((out / "train_corner_seed0" / "run.json").read_text())["identity"]
    assert run["augment"]["dropout"] == 0.1 and run["data"]["demos"]["camera_randomization"]["per"] == "episode"
    md = (out / "perspective_table.md").read_text()
    assert "augmentation {'jitter_rot_deg': 0.0" in md and "'dropout': 0.1" in md and "randomised {'azimuth_deg'" in md
    assert json.loads((out / "perspective_table.json").read_text())["training"]["augment"]["dropout"] == 0.1
