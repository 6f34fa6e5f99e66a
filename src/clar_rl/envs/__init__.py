"""clar_rl.envs: MetaWorld tasks as TorchRL envs, scripted experts, task lists (MuJoCo lives here).

Importing this package applies the MetaWorld-on-MuJoCo-3.17 weld fix (:mod:`clar_rl.envs.compat`).
"""

from clar_rl.envs.compat import apply_metaworld_patch

apply_metaworld_patch()

from clar_rl.envs.experts import BatchedScriptedExpert, ScriptedExpert, TaskExperts  # noqa: E402
from clar_rl.envs.metaworld_env import (  # noqa: E402
    METAWORLD_MAX_PATH_LENGTH,
    MetaWorldEnv,
    make_metaworld_env,
    task_model,
)
from clar_rl.envs.warp import MetaWorldWarpEnv  # noqa: E402
from clar_rl.envs.scene import WarpScene, default_render_device, render_state_from_data  # noqa: E402
from clar_rl.envs.warp import WARP_TASKS  # noqa: E402
from clar_rl.envs.tasks import (  # noqa: E402
    ALL_TASKS,
    EVAL_TASKS,
    EVAL_TASKS_BY_DIFFICULTY,
    PRETRAIN_TASKS,
    EXTRA_INSTRUCTIONS,
    TASK_DESCRIPTIONS,
    metaworld_name,
    normalize_task,
    task_instructions,
)

__all__ = [
    "BatchedScriptedExpert",
    "MetaWorldWarpEnv",
    "WARP_TASKS",
    "ALL_TASKS",
    "EVAL_TASKS",
    "EVAL_TASKS_BY_DIFFICULTY",
    "METAWORLD_MAX_PATH_LENGTH",
    "MetaWorldEnv",
    "PRETRAIN_TASKS",
    "ScriptedExpert",
    "TaskExperts",
    "TASK_DESCRIPTIONS",
    "EXTRA_INSTRUCTIONS",
    "task_instructions",
    "WarpScene",
    "default_render_device",
    "render_state_from_data",
    "apply_metaworld_patch",
    "make_metaworld_env",
    "metaworld_name",
    "normalize_task",
    "task_model",
]
