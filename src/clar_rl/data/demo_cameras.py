"""Demo clouds rendered from randomised cameras (``DemoConfig.camera_randomization``): every camera
is orbited about the workspace centre on the table (:func:`default_target`) by offsets
:meth:`clar_rl.ops.CameraRandomization.draw` draws from the episode's own seed, once per episode or
every step, so an episode's cameras follow from the set's identity and its ``seed`` alone
(:func:`episode_camera_poses`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch

from clar_rl.ops import CameraRandomization, orbit_poses


def default_target() -> tuple[float, float, float]:
    """Centre of the default workspace box in x, y, on the table top (z = 0): the point moved
    cameras orbit (also in :mod:`clar_rl.experiments.camera_sweep`)."""
    from clar_rl.envs import WORKSPACE_DEFAULT

    low, high = WORKSPACE_DEFAULT["low"], WORKSPACE_DEFAULT["high"]
    return ((low[0] + high[0]) / 2, (low[1] + high[1]) / 2, 0.0)


def episode_camera_poses(rand: CameraRandomization, task: str, seed: int, cameras: Sequence[str],
                         steps: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The cameras of one episode (``task`` from ``seed``): offsets ``(steps, C, 3)`` (azimuth deg,
    elevation deg, distance scale), ``xpos (steps, C, 3)`` and ``xmat (steps, C, 3, 3)`` float64
    world poses in MuJoCo's convention, C = ``cameras`` in order.

    Raises ``ValueError`` (naming ``camera_randomization.elevation_deg``) when a drawn elevation would
    turn a camera over the pole."""
    from clar_rl.envs import task_model
    from clar_rl.transforms import model_camera_pose

    target = torch.tensor(default_target(), dtype=torch.float64)
    offsets = rand.draw(seed, steps, len(cameras))
    xpos, xmat = [], []
    for c, name in enumerate(cameras):
        p0, m0 = model_camera_pose(task_model(task), name)[:2]
        try:
            p, m = orbit_poses(p0, m0, target, offsets[:, c, 0], offsets[:, c, 1], offsets[:, c, 2])
        except ValueError as err:
            raise ValueError(f"camera_randomization.elevation_deg={list(rand.elevation_deg)} turns camera "
                             f"{cameras[c]!r} over the pole: {err}") from None
        xpos.append(p)
        xmat.append(m)
    return offsets, torch.stack(xpos, 1), torch.stack(xmat, 1)


class CameraSchedule:
    """The cameras of one collection round: every slot's poses (``tasks``, ``seeds``: each slot's, in
    pool order) at every step, set on a :class:`~clar_rl.rollout.TaskPool` before each observation.
    Build the pool with ``camera_poses=schedule.pool_poses``, call ``apply(pool, 0)`` before the
    rollout and pass :meth:`on_step` as its ``on_step``."""

    def __init__(self, rand: CameraRandomization, tasks: Sequence[str], seeds: Sequence[int],
                 cameras: Sequence[str], steps: int) -> None:
        self.rand, self.cameras, self.steps = rand, list(cameras), int(steps)
        per_slot = [episode_camera_poses(rand, t, s, cameras, steps) for t, s in zip(tasks, seeds)]
        self.xpos = torch.stack([p[1] for p in per_slot])  # (E, T, C, 3)
        self.xmat = torch.stack([p[2] for p in per_slot])  # (E, T, C, 3, 3)
        # any valid pose: it only makes the pool's chains carry an override (the rows replace it)
        self.pool_poses = {c: (self.xpos[0, 0, i], self.xmat[0, 0, i]) for i, c in enumerate(self.cameras)}

    def apply(self, pool, t: int) -> None:
        """Set every slot's cameras of step ``t`` on ``pool``."""
        pool.set_slot_camera_poses(self.xpos[:, t], self.xmat[:, t])

    def on_step(self, pool) -> Callable[[int, object], None] | None:
        """``TaskPool.rollout``'s ``on_step`` (called after the policy acted at step t): the cameras of
        step t + 1 (per step); ``None`` per episode (nothing changes within an episode)."""
        if self.rand.per != "step":
            return None

        def next_step(t: int, _td) -> None:
            if t + 1 < self.steps:
                self.apply(pool, t + 1)

        return next_step
