"""clar_rl.training: the model-agnostic training loop (Trainer) and its pieces: optimizer and
schedule, resumable sampler, loss log, resume check, torchrun helpers.

Modules (private: import the names from here):

- ``_distributed``: Process-group helpers for ``torchrun`` training: env vars, nccl on CUDA else
  gloo, and the few collectives the training loop (:mod:`clar_rl.training`) needs.
- ``_log``: The per-step loss log of a training run: :class:`LossHistory` (a CSV truncated on
  resume and a PNG of the curves).
- ``_optim``: The optimizer and learning-rate schedule of the training loop
  (:mod:`clar_rl.training`).
- ``_resume``: Resuming a training run (the :class:`Trainer` and behaviour cloning alike): fresh
  start or continue (:func:`resume_point`), the config against its checkpoint's
  (:func:`check_resume_config`), the wall clock over all its parts (:class:`RunClock`).
- ``_sampling``: Batches for the training loop (:mod:`clar_rl.training`): a resumable, rank-sharded
  sampler and the reading and moving of batches.
- ``_trainer``: Generic, model-agnostic training loop used by the CLAR recipes: :class:`Trainer`.
"""

from clar_rl.training._distributed import (
    resolve_device, DistInfo, init_distributed, cleanup_distributed, is_distributed, get_rank,
    get_world_size, is_main_process, barrier, all_reduce_mean, all_gather_objects, broadcast_object,
)
from clar_rl.training._log import LossHistory
from clar_rl.training._optim import (
    NO_DECAY_PATTERNS, split_weight_decay_params, build_optimizer, cosine_warmup_factor,
    cosine_with_warmup,
)
from clar_rl.training._resume import (
    ConfigMismatchError, config_differences, check_resume_config, resume_point, RunClock,
)
from clar_rl.training._sampling import ResumableSampler, fetch_batch, to_device
from clar_rl.training._trainer import (
    COMPILE_MODES, autocast_context, NonFiniteLoss, TrainSteps, Checkpointing, Runtime, Callbacks, TrainResult,
    Trainer, write_summary,
)

__all__ = [
    "resolve_device", "DistInfo", "init_distributed", "cleanup_distributed", "is_distributed",
    "get_rank", "get_world_size", "is_main_process", "barrier", "all_reduce_mean",
    "all_gather_objects", "broadcast_object", "LossHistory", "NO_DECAY_PATTERNS",
    "split_weight_decay_params", "build_optimizer", "cosine_warmup_factor", "cosine_with_warmup",
    "ConfigMismatchError", "config_differences", "check_resume_config", "resume_point", "RunClock",
    "ResumableSampler", "fetch_batch", "to_device", "COMPILE_MODES", "autocast_context", "NonFiniteLoss",
    "TrainSteps", "Checkpointing", "Runtime", "Callbacks", "TrainResult", "Trainer", "write_summary",
]
