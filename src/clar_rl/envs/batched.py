"""One switch between the two batched MetaWorld backends: C MuJoCo per env, or mujoco-warp batched.

:func:`make_batched_env` returns an env with ``batch_size=[num_envs]`` and the keys of
:class:`~clar_rl.envs.MetaWorldEnv`, from either backend:

* ``backend="cpu"``: ``SerialEnv`` (``workers=0``) or ``ParallelEnv`` of CPU
  :class:`~clar_rl.envs.MetaWorldEnv` (MuJoCo's C physics), env ``i`` seeded ``seed + i``;
* ``backend="warp"``: one :class:`~clar_rl.envs.warp.MetaWorldWarpEnv` (physics of all
  worlds batched on the device), world ``i`` seeded ``seed + i``: the same initial states as the
  CPU backend's env ``i`` (up to the fast hand reset, see that module);
* ``backend="auto"``: ``"warp"`` when the device is a GPU (``device=None``: Warp sees one) and the
  task is ported, else ``"cpu"``.

:func:`batched_expert` gives the scripted expert for either (the batched torch port: same actions
as MetaWorld's policies, computed on the env's device).
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import partial

from torchrl.envs import EnvBase

from clar_rl.envs.backend import BACKEND_CHOICES, DEFAULT_BACKEND, Backend

__all__ = ["BACKENDS", "batched_expert", "make_batched_env", "resolve_backend"]

#: the physics a caller may ask for (:data:`clar_rl.envs.backend.BACKEND_CHOICES`)
BACKENDS = BACKEND_CHOICES


def resolve_backend(backend: str, task: str | Sequence[str], device: str | None = None) -> str:
    """``"cpu"`` or ``"warp"`` for ``backend`` in :data:`BACKENDS`: :meth:`Backend.parse` (a
    :class:`~clar_rl.envs.backend.Backend`, which is a ``str``).

    Raises:
        ValueError: ``backend`` not a choice, or ``"warp"`` asked for a task that is not ported
            (both messages list the valid choices).
    """
    return Backend.parse(backend, task, device)


def make_batched_env(
    task: str,
    num_envs: int,
    *,
    backend: str | None = None,
    device: str | None = None,
    seed: int = 0,
    max_steps: int = 200,
    workers: int = 0,
    **warp_kwargs,
) -> EnvBase:
    """``num_envs`` MetaWorld envs of ``task`` as one env of ``batch_size=[num_envs]``.

    Args:
        backend: ``"cpu"``, ``"warp"`` or ``"auto"`` (see the module docstring); ``None``:
            :data:`~clar_rl.envs.backend.DEFAULT_BACKEND`.
        device: output device (cpu backend; default ``"cpu"``) or Warp device (warp backend;
            default: GPU if Warp sees one).
        seed: env ``i`` is seeded ``seed + i`` on both backends.
        workers: cpu backend only: 0 steps the envs in this process (``SerialEnv``), k > 0 in k
            ``ParallelEnv`` processes (``num_envs`` must then be a multiple of k).
        warp_kwargs: passed to :class:`~clar_rl.envs.warp.MetaWorldWarpEnv`.
    """
    from torchrl.envs import ParallelEnv, SerialEnv

    from clar_rl.envs.metaworld_env import make_metaworld_env

    backend = resolve_backend(DEFAULT_BACKEND if backend is None else backend, task, device)
    if backend == "warp":
        from clar_rl.envs.warp import MetaWorldWarpEnv

        return MetaWorldWarpEnv(task, num_envs, device=device, seed=seed, max_steps=max_steps, **warp_kwargs)
    if warp_kwargs:
        raise ValueError(f"options {sorted(warp_kwargs)} only apply to backend='warp'")
    dev = device or "cpu"
    makers = [partial(make_metaworld_env, task, seed=seed + i, max_steps=max_steps) for i in range(num_envs)]
    if workers <= 0:
        return SerialEnv(num_envs, makers, device=dev)
    if num_envs % workers:
        raise ValueError(f"num_envs={num_envs} must be a multiple of workers={workers}")
    per = num_envs // workers
    groups = [partial(SerialEnv, per, makers[w * per : (w + 1) * per]) for w in range(workers)]
    return ParallelEnv(workers, groups, device=dev)


def batched_expert(task: str):
    """The scripted expert of ``task`` for a batched env: the torch port
    (:class:`~clar_rl.envs.experts.BatchedScriptedExpert`, every task has one; the same
    actions as MetaWorld's numpy policies, computed on the env's device)."""
    from clar_rl.envs.experts import BatchedScriptedExpert

    return BatchedScriptedExpert(task)
