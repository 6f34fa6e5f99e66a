"""Behaviour cloning on point-cloud features (Hydra; see config/bc.yaml, config/quickstart.yaml).

    python recipes/bc.py --config-name quickstart                     # main job, minutes on a CPU
    python recipes/bc.py tasks=[reach] demos=data/demos               # Lift3D protocol, frozen CLAR
    python recipes/bc.py encoder.kind=dp3 run_dir=runs/bc/dp3         # a baseline in the same harness
    python recipes/bc.py ... resume=true                              # continue an interrupted run

Writes ``run_dir``: run.json, results.{json,csv,md}, history.csv, success.png, checkpoints/, best/
and, with ``rerun_episodes``, eval_rollouts/*.rrd. Prints the success table. With ``collect=true``
and no ``resume``, an existing ``run_dir`` is replaced only if it holds a run and nothing else
(never a demo set or any other data). The stage is ``clar_rl.stages.bc._stage`` (``BCStageConfig`` + ``run``).
"""

from __future__ import annotations

import hydra
from omegaconf import DictConfig, OmegaConf

from clar_rl.stages import bc as bc_stage
from clar_rl.stages.bc import BCStageConfig, results_table


def config(cfg: DictConfig) -> BCStageConfig:
    """The recipe's config, checked once (``tasks=main``: the 15 evaluation tasks)."""
    return BCStageConfig.from_dict(OmegaConf.to_container(cfg, resolve=True))


def run(cfg: DictConfig) -> dict:
    """Collect (``collect=true``), train and evaluate (``clar_rl.stages.bc.run``); returns the results."""
    return bc_stage.run(config(cfg))


@hydra.main(config_path="config", config_name="bc", version_base=None)
def main(cfg: DictConfig) -> None:
    results = run(cfg)
    print(results_table(results))
    t = results["timings"]
    print(f"wrote results.md, results.json, results.csv, success.png to {results['config']['run_dir']} "
          f"({t['total_s']:.0f} s: features {t['features_s']:.0f}, train {t['train_s']:.0f}, eval {t['eval_s']:.0f})")


if __name__ == "__main__":
    main()
