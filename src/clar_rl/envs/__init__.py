"""clar_rl.envs: MetaWorld tasks as TorchRL envs, scripted experts, task lists (MuJoCo lives here).

Importing this package applies the MetaWorld-on-MuJoCo-3.17 weld fix (:mod:`clar_rl.envs._compat`).
"""

from clar_rl.envs._compat import apply_metaworld_patch

apply_metaworld_patch()

from clar_rl.envs._metaworld_env import (  # noqa: E402
    METAWORLD_MAX_PATH_LENGTH,
    MetaWorldEnv,
    make_metaworld_env,
    task_model,
)
from clar_rl.envs._scene import (  # noqa: E402
    IMAGE_KINDS,
    WarpScene,
    default_render_device,
    normalize_cameras,
    render_state_from_data,
    resolve_cameras,
)
from clar_rl.envs._tasks import (  # noqa: E402
    ALL_TASKS,
    EVAL_TASKS,
    EVAL_TASKS_BY_DIFFICULTY,
    PRETRAIN_TASKS,
    EXTRA_INSTRUCTIONS,
    TASK_DESCRIPTIONS,
    WORKSPACE_DEFAULT,
    metaworld_name,
    normalize_task,
    task_instructions,
    workspace_for_task,
)

__all__ = [
    "ALL_TASKS",
    "apply_metaworld_patch",
    "default_render_device",
    "EVAL_TASKS",
    "EVAL_TASKS_BY_DIFFICULTY",
    "EXTRA_INSTRUCTIONS",
    "IMAGE_KINDS",
    "make_metaworld_env",
    "METAWORLD_MAX_PATH_LENGTH",
    "metaworld_name",
    "MetaWorldEnv",
    "normalize_cameras",
    "normalize_task",
    "PRETRAIN_TASKS",
    "render_state_from_data",
    "resolve_cameras",
    "TASK_DESCRIPTIONS",
    "task_instructions",
    "task_model",
    "WarpScene",
    "WORKSPACE_DEFAULT",
    "workspace_for_task",
]
