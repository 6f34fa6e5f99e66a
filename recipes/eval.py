"""Evaluate a behaviour-cloning run's policy (Hydra; see config/eval.yaml).

    python recipes/eval.py run_dir=runs/bc/clar_seed0                      # best checkpoint
    python recipes/eval.py run_dir=runs/bc/clar_seed0 which=last cameras=[corner2]   # perspective change

Same batched evaluation as training (clar_rl.stages.bc.evaluate_policy): every rollout in one batch, from
evaluation seeds disjoint from the demos'. The clouds are made as the run recorded (its demo set's
cameras, size, points, crop), not from the demo folder as it is now; the run's frozen encoder is
found from any working directory. The config is checked once into a ``clar_rl.stages.bc.EvalConfig`` (an
unknown or bad field is an error naming it). Writes eval.json / eval.md and prints the table.
"""

from __future__ import annotations

import hydra
from omegaconf import DictConfig, OmegaConf

from clar_rl.stages.bc import EvalConfig, evaluate


@hydra.main(config_path="config", config_name="eval", version_base=None)
def main(cfg: DictConfig) -> None:
    out = evaluate(EvalConfig.from_dict(OmegaConf.to_container(cfg, resolve=True)))
    print(out["table"])
    print(f"({out['seconds']:.0f} s)")


if __name__ == "__main__":
    main()
