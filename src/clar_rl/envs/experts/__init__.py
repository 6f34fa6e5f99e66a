"""clar_rl.envs.experts: MetaWorld's scripted experts, per env (numpy) and batched (torch).

Modules (private: import the names from here):

- ``_batched``: MetaWorld's scripted experts as torch code over a batch (any device), for all 50
  MetaWorld v3 tasks, and ``TaskExperts`` (the experts of several tasks over one batch).
- ``_expert``: MetaWorld's scripted experts as tensordict modules (demonstrations, sanity checks).
- ``_policies``: MetaWorld's 50 scripted expert policies as torch ``torch.where`` cascades
  (:data:`POLICIES`).
"""

from clar_rl.envs.experts._batched import BATCHED_EXPERT_TASKS, batched_expert_action, BatchedScriptedExpert, TaskExperts
from clar_rl.envs.experts._expert import ScriptedExpert
from clar_rl.envs.experts._policies import POLICIES

__all__ = [
    "BATCHED_EXPERT_TASKS", "batched_expert_action", "BatchedScriptedExpert", "ScriptedExpert", "TaskExperts",
    "POLICIES",
]
