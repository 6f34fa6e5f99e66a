"""clar_rl.stages.pretrain: the CLAR pre-training stage (PretrainRunConfig + run).

Modules (private: import the names from here):

- ``_config``: The configuration of a CLAR pre-training run: :class:`PretrainRunConfig`.
- ``_run``: A CLAR pre-training run: :func:`run` (``recipes/pretrain.py`` is its Hydra wrapper).
"""

from clar_rl.stages.pretrain._config import (
    DEVICE_SIZED, LossWeights, TeacherSettings, DataSettings, OptimSettings, CheckpointSettings,
    DDPSettings, DeviceSizes, DeviceDefaults, RerunSettings, AblationSettings, PretrainRunConfig,
    MODEL_SIZE_FIELDS,
)
from clar_rl.stages.pretrain._run import (
    LOG_FORMAT, BUILD_COMMAND, RESUME_IGNORED, RESUME_NEVER_ALLOWED, PRETRAIN_RUN_KIND,
    PRETRAIN_RUN_FILES, model_config, build_model, data_path, build_data, JoinedData, check_run_dir,
    check_fresh_or_resumable, run,
)

__all__ = [
    "DEVICE_SIZED", "LossWeights", "TeacherSettings", "DataSettings", "OptimSettings",
    "CheckpointSettings", "DDPSettings", "DeviceSizes", "DeviceDefaults", "RerunSettings",
    "AblationSettings", "PretrainRunConfig", "MODEL_SIZE_FIELDS", "LOG_FORMAT",
    "BUILD_COMMAND", "RESUME_IGNORED", "RESUME_NEVER_ALLOWED", "PRETRAIN_RUN_KIND",
    "PRETRAIN_RUN_FILES", "model_config", "build_model", "data_path", "build_data", "JoinedData",
    "check_run_dir", "check_fresh_or_resumable", "run",
]
