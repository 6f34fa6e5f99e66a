"""clar_rl.training: the model-agnostic training loop (:class:`Trainer`) and its pieces (import the
names from here): ``_optim`` (AdamW, warm-up + cosine), ``_sampling`` (a resumable, rank-sharded
sampler; reading and moving batches), ``_log`` (the loss CSV and its plot), ``_resume`` (fresh start or
continue, the config against its checkpoint's, the run's clock; behaviour cloning's loop uses them
too), ``_distributed`` (torchrun helpers), ``_trainer`` (:class:`Trainer` and its settings).
"""

from clar_rl.training._distributed import (
    resolve_device, init_distributed, cleanup_distributed, get_rank, get_world_size, barrier, broadcast_object,
)
from clar_rl.training._log import LossHistory
from clar_rl.training._optim import split_weight_decay_params, build_optimizer, cosine_warmup_factor, cosine_with_warmup
from clar_rl.training._resume import ConfigMismatchError, check_resume_config, resume_point, RunClock
from clar_rl.training._sampling import ResumableSampler, to_device
from clar_rl.training._trainer import (
    COMPILE_MODES, autocast_context, NonFiniteLoss, TrainSteps, Checkpointing, Runtime, Callbacks, TrainResult,
    Trainer, write_summary,
)

__all__ = [
    "resolve_device", "init_distributed", "cleanup_distributed", "get_rank", "get_world_size", "barrier",
    "broadcast_object", "LossHistory", "split_weight_decay_params", "build_optimizer", "cosine_warmup_factor",
    "cosine_with_warmup", "ConfigMismatchError", "check_resume_config", "resume_point", "RunClock",
    "ResumableSampler", "to_device", "COMPILE_MODES", "autocast_context", "NonFiniteLoss", "TrainSteps",
    "Checkpointing", "Runtime", "Callbacks", "TrainResult", "Trainer", "write_summary",
]
