"""clar_rl.data: pre-training data sets (memory-mapped tensordict shards) and adapters.

- :func:`build_pretrain_dataset`: multi-view MetaWorld rollouts -> fused world-frame clouds + views
  (the keyword form of ``clar_rl.data.pretrain.run(PretrainBuildConfig(...))``).
- :class:`PretrainDataset`: reader of such a data set (lazy memmaps, batched indexing).
- :class:`StreamingPretrainSource` (:mod:`clar_rl.data.stream`): the same samples rendered while
  training, without a disk ceiling (``data.source=stream`` in the pre-training recipe).
- :mod:`clar_rl.data.rh20t`: RH20T scenes (real multi-view RGB-D) -> the same sample format.

The sample format is ``docs/CONTRACTS.md`` "Pre-training samples" (see :mod:`clar_rl.data.pretrain`).
"""

from clar_rl.data.shards import DATASET_KIND, FORMAT_VERSION, PretrainDataset, ShardedDatasetWriter
from clar_rl.data.pretrain_config import BuildSummary, CameraRandomization, PretrainBuildConfig, PretrainDataConfig
from clar_rl.data.pretrain import build_pretrain_dataset, fuse_views, sample_cameras
from clar_rl.data.pretrain_config import StreamConfig
from clar_rl.data.stream import StreamData, StreamingPretrainSource

__all__ = [
    "DATASET_KIND",
    "FORMAT_VERSION",
    "BuildSummary",
    "CameraRandomization",
    "PretrainBuildConfig",
    "PretrainDataConfig",
    "PretrainDataset",
    "ShardedDatasetWriter",
    "build_pretrain_dataset",
    "fuse_views",
    "sample_cameras",
    "StreamConfig",
    "StreamData",
    "StreamingPretrainSource",
]
