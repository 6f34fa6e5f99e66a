"""clar_rl.rollout: seeds, success at any step, batched == one-by-one, multi-task padding."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from clar_rl.core import keys
from clar_rl.envs.experts import TaskExperts
from clar_rl.envs import ALL_TASKS, EVAL_TASKS
from clar_rl.envs.backend import Backend
from clar_rl.rollout import (DEMO_SEED_RANGE, EVAL_SEED_RANGE, SEEDS_PER_TASK, VAL_SEED_RANGE, TaskPool, demo_seeds,
                             eval_seeds, val_seeds)
from clar_rl.transforms import CloudSpec

SMALL = dict(cloud=CloudSpec(cameras=("corner",), height=48, width=48, num_points=128), device="cpu")


def test_eval_seeds_never_overlap_demo_or_validation_seeds():
    assert set(DEMO_SEED_RANGE).isdisjoint(EVAL_SEED_RANGE)
    assert set(VAL_SEED_RANGE).isdisjoint(set(DEMO_SEED_RANGE) | set(EVAL_SEED_RANGE))
    demo = {s for t in ALL_TASKS for s in demo_seeds(t, SEEDS_PER_TASK)}
    ev = {s for t in ALL_TASKS for s in eval_seeds(t, SEEDS_PER_TASK)}
    val = {s for t in ALL_TASKS for s in val_seeds(t, SEEDS_PER_TASK)}
    assert demo.isdisjoint(ev) and val.isdisjoint(demo | ev)
    assert len(demo) == len(ev) == len(val) == len(ALL_TASKS) * SEEDS_PER_TASK  # no two tasks share seeds either
    assert demo_seeds("reach", 3, offset=2) == demo_seeds("reach-v3", 5)[2:]
    with pytest.raises(ValueError, match="seed indices"):
        eval_seeds("reach", 2, offset=SEEDS_PER_TASK - 1)


class _StubPool(TaskPool):
    """TaskPool's rollout loop over a stub env: slot 0 succeeds at step 3 only, slot 1 never."""

    def __init__(self, success_step: int = 3):
        self.num_slots, self.max_steps, self.tasks = 2, 10, ["reach", "reach"]
        self.success_step, self.t = success_step, 0

    def _obs(self, success):
        return TensorDict({keys.SUCCESS: torch.tensor([[success], [False]]), keys.STATE: torch.zeros(2, 39)},
                          batch_size=[2])

    def reset(self, seeds):
        self.t = 0
        return self._obs(False)

    def step(self, action, active=None, render_slots=None):
        self.t += 1
        return self._obs(self.t == self.success_step + 1)  # outcome of step index success_step


def _zero_policy(td):
    td.set("action", torch.zeros(td.batch_size[0], 4))
    return td


def test_success_counts_at_any_step():
    res = _StubPool(success_step=3).rollout(_zero_policy, [0, 1], 10)
    assert res.success.tolist() == [True, False]  # success at one middle step only still counts
    assert res.first_success.tolist() == [3, -1]
    assert res.steps == 10
    early = _StubPool(success_step=3).rollout(_zero_policy, [0, 1], 10, stop_when_all_succeeded=True)
    assert early.steps == 10  # slot 1 never succeeds: no early stop


def test_stop_when_all_succeeded_stops_early():
    class AllPool(_StubPool):
        def _obs(self, success):
            return TensorDict({keys.SUCCESS: torch.tensor([[success], [success]]), keys.STATE: torch.zeros(2, 39)}, [2])

    res = AllPool(success_step=2).rollout(_zero_policy, [0, 1], 10, stop_when_all_succeeded=True)
    assert res.steps == 3 and res.success.all()


def test_batched_rollout_equals_one_by_one_and_mixed_tasks():
    """Same seeds give the same episodes (states, clouds, successes) in a batch of mixed tasks
    (padded render_state) as alone, in-process and through ParallelEnv workers."""
    tasks = ["reach", "lever-pull", "reach"]
    seeds = [eval_seeds(t, 3)[i] for i, t in enumerate(tasks)]
    rec = [keys.STATE, keys.POINT_CLOUD, "action"]
    with TaskPool(tasks, num_workers=2, max_steps=6, **SMALL, backend=Backend("cpu")) as pool:
        batched = pool.rollout(TaskExperts(pool.task_names), seeds, 6, record=rec)
    assert batched.records[keys.POINT_CLOUD].shape == (6, 3, 128, 3)
    for i, (t, s) in enumerate(zip(tasks, seeds)):
        with TaskPool([t], num_workers=1, max_steps=6, **SMALL, backend=Backend("cpu")) as one:
            alone = one.rollout(TaskExperts(one.task_names), [s], 6, record=rec)
        assert torch.equal(alone.success, batched.success[i:i + 1])
        torch.testing.assert_close(alone.records[keys.STATE][:, 0], batched.records[keys.STATE][:, i])
        torch.testing.assert_close(alone.records[keys.POINT_CLOUD][:, 0], batched.records[keys.POINT_CLOUD][:, i])
    # different seeds really give different episodes
    assert not torch.equal(batched.records[keys.STATE][0, 0], batched.records[keys.STATE][0, 2])


def test_reset_needs_one_seed_per_slot():
    with TaskPool(["reach"], max_steps=2, **SMALL, backend=Backend("cpu")) as pool:
        with pytest.raises(ValueError, match="one seed per slot"):
            pool.reset([1, 2])
        with pytest.raises(ValueError, match="steps must be in"):
            pool.rollout(_zero_policy, [1], 5)


def test_eval_tasks_are_known():
    assert all(t in ALL_TASKS for t in EVAL_TASKS)
