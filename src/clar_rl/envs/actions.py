"""The one policy for actions entering a MetaWorld env, on both physics backends.

An action must have the env's action shape exactly (never reshaped) and be finite. Values
outside [-1, 1] are clipped as MetaWorld does. A NaN or inf is refused with an error naming the
world and the step: C MuJoCo would warn, reset the simulation and teleport the hand mid-episode,
mujoco-warp's clamp would read NaN as -1; neither is an action anyone meant.

On mujoco-warp, :func:`apply_action_kernel` applies MetaWorld's action semantics (the clipping
included) to every world in one kernel.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence

import torch

__all__ = ["apply_action_kernel", "check_action"]


def check_action(action: torch.Tensor, shape: tuple[int, ...], *, env: str, steps: int | Sequence[int] | torch.Tensor,
                 label: Callable[[int], str | None] | None = None, unit: str = "world", finite: bool = True
                 ) -> torch.Tensor:
    """``action`` if it has ``shape`` and (unless ``finite`` is off) finite values, else ``ValueError``.

    Args:
        env: what is stepped, for the message (e.g. ``"MetaWorldEnv('reach')"``).
        steps: per world (or one for all), the index of the step this action would take (0 = the first
            after reset).
        label: ``label(i)`` says what identifies world ``i``'s episode (e.g. ``"seed 3"``); called
            only to word an error.
        unit: what a row of a batched action is called (``world``, ``slot``).
    """
    if tuple(action.shape) != tuple(shape):
        raise ValueError(f"{env}: action must have shape {tuple(shape)} (the action spec), got {tuple(action.shape)}; "
                         "actions are never reshaped")
    if not finite or not action.is_floating_point():
        return action
    finite = torch.isfinite(action)
    if bool(finite.all()):  # one host sync per step on a GPU; cheap next to the physics step
        return action
    rows = action.reshape(-1, shape[-1])
    bad = (~finite).reshape(-1, shape[-1]).any(-1).nonzero().flatten().tolist()
    w = bad[0]
    name = None if label is None else label(w)
    where = f"{unit} {w}" if len(shape) > 1 else "the env"
    where += f" ({name})" if name else ""
    more = f"; non-finite in {len(bad)} {unit}s: {bad[:8]}{' ...' if len(bad) > 8 else ''}" if len(bad) > 1 else ""
    raise ValueError(f"{env}: non-finite action {rows[w].tolist()} in {where} at step {int(steps if isinstance(steps, int) else steps[w])}{more}. Actions "
                     "must be finite (values outside [-1, 1] are clipped); check the policy that produced it.")


@functools.cache
def apply_action_kernel():
    """Warp kernel: MetaWorld's ``set_xyz_action`` + ``do_simulation`` ctrl for every world of the
    batched warp env (:class:`~clar_rl.envs.warp.MetaWorldWarpEnv`): ``mocap_pos +=
    clip(a[:3], -1, 1) * scale`` clipped to ``[low, high]``, ``ctrl = [g, -g]`` with ``g = clip(a[3], -1, 1)``."""
    from clar_rl.envs._scene import _warp

    wp = _warp()

    @wp.kernel
    def apply_action(
        action: wp.array2d(dtype=wp.float32),
        scale: wp.float32,
        low: wp.vec3,
        high: wp.vec3,
        mocap_pos: wp.array2d(dtype=wp.vec3),
        ctrl: wp.array2d(dtype=wp.float32),
    ):
        w = wp.tid()
        a0 = wp.clamp(action[w, 0], -1.0, 1.0)
        a1 = wp.clamp(action[w, 1], -1.0, 1.0)
        a2 = wp.clamp(action[w, 2], -1.0, 1.0)
        g = wp.clamp(action[w, 3], -1.0, 1.0)
        p = mocap_pos[w, 0]
        mocap_pos[w, 0] = wp.vec3(
            wp.clamp(p[0] + a0 * scale, low[0], high[0]),
            wp.clamp(p[1] + a1 * scale, low[1], high[1]),
            wp.clamp(p[2] + a2 * scale, low[2], high[2]),
        )
        ctrl[w, 0] = g
        ctrl[w, 1] = -g

    return apply_action
