"""Does pre-training pay? The CPU proxy (Hydra; config/pretrain_proxy.yaml), one command, one table.

    python recipes/experiments/pretrain_proxy.py                                   # pre-train at CPU scale, then score
    python recipes/experiments/pretrain_proxy.py name=shipped \
        checkpoint=assets/checkpoints/clar_small_metaworld35/step_001002          # score a checkpoint as it is
                                                                                   # (the data / pretrain trees are then unused)
    python recipes/experiments/pretrain_proxy.py name=mae_only pretrain.ablation.use_global=false \
        pretrain.ablation.use_local=false                                          # a pre-training variant
    python recipes/experiments/pretrain_proxy.py --config-name pretrain_proxy_tiny # the test's size, about a minute

Pre-trains on the disk builder's MetaWorld data set (unless checkpoint= is given), then scores the
checkpoint with the linear probe (hand, object and goal xyz, object orientation; against a random-init
encoder of the same architecture and the train mean) and frozen behaviour cloning on three tasks
(pre-trained, random init, and the state row as the ceiling; the same evaluation seeds for every row)
(clar_rl.experiments.pretrain_proxy). Resumable: run the same command again. Shared outputs (demos,
pre-training data, random-init and state rows) under out_dir, the variant's under out_dir/variants/<name>/.
"""

from __future__ import annotations

import hydra
from omegaconf import DictConfig, OmegaConf

from clar_rl.experiments.pretrain_proxy import ProxyConfig, run_proxy


def build(cfg: DictConfig) -> ProxyConfig:
    d = OmegaConf.to_container(cfg, resolve=True)
    d.pop("hydra", None)
    if d.get("checkpoint") is not None:  # nothing is pre-trained: the config file's pre-training trees do not apply
        d.pop("data", None)
        d.pop("pretrain", None)
    return ProxyConfig(**d)


@hydra.main(config_path="../config", config_name="pretrain_proxy", version_base=None)
def main(cfg: DictConfig) -> dict:
    out = run_proxy(build(cfg))
    print(out["table"])
    print(f"written to {out['config']['out_dir']}/variants/{out['name']}/proxy.md")
    return out


if __name__ == "__main__":
    main()
