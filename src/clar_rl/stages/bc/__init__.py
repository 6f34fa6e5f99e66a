"""clar_rl.stages.bc: behaviour cloning: configs, training rows and feature caches, the run folder,
training and evaluation, results, and the stage (BCStageConfig + run).

Modules (private: import the names from here):

- ``_config``: The configuration of a behaviour-cloning run: :class:`BCConfig` and its
  :class:`EncoderConfig`; and of the evaluation of a saved run, :class:`EvalConfig`.
- ``_data``: The training rows of a behaviour-cloning run: demos -> per-task train / val rows.
- ``_results``: Behaviour-cloning results: best / final success per task from a run's evaluation
  history, 95 % Wilson intervals, and the files a run writes (results.json / .csv / .md,
  history.csv, success.png).
- ``_run``: A behaviour-cloning run directory: what a run is, who owns the folder, when it may be
  resumed.
- ``_stage``: The behaviour-cloning stage as ``recipes/bc.py`` runs it: :class:`BCStageConfig` and
  :func:`run`.
- ``_training``: Behaviour cloning on point-cloud features: training, batched evaluation, results.
"""

from clar_rl.stages.bc._config import (
    MAX_SEED, MAX_HIDDEN, PROTOCOL_FIELDS, PROTOCOLS, SELECT_MODES,
    CHECKPOINT_KINDS, EncoderConfig, BCConfig, EvalConfig,
)
from clar_rl.stages.bc._data import (
    load_text_features, instruction_features, encoder_digest, compute_features, cached_features,
    TaskData, frame_mask, prepare_data,
)
from clar_rl.stages.bc._results import (
    wilson_interval, eval_backend, eval_cameras, MEASURES, selected_epochs, summarize,
    results_table, write_results, plot_history,
)
from clar_rl.stages.bc._run import (
    RUN_KIND, RUN_RECORD, EVAL_KIND, EVAL_FILES, RUN_FILES, RUN_MANIFEST_KINDS, NEVER_CHANGED,
    ConfigMismatch, NothingToResume, check_run_dir, clear_run_dir, data_identity, run_identity,
    check_inputs, stored_identity, check_resume, expect_check, recorded_paths, find_recorded_path,
    write_run_record,
)
from clar_rl.stages.bc._stage import BCStageConfig, run
from clar_rl.stages.bc._training import (
    build_policy, make_eval_pool, rollout_episodes, evaluate_policy, train_step,
    train_bc, load_policy, evaluate_run, evaluate,
)

__all__ = [
    "MAX_SEED", "MAX_HIDDEN", "PROTOCOL_FIELDS", "PROTOCOLS", "SELECT_MODES",
    "CHECKPOINT_KINDS", "EncoderConfig", "BCConfig", "EvalConfig", "load_text_features",
    "instruction_features", "encoder_digest", "compute_features", "cached_features", "TaskData",
    "frame_mask", "prepare_data", "wilson_interval", "eval_backend", "eval_cameras", "MEASURES",
    "selected_epochs", "summarize",
    "results_table", "write_results", "plot_history", "RUN_KIND", "RUN_RECORD", "EVAL_KIND",
    "EVAL_FILES", "RUN_FILES", "RUN_MANIFEST_KINDS", "NEVER_CHANGED", "ConfigMismatch",
    "NothingToResume", "check_run_dir", "clear_run_dir", "data_identity", "run_identity",
    "check_inputs", "stored_identity", "check_resume", "expect_check", "recorded_paths",
    "find_recorded_path", "write_run_record", "BCStageConfig", "run",
    "build_policy", "make_eval_pool", "rollout_episodes", "evaluate_policy", "train_step",
    "train_bc", "load_policy", "evaluate_run", "evaluate",
]
