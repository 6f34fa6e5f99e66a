"""The one place where MetaWorld 3.0.0 is made to run on MuJoCo 3.17.

MetaWorld 3.0.0's ``SawyerMocapBase.reset_mocap_welds`` writes 11 numbers into each weld row of
``model.eq_data``, whose rows MuJoCo 3.17 made 12 long (``mjNEQDATA``): the assignment raises
``ValueError: could not broadcast input array from shape (11,) into shape (12,)`` while any
MetaWorld env is constructed.

Weld row layout in MuJoCo 3.17: ``[0:3]`` anchor (body2 frame), ``[3:6]`` relpose position,
``[6:10]`` relpose quaternion (w, x, y, z), ``[10]`` torquescale, ``[11]`` "relpose from qpos0"
flag: 1 (what the compiler writes when the MJCF gives no ``relpose``, as MetaWorld's welds don't)
makes ``mj_setConst`` recompute [3:10] from the pose at qpos0; 0 keeps the stored relpose.

MetaWorld means an explicit zero offset between mocap and hand (relpose pos 0, quaternion
(-1, 0, 0, 0), i.e. identity, torquescale 5), so the 12th entry is padded with 0: the explicit
relpose stays in force, and no later ``mj_setConst`` (or re-compile) silently undoes it.
:func:`apply_metaworld_patch` replaces the method once (idempotent); ``import clar_rl.envs``
calls it before any env is built.
"""

from __future__ import annotations

from typing import Any

import mujoco
import numpy as np

__all__ = [
    "METAWORLD_WELD_DATA",
    "apply_metaworld_patch",
    "fix_weld_eq_data",
    "is_patched",
    "original_reset_mocap_welds",
]

#: The 11 numbers MetaWorld 3.0.0 writes into every weld row (anchor, relpose pos, relpose quat,
#: torquescale).
METAWORLD_WELD_DATA = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 5.0])

_original_reset_mocap_welds: Any = None


def fix_weld_eq_data(model: mujoco.MjModel) -> None:
    """Write :data:`METAWORLD_WELD_DATA`, zero-padded to the row length, into every weld row of
    ``model.eq_data``, in place (models without mocap bodies are left untouched, as in MetaWorld)."""
    if model.nmocap <= 0:
        return
    row = np.zeros(model.eq_data.shape[1])
    row[: METAWORLD_WELD_DATA.size] = METAWORLD_WELD_DATA[: row.size]
    model.eq_data[model.eq_type == mujoco.mjtEq.mjEQ_WELD] = row


def _reset_mocap_welds(self: Any) -> None:
    """Patched ``SawyerMocapBase.reset_mocap_welds``: row-length-agnostic weld reset."""
    fix_weld_eq_data(self.model)


def is_patched() -> bool:
    """Whether MetaWorld's ``reset_mocap_welds`` is the patched one."""
    from metaworld.sawyer_xyz_env import SawyerMocapBase

    return SawyerMocapBase.reset_mocap_welds is _reset_mocap_welds


def apply_metaworld_patch() -> None:
    """Replace ``SawyerMocapBase.reset_mocap_welds`` with :func:`fix_weld_eq_data` (idempotent), before
    any MetaWorld env is constructed (its ``__init__`` calls the method)."""
    global _original_reset_mocap_welds
    from metaworld.sawyer_xyz_env import SawyerMocapBase

    if not is_patched():
        _original_reset_mocap_welds = SawyerMocapBase.reset_mocap_welds
        SawyerMocapBase.reset_mocap_welds = _reset_mocap_welds


def original_reset_mocap_welds() -> Any:
    """MetaWorld's own ``reset_mocap_welds`` as it was before patching (None if never patched)."""
    return _original_reset_mocap_welds
