"""The one place where MetaWorld 3.0.0 is made to run on MuJoCo 3.17.

MetaWorld 3.0.0's ``SawyerMocapBase.reset_mocap_welds`` writes 11 numbers into each weld row of
``model.eq_data``. Since MuJoCo grew ``mjNEQDATA`` to 12 (it is 12 in 3.17), the assignment raises
``ValueError: could not broadcast input array from shape (11,) into shape (12,)`` while any
MetaWorld env is constructed.

Weld row layout in MuJoCo 3.17 (``eq_data[i]``, ``mjNEQDATA`` = 12 numbers)::

    [0:3]   anchor (body2 frame)
    [3:6]   relpose position
    [6:10]  relpose quaternion (w, x, y, z)
    [10]    torquescale
    [11]    "relpose from qpos0" flag: the compiler writes 1 when ``relpose`` was omitted in the
            MJCF, and ``mj_setConst`` then recomputes [3:10] from the pose at qpos0; 0 means the
            stored relpose is used as is.

(Checked here on mujoco 3.17.0: a weld without ``relpose`` compiles with ``eq_data[11] == 1`` and
``mj_setConst`` overwrites the relpose from qpos0; with ``eq_data[11] == 0`` it leaves it alone.
MetaWorld's XML welds give no relpose, so they compile with the flag at 1 and a qpos0 offset
between mocap and hand; keeping the flag at 1 would let any later ``mj_setConst`` (or a model
re-compile) silently undo MetaWorld's zero-offset weld.)

MetaWorld means an explicit zero offset between mocap and hand (relpose pos 0, quaternion
(-1, 0, 0, 0), i.e. identity, torquescale 5), so the 12th entry is padded with 0: the explicit
relpose stays in force and is never recomputed. :func:`apply_metaworld_patch` replaces the
method once (idempotent); ``import clar_rl.envs`` calls it before any env is built.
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

_PATCH_FLAG = "_clar_rl_weld_patch"
_original_reset_mocap_welds: Any = None


def fix_weld_eq_data(model: mujoco.MjModel) -> None:
    """Write MetaWorld's weld data into every weld row of ``model.eq_data``, in place.

    The 11 values of :data:`METAWORLD_WELD_DATA` are padded with zeros to the row length
    (``mujoco.mjNEQDATA``), so the explicit relpose is kept (see the module docstring). Models
    without mocap bodies are left untouched, as in MetaWorld.
    """
    if model.nmocap <= 0 or model.eq_data is None:
        return
    row_len = model.eq_data.shape[1]
    row = np.zeros(row_len, dtype=np.float64)
    n = min(row_len, METAWORLD_WELD_DATA.size)
    row[:n] = METAWORLD_WELD_DATA[:n]
    for i in range(model.eq_data.shape[0]):
        if model.eq_type[i] == mujoco.mjtEq.mjEQ_WELD:
            model.eq_data[i] = row


def _reset_mocap_welds(self: Any) -> None:
    """Patched ``SawyerMocapBase.reset_mocap_welds``: row-length-agnostic weld reset."""
    fix_weld_eq_data(self.model)


setattr(_reset_mocap_welds, _PATCH_FLAG, True)


def is_patched() -> bool:
    """Whether MetaWorld's ``reset_mocap_welds`` is the patched one."""
    from metaworld.sawyer_xyz_env import SawyerMocapBase

    return bool(getattr(SawyerMocapBase.reset_mocap_welds, _PATCH_FLAG, False))


def apply_metaworld_patch() -> None:
    """Replace ``SawyerMocapBase.reset_mocap_welds`` with :func:`fix_weld_eq_data`. Idempotent.

    Must run before any MetaWorld env is constructed (its ``__init__`` calls the method).
    """
    global _original_reset_mocap_welds
    from metaworld.sawyer_xyz_env import SawyerMocapBase

    if not is_patched():
        _original_reset_mocap_welds = SawyerMocapBase.reset_mocap_welds
        SawyerMocapBase.reset_mocap_welds = _reset_mocap_welds


def original_reset_mocap_welds() -> Any:
    """MetaWorld's own ``reset_mocap_welds`` as it was before patching (None if never patched)."""
    return _original_reset_mocap_welds
