"""Build (or resume) the MetaWorld multi-view pre-training data set.

    python recipes/build_pretrain_data.py                                   # small CPU defaults
    python recipes/build_pretrain_data.py out_dir=data/pretrain episodes_per_task=8 \
        steps_per_episode=200 frame_stride=2 image_size=128 shard_size=1024 num_envs=16

Physics: ``backend=auto`` (default) steps the batched mujoco-warp env on the GPU when the render
device is one and every task is ported, else MuJoCo's C engine; ``backend=cpu`` / ``backend=warp``
force one. The backend that ran is stored in the data set's config (a resume on the other one is
refused)::

    python recipes/build_pretrain_data.py backend=cpu                       # C MuJoCo whatever the device

See ``recipes/config/build_pretrain_data.yaml`` for every setting and ``clar_rl.data.run_pretrain_build`` for
the format. The config is checked once into a ``clar_rl.data.PretrainBuildConfig`` (an unknown or
bad field is an error naming it) and built by ``clar_rl.data.run_pretrain_build``. Prints a summary table (physics backend, samples, shards, bytes, seconds) at the end.
"""

from __future__ import annotations

import hydra
from omegaconf import DictConfig, OmegaConf

from clar_rl.data import PretrainBuildConfig, run_pretrain_build


@hydra.main(config_path="config", config_name="build_pretrain_data", version_base=None)
def main(cfg: DictConfig) -> None:
    summary = run_pretrain_build(PretrainBuildConfig.from_dict(OmegaConf.to_container(cfg, resolve=True)))
    print(summary.table())


if __name__ == "__main__":
    main()
