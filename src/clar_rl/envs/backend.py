"""Which physics a batch of tasks runs: :class:`Backend` (``"cpu"``: C MuJoCo, ``"warp"``: mujoco-warp).

Checked once where a backend enters (a config, a caller's argument) and then passed whole.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

__all__ = ["BACKEND_CHOICES", "DEFAULT_BACKEND", "Backend"]

#: the physics a caller may ask for; ``"auto"`` resolves to one of the other two
BACKEND_CHOICES = ("cpu", "warp", "auto")
#: the one default of every signature and config that takes a backend
DEFAULT_BACKEND = "auto"


class Backend(str):
    """The physics a batch of tasks runs on, resolved: ``"cpu"`` (C MuJoCo) or ``"warp"``
    (mujoco-warp). A ``str`` (``pool.backend == "warp"``, JSON, ``repr`` and identities as the
    plain name), with :attr:`requested` the choice it came from (``"cpu"``, ``"warp"`` or ``"auto"``).

    ``"auto"`` picks ``"warp"`` when the device is a GPU (``device=None``: Warp sees one) and every
    task is ported (:data:`clar_rl.envs.warp.WARP_TASKS`), else ``"cpu"``: one backend for
    the whole batch.
    """

    requested: str

    def __new__(cls, name: str, requested: str | None = None) -> "Backend":
        if name not in ("cpu", "warp"):
            raise ValueError(f"a resolved backend is 'cpu' or 'warp', got {name!r}")
        self = super().__new__(cls, name)
        self.requested = requested or name
        return self

    def __reduce__(self):  # pickles (ParallelEnv workers, multiprocessing) with its choice
        return (Backend, (str(self), self.requested))

    @staticmethod
    def check(value: Any, name: str = "backend") -> str:
        """``value`` if it is one of :data:`BACKEND_CHOICES`, else ``ValueError`` naming ``name``
        and the choices. For configs, which resolve ``"auto"`` only where the device is known."""
        if isinstance(value, Backend):
            return value.requested
        if value not in BACKEND_CHOICES:
            raise ValueError(f"{name} must be one of {BACKEND_CHOICES}, got {value!r}")
        return value

    @classmethod
    def parse(cls, value: Any, tasks: str | Sequence[str], device: str | None = None, name: str = "backend") -> "Backend":
        """The backend the choice ``value`` gives for ``tasks`` on ``device``: the one place a
        choice is resolved (a config's, once; the result is passed whole, never parsed again).

        Raises:
            ValueError: ``value`` not in :data:`BACKEND_CHOICES`, or warp for a task that is not
                ported (both messages list the valid choices).
        """
        from clar_rl.envs._tasks import normalize_task
        from clar_rl.envs.warp import WARP_TASKS

        requested = cls.check(value, name)
        tasks = [normalize_task(t) for t in ([tasks] if isinstance(tasks, str) else tasks)]
        unported = [t for t in dict.fromkeys(tasks) if t not in WARP_TASKS]
        if requested == "warp" and unported:
            raise ValueError(f"{name}='warp': task(s) {unported} are not ported to mujoco-warp; ported: "
                             f"{', '.join(WARP_TASKS)} (or use {name}='cpu' / 'auto')")
        if requested != "auto":
            return cls(requested)
        if unported:
            return cls("cpu", "auto")
        from clar_rl.envs._scene import default_render_device

        gpu = str(device if device is not None else default_render_device()).startswith("cuda")
        return cls("warp" if gpu else "cpu", "auto")
