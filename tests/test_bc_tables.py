"""The table runners (recipes/experiments/tables.py) on tiny sizes: the GPU protocol's code paths
(ParallelEnv workers, several tasks in one padded pool, stacked heads, trained encoders, language,
cross-camera evaluation) run end to end on the CPU and write their tables."""

from __future__ import annotations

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

    def make(table, **over):
        import tables  # recipes/experiments/tables.py

        ov = [f"table={table}", f"out_dir={root / table}", f"demo.out_dir={root / 'demos'}"]
        ov += [f"{k}={v}" for k, v in over.items()]
        with initialize_config_dir(str(REPO / "recipes" / "config"), version_base=None):
            cfg = compose("experiments_tiny", overrides=ov)
        return tables.build(cfg), root / table

    return make


def test_main_table_two_tasks_parallel_workers(tiny):
    from clar_rl import bc_tables

    (demo, bc, d), out = tiny("main")
    res = bc_tables.main_table(demo, bc, d["seeds"], out, groups=d["groups"])
    md = (out / "main_table.md").read_text()
    assert "paper CLAR" in md and "82.6" in md and "ours, best" in md and "ours, final" in md
    assert [r["group"] for r in res["rows"]] == ["easy", "medium", "mean"]
    assert res["rows"][-1]["rollouts"] == 4  # 2 tasks x 2 rollouts, pooled
    assert {"collect_s", "main.train_s", "main.eval_s", "main.features_s"} <= set(res["timings"])
    data = json.loads((out / "main_table.json").read_text())
    assert [t["task"] for t in data["tasks"]] == ["handle-press", "coffee-button"]
    # rerunning resumes everything: demos and runs are complete, same numbers
    again = bc_tables.main_table(demo, bc, d["seeds"], out, groups=d["groups"])
    assert again["rows"] == res["rows"]


@pytest.mark.slow
def test_multitask_and_ablation_tables(tiny):
    from clar_rl import bc_tables

    (demo, bc, d), out = tiny("multitask")
    res = bc_tables.multitask_table(demo, bc, d["seeds"], out, tasks=d["multitask_tasks"])
    assert [r["task"] for r in res["rows"]] == ["handle-press", "coffee-button", "mean"]
    assert "Instructions per task" in (out / "multitask_table.md").read_text()
    (demo, bc, d), out = tiny("ablation", **{"bc.encoder.preset": "tiny"})
    res = bc_tables.ablation_table(demo, bc, d["seeds"], out, {"full": None}, tasks=d["ablation_tasks"])
    rows = {r["row"]: r for r in res["rows"]}
    assert rows["full"]["note"].startswith("not run") and rows["full"]["best"] is None
    assert rows["no_pretraining"]["best"] is not None  # CLAR trained from scratch with the head
    assert rows["no_pretraining_frozen"]["best"] is not None and rows["no_pretraining_frozen"]["note"] == "random init, frozen"
    assert rows["no_pretraining_frozen"]["rollouts"] == 2 and rows["no_pretraining_frozen"]["paper"] is None
    assert "not run" in (out / "ablation_table.md").read_text()
    assert (out / "ablation_table.csv").read_text().count("\n") == 1 + len(bc_tables.ABLATION_ROWS)
    with pytest.raises(ValueError, match=r"unknown ablation rows \['no_teacher'\]; choices: \['full'"):
        bc_tables.ablation_table(demo, bc, d["seeds"], out, {}, tasks=d["ablation_tasks"], rows=["full", "no_teacher"])


@pytest.mark.slow
def test_baselines_and_perspective_tables(tiny):
    from clar_rl import bc_tables

    (demo, bc, d), out = tiny("baselines")
    res = bc_tables.baselines_table(demo, bc, d["seeds"], out, tasks=d["baseline_tasks"], kinds=("pointnet", "dp3"))
    assert [r["encoder"] for r in res["rows"]] == ["pointnet", "dp3"]
    (demo, bc, d), out = tiny("perspective")
    res = bc_tables.perspective_table(demo, bc, d["seeds"], out, tasks=d["perspective_tasks"])
    assert [(r["train"], r["test"]) for r in res["rows"]] == [("corner", "corner2"), ("corner2", "corner")]
    assert "corner -> corner2" in (out / "perspective_table.md").read_text()
    # one direction at a time (e.g. two processes), then both: the cross evaluations are read back
    one = bc_tables.perspective_table(demo, bc, d["seeds"], out, tasks=d["perspective_tasks"], directions=["reverse"])
    assert [(r["train"], r["test"]) for r in one["rows"]] == [("corner2", "corner")]
    assert one["rows"] == res["rows"][1:] and one["timings"]["cross_eval_s"] == 0.0
    with pytest.raises(ValueError, match=r"non-empty subset of \['forward', 'reverse'\]"):
        bc_tables.perspective_table(demo, bc, d["seeds"], out, tasks=d["perspective_tasks"], directions=["sideways"])
