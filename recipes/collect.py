"""Collect expert demonstrations for behaviour cloning (Hydra; see config/collect.yaml).

    python recipes/collect.py tasks=[reach] episodes=30 out_dir=data/demos
    python recipes/collect.py tasks=main num_workers=16 out_dir=data/demos_main   # 15 tasks

Rerunning the same command resumes; a different camera / size / point count for an existing
out_dir is an error naming the fields; ``tasks=main`` is the 15 evaluation tasks (expanded by
``DemoConfig``). Prints the acceptance rate per task.
"""

from __future__ import annotations

import hydra
from omegaconf import DictConfig, OmegaConf

from clar_rl.data.demos import DemoConfig, collect_demos, summary_table


def config(cfg: DictConfig) -> DemoConfig:
    """The recipe's config, checked once (an unknown or bad field is an error naming it)."""
    return DemoConfig.from_dict(OmegaConf.to_container(cfg, resolve=True))


@hydra.main(config_path="config", config_name="collect", version_base=None)
def main(cfg: DictConfig) -> None:
    stats = collect_demos(config(cfg))
    print(summary_table(stats))
    print(f"demonstrations in {cfg.out_dir} ({stats['_seconds']:.0f} s)")


if __name__ == "__main__":
    main()
