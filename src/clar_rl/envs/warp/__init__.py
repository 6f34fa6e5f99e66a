"""clar_rl.envs.warp: MetaWorld on mujoco-warp, N worlds of one task behind one TorchRL env.

Modules (private: import the names from here): ``_env`` (the env), ``_resets`` (MetaWorld's own
resets), ``_tasks`` (the per-task table :data:`WARP_TASKS`) and ``_task_kinds`` (its interpreter).
"""

from clar_rl.envs.warp._env import MetaWorldWarpEnv
from clar_rl.envs.warp._resets import shutdown_reset_workers
from clar_rl.envs.warp._task_kinds import (
    TOUCHING_KINDS, matrix_to_quat_scipy, CompiledTask, compile_task, object_poses, success_test,
    touching_main_object,
)
from clar_rl.envs.warp._tasks import (
    BOX_BOX_COLLIDERS, BodyRef, SiteRef, GeomRef, DialRef, BodyQuat, GeomMatQuat, SiteMatQuat, BodyMatQuat, ZeroQuat,
    ConstQuat, ObjDist, ObjDistXY, ObjAxisDist, ObjOffsetDist, TcpDist, JointNegNear, JointAbove,
    NutOverPeg, ObjAboveTarget, ObjDistScaled, SiteDistScaled, Obj2Inserted, Obj2Grasped,
    POSITION_SOURCES, QUAT_SOURCES, SUCCESS_TESTS, SuccessTest, WarpTaskSpec, check_task_table,
    WARP_TASKS,
)

__all__ = [
    "BOX_BOX_COLLIDERS", "MetaWorldWarpEnv", "shutdown_reset_workers", "TOUCHING_KINDS", "matrix_to_quat_scipy",
    "CompiledTask", "compile_task", "object_poses", "success_test", "touching_main_object",
    "BodyRef", "SiteRef", "GeomRef", "DialRef", "BodyQuat", "GeomMatQuat", "SiteMatQuat",
    "BodyMatQuat", "ZeroQuat", "ConstQuat", "ObjDist", "ObjDistXY", "ObjAxisDist", "ObjOffsetDist",
    "TcpDist", "JointNegNear", "JointAbove", "NutOverPeg", "ObjAboveTarget", "ObjDistScaled",
    "SiteDistScaled", "Obj2Inserted", "Obj2Grasped", "POSITION_SOURCES", "QUAT_SOURCES",
    "SUCCESS_TESTS", "SuccessTest", "WarpTaskSpec", "check_task_table", "WARP_TASKS",
]
