"""clar_rl.data: pre-training data sets (memory-mapped tensordict shards) and adapters:
:func:`build_pretrain_dataset` (MetaWorld rollouts -> fused world-frame clouds + views),
:class:`PretrainDataset` (its reader), :class:`StreamingPretrainSource` (the same samples rendered
while training), :mod:`clar_rl.data.rh20t` (real RH20T scenes -> the same format, ``docs/CONTRACTS.md``
"Pre-training samples"); :mod:`clar_rl.data.demos`: expert demonstrations.
"""

from clar_rl.data._pretrain import build_pretrain_dataset, run_pretrain_build, sample_cameras
from clar_rl.data._pretrain_config import (
    BuildSummary,
    CameraRandomization,
    PretrainBuildConfig,
    PretrainDataConfig,
    StreamConfig,
)
from clar_rl.data._shards import DATASET_KIND, FORMAT_VERSION, PretrainDataset, ShardedDatasetWriter
from clar_rl.data._stream import DATA_SOURCES, StreamData, StreamingPretrainSource, stream_training_data

__all__ = [
    "build_pretrain_dataset",
    "BuildSummary",
    "CameraRandomization",
    "DATA_SOURCES",
    "DATASET_KIND",
    "FORMAT_VERSION",
    "PretrainBuildConfig",
    "PretrainDataConfig",
    "PretrainDataset",
    "run_pretrain_build",
    "sample_cameras",
    "ShardedDatasetWriter",
    "stream_training_data",
    "StreamConfig",
    "StreamData",
    "StreamingPretrainSource",
]
