"""clar_rl.data: pre-training data sets (memory-mapped tensordict shards) and adapters.

- :func:`build_pretrain_dataset`: multi-view MetaWorld rollouts -> fused world-frame clouds + views
  (the keyword form of ``run_pretrain_build(PretrainBuildConfig(...))``).
- :class:`PretrainDataset`: reader of such a data set (lazy memmaps, batched indexing).
- :class:`StreamingPretrainSource` (:mod:`clar_rl.data._stream`): the same samples rendered while
  training, without a disk ceiling (``data.source=stream`` in the pre-training recipe).
- :mod:`clar_rl.data.rh20t`: RH20T scenes (real multi-view RGB-D) -> the same sample format.

The sample format is ``docs/CONTRACTS.md`` "Pre-training samples" (see :mod:`clar_rl.data._pretrain`).
"""

from clar_rl.data._pretrain import build_pretrain_dataset, fuse_views, sample_cameras
from clar_rl.data._pretrain import run as run_pretrain_build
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
    "fuse_views",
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
