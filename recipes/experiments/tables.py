"""The paper's MetaWorld tables with our numbers beside the paper's (Hydra; config/experiments.yaml).

    python recipes/experiments/tables.py table=main                      # 15 tasks, every encoder row, 3 seeds
    python recipes/experiments/tables.py table=main main_rows=[clar_finetuned] seeds=[0]   # one row, one seed
    python recipes/experiments/tables.py table=perspective               # corner <-> corner2
    python recipes/experiments/tables.py table=multitask                 # one policy + language
    python recipes/experiments/tables.py table=ablation ablation_checkpoints.no_mae=runs/pretrain/no_mae
    python recipes/experiments/tables.py table=baselines                 # PointNet, DP3, CLAR w/o pre-training
    python recipes/experiments/tables.py --config-name experiments_tiny  # same code paths, CPU, tiny

Every stage resumes (demos, runs); per-stage wall clock is printed and written to the table files
under ``out_dir`` (``<table>_table.md/.csv/.json``).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import hydra
from omegaconf import DictConfig, OmegaConf

from clar_rl.bc import BCConfig
from clar_rl.data.demos import DemoConfig
from clar_rl.experiments import tables


def build(cfg: DictConfig) -> tuple[DemoConfig, BCConfig, dict]:
    d = OmegaConf.to_container(cfg, resolve=True)
    d.pop("hydra", None)
    demo = DemoConfig(tasks=["reach"], **d["demo"])
    bc = BCConfig(tasks=["reach"], demos=demo.out_dir, run_dir=str(Path(d["out_dir"]) / "run"), **d["bc"])
    return demo, bc, d


@hydra.main(config_path="../config", config_name="experiments", version_base=None)
def main(cfg: DictConfig) -> None:
    demo, bc, d = build(cfg)
    out = Path(d["out_dir"])
    seeds = list(d["seeds"])
    table = d["table"]
    if d.get("collect_only"):  # stage 1 alone (e.g. to split a run under a per-command time limit)
        from clar_rl.envs import EVAL_TASKS

        tasks = {"main": [t for g in (d.get("groups") or {"all": EVAL_TASKS}).values() for t in g],
                 "multitask": d["multitask_tasks"], "ablation": d["ablation_tasks"],
                 "baselines": d["baseline_tasks"]}.get(table)
        if tasks is None:
            raise ValueError(f"collect_only supports tables main, multitask, ablation, baselines; got {table!r}")
        stats = tables.collect_demos(dataclasses.replace(demo, tasks=list(tasks)))
        print(tables.summary_table(stats))
        return
    if table == "main":
        tables.main_table(demo, bc, seeds, out, groups=d.get("groups"), rows=d.get("main_rows"),
                             checkpoint=d.get("clar_checkpoint"), preset=d.get("scratch_preset"),
                             finetune_lr=float(d.get("finetune_lr") or 1e-4))
    elif table == "perspective":
        tables.perspective_table(demo, bc, seeds, out, tasks=d["perspective_tasks"],
                                    directions=d.get("perspective_directions") or ("forward", "reverse"))
    elif table == "multitask":
        tables.multitask_table(demo, bc, seeds, out, tasks=d["multitask_tasks"])
    elif table == "ablation":
        tables.ablation_table(demo, bc, seeds, out, d["ablation_checkpoints"], tasks=d["ablation_tasks"],
                                 rows=d.get("ablation_rows") or tables.ABLATION_ROWS)
    elif table == "baselines":
        tables.baselines_table(demo, bc, seeds, out, tasks=d["baseline_tasks"])
    else:
        raise ValueError(f"unknown table {table!r}; choices: main, perspective, multitask, ablation, baselines")


if __name__ == "__main__":
    main()
