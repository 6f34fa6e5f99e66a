"""clar_rl.stages.bc: behaviour cloning (import the names from here).

Modules: ``_config`` (:class:`BCConfig`, :class:`EncoderConfig`, :class:`EvalConfig`), ``_data``
(demos -> train / val rows, feature caches), ``_run`` (the run folder, its identity, when it may be
resumed), ``_training`` (training and evaluation), ``_results`` (results and the files they are
written to), ``_stage`` (the stage ``recipes/bc.py`` runs: :class:`BCStageConfig` + :func:`run`).
"""

from clar_rl.stages.bc._config import (
    MAX_SEED, PROTOCOL_FIELDS, PROTOCOLS, CHECKPOINT_KINDS, EncoderConfig, BCConfig, EvalConfig, stacked_step_compiles,
)
from clar_rl.stages.bc._data import encoder_digest, compute_features, cached_features, frame_mask, prepare_data
from clar_rl.stages.bc._results import (
    wilson_interval, eval_backend, eval_cameras, MEASURES, selected_epochs, results_table,
)
from clar_rl.stages.bc._run import (
    RUN_RECORD, RUN_FILES, RUN_MANIFEST_KINDS, NEVER_CHANGED, ConfigMismatch, NothingToResume, check_run_dir,
    clear_run_dir, data_identity, run_identity, check_resume, write_run_record,
)
from clar_rl.stages.bc._stage import BCStageConfig, run
from clar_rl.stages.bc._training import (
    build_policy, make_eval_pool, rollout_episodes, evaluate_policy, train_step,
    train_bc, run_checkpoint, load_policy, evaluate_run, evaluate,
)

__all__ = [
    "MAX_SEED", "PROTOCOL_FIELDS", "PROTOCOLS", "CHECKPOINT_KINDS", "EncoderConfig", "BCConfig", "EvalConfig",
    "stacked_step_compiles", "encoder_digest", "compute_features", "cached_features", "frame_mask", "prepare_data", "wilson_interval",
    "eval_backend", "eval_cameras", "MEASURES", "selected_epochs", "results_table", "RUN_RECORD", "RUN_FILES",
    "RUN_MANIFEST_KINDS", "NEVER_CHANGED", "ConfigMismatch", "NothingToResume", "check_run_dir", "clear_run_dir",
    "data_identity", "run_identity", "check_resume", "write_run_record", "BCStageConfig", "run", "build_policy",
    "make_eval_pool", "rollout_episodes", "evaluate_policy", "train_step", "train_bc", "run_checkpoint", "load_policy",
    "evaluate_run", "evaluate",
]
