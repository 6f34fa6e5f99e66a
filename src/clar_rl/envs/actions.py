"""The one policy for actions entering a MetaWorld env, on both physics backends.

An action must have the env's action shape exactly (never reshaped) and be finite. Values
outside [-1, 1] are clipped as MetaWorld does. A NaN or inf is refused with an error naming the
world and the step: C MuJoCo would warn, reset the simulation and teleport the hand mid-episode,
mujoco-warp's clamp would read NaN as -1; neither is an action anyone meant.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch

__all__ = ["check_action"]


def check_action(action: torch.Tensor, shape: tuple[int, ...], *, env: str, steps: int | Sequence[int] | torch.Tensor,
                 label: Callable[[int], str | None] | None = None, unit: str = "world") -> torch.Tensor:
    """``action`` if it has ``shape`` and finite values, else ``ValueError``.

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
    if not action.is_floating_point():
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

