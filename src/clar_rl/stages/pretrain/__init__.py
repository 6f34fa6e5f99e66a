"""clar_rl.stages.pretrain: the CLAR pre-training stage (import the names from here): ``_config``
(:class:`PretrainRunConfig`) and ``_run`` (:func:`run`, ``recipes/pretrain.py``'s).
"""

from clar_rl.stages.pretrain._config import PretrainRunConfig
from clar_rl.stages.pretrain._run import RESUME_IGNORED, RESUME_NEVER_ALLOWED, PRETRAIN_RUN_FILES, run

__all__ = ["PretrainRunConfig", "RESUME_IGNORED", "RESUME_NEVER_ALLOWED", "PRETRAIN_RUN_FILES", "run"]
