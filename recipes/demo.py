"""Demo recipe: a MetaWorld task, its scripted expert, fused world-frame clouds -> .rrd + PNG
(Hydra; see config/demo.yaml): ``clar_rl.stages.demo.run`` on the config, checked into a
``DemoRunConfig``.

    python recipes/demo.py                          # embedded defaults (assembly, 3 cameras)
    python recipes/demo.py task=shelf-place cameras=[corner] steps=50 rerun=false

Seeds: env i starts from ``seed + i``. Writes to ``out_dir``: ``demo.rrd`` (clouds, images, camera
frusta per step), ``cloud.png``, ``summary.md`` / ``summary.csv`` (per-env success and cloud sizes)
and ``manifest.json``.
"""

from __future__ import annotations

import hydra
from omegaconf import DictConfig, OmegaConf

from clar_rl.stages.demo import DemoRunConfig, run


@hydra.main(config_path="config", config_name="demo", version_base=None)
def main(cfg: DictConfig) -> None:
    out = run(DemoRunConfig.from_dict(OmegaConf.to_container(cfg, resolve=True)))
    print(out["table"])
    print(f"wrote {', '.join(out['files'])} to {cfg.out_dir}")


if __name__ == "__main__":
    main()
