"""clar_rl.envs.experts: MetaWorld's scripted experts, per env (numpy) and batched (torch).

Modules (private: import the names from here): ``_expert`` (MetaWorld's numpy policies as a
tensordict module), ``_policies`` (their torch ports, :data:`POLICIES`) and ``_batched`` (the torch
ports as modules, and ``TaskExperts``: the experts of several tasks over one batch).
"""

from clar_rl.envs.experts._batched import batched_expert_action, BatchedScriptedExpert, TaskExperts
from clar_rl.envs.experts._expert import ScriptedExpert
from clar_rl.envs.experts._policies import POLICIES

__all__ = [
    "batched_expert_action", "BatchedScriptedExpert", "ScriptedExpert", "TaskExperts",
    "POLICIES",
]
