"""CLAR pre-training (Hydra; see config/pretrain.yaml): ``clar_rl.stages.pretrain.run`` on the
config, checked once into a ``clar_rl.stages.pretrain.PretrainRunConfig``.

    python recipes/pretrain.py data.path=data/pretrain model=tiny optim.total_steps=2000
    python recipes/pretrain.py data.path=data/pretrain ablation=no_local run_dir=runs/pretrain/no_local
    python recipes/pretrain.py data.path=data/pretrain run_dir=runs/pretrain/no_local resume=true
    torchrun --standalone --nproc_per_node=4 recipes/pretrain.py data.path=... run_dir=runs/pretrain/ddp4

Writes into ``run_dir``: ``losses.csv`` (one row per step), ``loss_curves.png``, ``summary.json``
(final and tail-mean losses), ``checkpoints/step_XXXXXX/`` (sharded safetensors + manifest, which
also records the encoder's own config), ``pretrain.log`` (the run's log) and ``.hydra/config.yaml``
(the run's config) with ``overrides.yaml``. Nothing is written before the run is accepted: a
missing data set, a run dir that already holds checkpoints (without ``resume=true``) or a resume
whose config differs from the checkpoint's is refused first, leaving the run dir as it was.
SIGINT / SIGTERM: the current step finishes, a checkpoint is written and the process exits with
128 + signal; ``resume=true`` continues from there.

Resume names every field that differs from the checkpoint's config; a change made on purpose is
accepted with ``resume_allow_changes=[optim.total_steps,...]`` (never for ``model.*``). Sizes left
null (``optim.total_steps``, ``optim.warmup_steps``, ``optim.batch_size``,
``checkpoint.every_n_steps``) come from ``device_defaults`` for the device the run uses: the GPU
sizes of the paper-scale run, or CPU sizes that finish in minutes.
"""

from __future__ import annotations

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from clar_rl.stages.pretrain import run


@hydra.main(config_path="config", config_name="pretrain", version_base=None)
def main(cfg: DictConfig) -> None:
    result = run(cfg, overrides=list(HydraConfig.get().overrides.task))
    if result.interrupted and result.signal is not None:
        raise SystemExit(128 + int(result.signal))


if __name__ == "__main__":
    main()
