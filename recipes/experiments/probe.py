"""Linear probe of frozen encoder features (Hydra; config/probe.yaml).

    python recipes/experiments/probe.py demos=data/demos_main                 # the 15 evaluation tasks
    python recipes/experiments/probe.py --config-name probe_tiny              # 2 tasks, CPU, about a minute

Per task, every demo frame's cloud goes through the frozen checkpoint encoder and a random-init
encoder of the same architecture; a ridge regression (bias unpenalised, alpha chosen on validation
episodes) maps the feature to the hand's and the object's xyz (read from the frame's MetaWorld
state), scored on held-out episodes against the train-mean baseline (clar_rl.stages.probe). Writes
probe.md / probe.csv / probe.json to out_dir. With collect=true the demo set is collected (or
resumed) first with the settings under demo; else it is read as it is.
"""

from __future__ import annotations

import hydra
from omegaconf import DictConfig, OmegaConf

from clar_rl.data.demos import DemoConfig, check_tasks, collect_demos, summary_table
from clar_rl.stages.probe import ProbeConfig, run_probe


def build(cfg: DictConfig) -> tuple[ProbeConfig, DemoConfig | None]:
    """The probe's config, and the demo collection to run first (None: collect=false)."""
    d = OmegaConf.to_container(cfg, resolve=True)
    d.pop("hydra", None)
    d["tasks"] = check_tasks(d["tasks"])  # tasks=main: the 15 evaluation tasks
    collect, demo = d.pop("collect"), d.pop("demo")
    if collect not in (True, False):
        raise ValueError(f"collect must be true or false, got {collect!r}")
    demo_cfg = DemoConfig(tasks=d["tasks"], out_dir=d["demos"], **demo) if collect else None
    return ProbeConfig(**d), demo_cfg


@hydra.main(config_path="../config", config_name="probe", version_base=None)
def main(cfg: DictConfig) -> dict:
    probe_cfg, demo_cfg = build(cfg)
    if demo_cfg is not None:
        print(summary_table(collect_demos(demo_cfg, progress=probe_cfg.progress)))
    out = run_probe(probe_cfg)
    print(out["table"])
    print(f"written to {probe_cfg.out_dir}")
    return out


if __name__ == "__main__":
    main()
