"""The paper's MetaWorld tables with our numbers beside the paper's (Hydra; config/experiments.yaml):
``clar_rl.experiments.tables.run`` on the config, checked into a ``TablesConfig``.

    python recipes/experiments/tables.py table=main                      # 15 tasks, every encoder row, 3 seeds
    python recipes/experiments/tables.py table=main main_rows=[clar_finetuned] seeds=[0]   # one row, one seed
    python recipes/experiments/tables.py table=perspective               # corner <-> corner2
    python recipes/experiments/tables.py table=multitask                 # one policy + language
    python recipes/experiments/tables.py table=ablation ablation_checkpoints.no_mae=runs/pretrain/no_mae
    python recipes/experiments/tables.py table=baselines                 # PointNet, DP3, CLAR w/o pre-training
    python recipes/experiments/tables.py --config-name experiments_tiny  # same code paths, CPU, tiny
    # training that survives a moved camera (each its own out_dir; demos: its own demo.out_dir):
    python recipes/experiments/tables.py table=perspective bc.augment.jitter_rot_deg=5 bc.augment.jitter_trans_m=0.01 \
        bc.augment.dropout=0.1 bc.augment.cutout_regions=1 out_dir=outputs/experiments/perspective_aug
    python recipes/experiments/tables.py table=perspective demo.out_dir=data/demos_randcam \
        'demo.camera_randomization={azimuth_deg:[-30,30],elevation_deg:[-10,10],per:episode}' \
        out_dir=outputs/experiments/perspective_randcam

Every stage resumes (demos, runs); per-stage wall clock is printed and written to the table files
under ``out_dir`` (``<table>_table.md/.csv/.json``). ``collect_only=true`` only collects the
table's demos (to split a table under a per-command time limit).
"""

from __future__ import annotations

import hydra
from omegaconf import DictConfig, OmegaConf

from clar_rl.data.demos import summary_table
from clar_rl.experiments.tables import TablesConfig, run


def build(cfg: DictConfig) -> TablesConfig:
    return TablesConfig.from_dict(OmegaConf.to_container(cfg, resolve=True))


@hydra.main(config_path="../config", config_name="experiments", version_base=None)
def main(cfg: DictConfig) -> None:
    config = build(cfg)
    out = run(config)
    if config.collect_only:
        print(summary_table(out))


if __name__ == "__main__":
    main()
