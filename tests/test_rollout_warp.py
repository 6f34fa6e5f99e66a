"""TaskPool on the warp backend (mujoco-warp on Warp's CPU device) against the cpu backend.

Same seeds, same slots: the same initial states and clouds, the same expert episodes (up to
float32 physics), the same rollout contract. Pools of 3 slots over 2 tasks, 48x48 renders.
"""

from __future__ import annotations

import pytest
import torch

from clar_rl.core import keys
from clar_rl.envs.experts import TaskExperts
from clar_rl.envs import make_metaworld_env
from clar_rl.envs.backend import Backend
from clar_rl.envs.warp import MetaWorldWarpEnv, shutdown_reset_workers
from clar_rl.rollout import TaskPool, WarpPhysics, eval_seeds
from clar_rl.transforms import CloudSpec

SMALL = dict(cloud=CloudSpec(cameras=("corner",), height=48, width=48, num_points=128), device="cpu")
# two tasks interleaved, the two reach slots with different seeds (slot order is visible)
TASKS = ["reach", "lever-pull", "reach"]
SEEDS = [eval_seeds("reach", 2)[1], eval_seeds("lever-pull", 1)[0], eval_seeds("reach", 1)[0]]
# the reach expert succeeds at steps 37 and 44 from these seeds (C MuJoCo); lever-pull needs ~80
STEPS = 46
# documented bound of the warp env's fast hand reset for these tasks (< 1e-4; exact reset: 0)
FAST_RESET_TOL = 1e-4


@pytest.fixture(scope="module")
def pools():
    cpu = TaskPool(TASKS, max_steps=STEPS, backend=Backend("cpu"), **SMALL)
    warp = TaskPool(TASKS, max_steps=STEPS, backend=Backend("warp"), **SMALL)
    yield cpu, warp
    cpu.close()
    warp.close()


def test_warp_pool_reset_equals_cpu_pool(pools):
    cpu, warp = pools
    assert (cpu.backend, warp.backend) == ("cpu", "warp")
    a, b = cpu.reset(SEEDS), warp.reset(SEEDS)
    assert set(a.keys(True, True)) == set(b.keys(True, True))
    for key in a.keys(True, True):
        assert b.get(key).shape == a.get(key).shape and b.get(key).dtype == a.get(key).dtype, key
        assert b.get(key).device == a.get(key).device, key
    torch.testing.assert_close(b[keys.STATE], a[keys.STATE], rtol=0, atol=FAST_RESET_TOL)
    torch.testing.assert_close(b[keys.ROBOT_STATE], a[keys.ROBOT_STATE], rtol=0, atol=FAST_RESET_TOL)
    assert torch.equal(b[keys.TASK_ID], a[keys.TASK_ID]) and not b[keys.SUCCESS].any()
    # slots really differ (a slot mix-up would show below): the two reach slots start apart
    assert (a[keys.STATE][0] - a[keys.STATE][2]).abs().max() > 0.01
    # the same render pipeline on poses equal up to float32 kinematics: the same points, in the same
    # order, well within a millimetre (a wrong slot or world moves them by centimetres)
    assert torch.equal(b[keys.POINT_CLOUD_NUM_VALID], a[keys.POINT_CLOUD_NUM_VALID])
    assert (b[keys.POINT_CLOUD] - a[keys.POINT_CLOUD]).abs().max().item() < 1e-3
    exact = WarpPhysics(warp.groups, 2, reset_workers=0, exact_reset=True, device="cpu")
    try:
        raw = exact.reset(SEEDS)
        for task, idx in warp.groups.items():
            torch.testing.assert_close(raw[task][keys.STATE], a[keys.STATE][idx], rtol=0, atol=1e-6)
    finally:
        exact.close()


def test_warp_pool_expert_rollout_keeps_slot_order(pools):
    cpu, warp = pools
    steps_seen, bar = [], _Counter()
    # the pool's expert: MetaWorld's numpy policies on cpu, their torch port on warp
    assert [type(e).__name__ for e in cpu.expert().experts + warp.expert().experts] == \
        ["ScriptedExpert"] * 2 + ["BatchedScriptedExpert"] * 2
    ref = cpu.rollout(cpu.expert(), SEEDS, STEPS, record=[keys.STATE, "action"])
    res = warp.rollout(
        warp.expert(), SEEDS, STEPS, record=[keys.STATE, "action"],
        on_step=lambda t, td: steps_seen.append((t, td.get("action").shape)), progress=bar,
    )
    assert res.tasks == TASKS and res.seeds == SEEDS and res.steps == STEPS
    assert res.success.shape == (3,) and res.success.dtype == torch.bool
    assert res.first_success.shape == (3,) and res.first_success.dtype == torch.int64
    assert res.records[keys.STATE].shape == (STEPS, 3, 39) and res.records["action"].shape == (STEPS, 3, 4)
    assert res.records[keys.STATE].device.type == "cpu"
    assert steps_seen == [(t, (3, 4)) for t in range(STEPS)] and bar.n == STEPS
    # both reach slots succeed, lever-pull not yet, on both backends, within a step or two
    assert res.success.tolist() == ref.success.tolist() == [True, False, True]
    assert (res.first_success - ref.first_success).abs().max() <= 2
    # the same episodes slot by slot: free-space reaching tracks C MuJoCo to ~1e-4 m
    assert (res.records[keys.STATE] - ref.records[keys.STATE]).abs().max().item() < 1e-2
    # the torch-port experts acted exactly as MetaWorld's numpy policies on the same states
    flat = res.records[keys.STATE].reshape(-1, 39)
    tid = warp.task_index.repeat(STEPS)
    numpy_actions = TaskExperts(warp.task_names)(_td(flat, tid))["action"]
    assert torch.equal(res.records["action"].reshape(-1, 4), numpy_actions)
    # per_task keeps the slots of a task together, in slot order
    per = res.per_task()
    assert per["reach"]["seeds"] == [SEEDS[0], SEEDS[2]] and per["lever-pull"]["n"] == 1


def test_set_world_seeds_gives_metaworld_initial_states_and_drops_prefetch():
    seeds = [13, 5]
    env = MetaWorldWarpEnv("reach", 2, device="cpu", seed=0, render_state=False, exact_reset=True, reset_workers=1)
    try:
        env.reset()  # the reset worker now prefetches both worlds' next draws of seeds 0 and 1
        env.set_world_seeds(seeds)
        assert env.seeds == seeds
        state = env.reset()[keys.STATE]
        env.set_world_seeds(seeds)
        assert torch.equal(env.reset()[keys.STATE], state)  # the same again, whatever came before
        for i, s in enumerate(seeds):
            cpu = make_metaworld_env("reach", seed=s)
            torch.testing.assert_close(state[i], cpu.reset()[keys.STATE], rtol=0, atol=1e-6)
            cpu.close()
        with pytest.raises(ValueError, match="one seed per world \\(2\\), got 3"):
            env.set_world_seeds([1, 2, 3])
        with pytest.raises(ValueError, match=">= 0.*-4"):
            env.set_world_seeds([1, -4])
    finally:
        env.close()
        shutdown_reset_workers()


def test_backend_choice_and_errors(monkeypatch):
    import clar_rl.envs.warp._tasks as wt

    monkeypatch.delitem(wt.WARP_TASKS, "hammer")  # as if hammer were not ported
    with pytest.raises(ValueError, match="'cpu', 'warp', 'auto'.*bogus"):
        Backend.parse("bogus", ["reach"])
    with pytest.raises(ValueError, match="hammer.*not ported.*ported: reach"):
        Backend.parse("warp", ["reach", "hammer"])
    # one backend per pool: auto takes warp only where the device is a GPU and every task is ported
    assert Backend.parse("auto", ["reach", "lever-pull"], "cuda:0") == "warp"
    assert Backend.parse("auto", ["reach", "hammer"], "cuda:0") == "cpu"
    assert Backend.parse("auto", ["reach"], "cpu") == "cpu"
    with TaskPool(["reach"], backend=Backend.parse("auto", ["reach"], "cpu"), max_steps=2, **SMALL) as pool:
        assert pool.backend == "cpu"  # the render device is the CPU


def test_small_warp_pools_reset_in_process_large_ones_use_workers(monkeypatch):
    """Every rollout re-seeds (dropping prefetched resets), so a small pool's reset workers would
    only add their spawn time; num_workers becomes reset workers from WARP_RESET_WORKERS_FROM slots."""
    import clar_rl.rollout as rollout

    with TaskPool(["reach", "lever-pull"], backend=Backend("warp"), num_workers=8, max_steps=2, **SMALL) as pool:
        assert {t: e._reset_workers for t, e in pool.physics.envs.items()} == {"reach": 0, "lever-pull": 0}
    made = []

    class RecordingPhysics:  # records what the pool asks of the warp envs, builds none
        def __init__(self, groups, max_steps, **kw):
            made.append(kw)

        def close(self):
            pass

    monkeypatch.setattr(rollout, "WARP_RESET_WORKERS_FROM", 2)
    monkeypatch.setattr(rollout, "WarpPhysics", RecordingPhysics)
    with TaskPool(["reach", "reach", "lever-pull"], backend=Backend("warp"), num_workers=8, max_steps=2, **SMALL):
        assert made[0]["reset_workers"] == 4  # 8 workers shared by the 2 tasks


def test_demo_collection_on_warp_records_the_backend(tmp_path):
    from clar_rl.data.demos import DemoConfig, collect_demos, load_demos
    from clar_rl.storage.manifest import read_manifest

    out = tmp_path / "demos"
    cfg = DemoConfig(tasks=["reach"], out_dir=str(out), episodes=1, steps=60, envs_per_task=2, backend="warp",
                     cameras=["corner"], height=48, width=48, num_points=128, device="cpu")
    assert collect_demos(cfg, progress=False)["reach"]["kept"] == 1
    assert read_manifest(out)["identity"]["backend"] == "warp"
    data = load_demos(out, "reach", num_episodes=1, expect={"backend": "warp"})
    assert data.get(keys.POINT_CLOUD).shape == (1, 60, 128, 3) and data.get(keys.SUCCESS)[0, -1]
    # the stored actions are MetaWorld's numpy expert's on the stored (mujoco-warp) states
    state = data.get(keys.STATE)[0]
    ref = TaskExperts(["reach"])(_td(state, torch.zeros(60, dtype=torch.int64)))["action"]
    assert torch.equal(data.get("action")[0], ref)


class _Counter:
    def __init__(self):
        self.n = 0

    def update(self, k):
        self.n += k


def _td(state, tid):
    from tensordict import TensorDict

    return TensorDict({keys.STATE: state, keys.TASK_ID: tid}, batch_size=[state.shape[0]])


def test_render_in_place_gives_the_render_state_images():
    """RenderRGBD reading a warp env's data in place (appended to the env, or bound to it) renders
    the very images it renders from that env's render_state copy, and needs no render_state."""
    from torchrl.envs import TransformedEnv

    from clar_rl.transforms import RenderRGBD, point_cloud_transforms

    cams = ["corner", "corner2"]
    env = MetaWorldWarpEnv("lever-pull", 2, device="cpu", seed=5, render_state=True)
    try:
        td = env.reset()
        td["action"] = torch.tensor([[0.5, -0.3, 0.2, 1.0], [-1.0, 0.4, 0.0, -1.0]])
        td = env.step(td)["next"]
        spec = CloudSpec(cameras=cams, height=40, width=40)
        copy = RenderRGBD("lever-pull", spec, segmentation=True, device="cpu", source="render_state")
        bound = RenderRGBD("lever-pull", spec, segmentation=True, device="cpu", source="env").bind_env(env)
        a, b = copy(td.clone()), bound(td.exclude(keys.RENDER_STATE))
        for cam in cams:
            for k in (keys.RGB, keys.DEPTH, keys.SEGMENTATION, keys.INTRINSICS, keys.EXTRINSICS):
                assert torch.equal(a[keys.CAMERAS, cam, k], b[keys.CAMERAS, cam, k]), (cam, k)
        assert "source='env'" in repr(bound)
        from clar_rl.envs import task_model

        site_label = task_model("lever-pull").ngeom  # sites are drawn in place too (lever-pull's goal)
        assert any(bool((a[keys.CAMERAS, c, keys.SEGMENTATION] >= site_label).any()) for c in cams)
        with pytest.raises(ValueError, match="renders the 2 worlds of its env.*batch \\(1,\\)"):
            bound(td[:1].exclude(keys.RENDER_STATE))
    finally:
        env.close()
    # appended to the env: the parent's base env is found; the env writes no render_state
    env = MetaWorldWarpEnv("reach", 2, device="cpu", seed=5, render_state=False)
    chain = point_cloud_transforms("reach", CloudSpec(cameras=("corner",), height=40, width=40, num_points=64), device="cpu")
    chain[0].source = "env"
    tenv = TransformedEnv(env, chain)
    try:
        out = tenv.reset()
        assert keys.RENDER_STATE not in out.keys() and out[keys.POINT_CLOUD].shape == (2, 64, 3)
        assert chain[0].source_env() is env
        ref = MetaWorldWarpEnv("reach", 2, device="cpu", seed=5, render_state=True)
        ref_chain = point_cloud_transforms("reach", CloudSpec(cameras=("corner",), height=40, width=40, num_points=64), device="cpu")
        torch.testing.assert_close(ref_chain(ref.reset())[keys.POINT_CLOUD], out[keys.POINT_CLOUD], rtol=0, atol=0)
        ref.close()
    finally:
        tenv.close()
    with pytest.raises(RuntimeError, match="source='env'.*TransformedEnv.*bind_env"):
        RenderRGBD("reach", CloudSpec(height=8, width=8), device="cpu", source="env")(td)
    with pytest.raises(ValueError, match="source must be one of.*'env'.*bogus"):
        RenderRGBD("reach", CloudSpec(height=8, width=8), device="cpu", source="bogus")
    with pytest.raises(TypeError, match="MetaWorldWarpEnv"):
        RenderRGBD("reach", CloudSpec(height=8, width=8), device="cpu").bind_env(make_metaworld_env("reach"))


def test_pool_rendering_in_place_equals_render_state_pool(pools):
    _, warp = pools
    assert not warp.render_in_place  # Warp's CPU device: render_state path by default
    with TaskPool(TASKS, max_steps=STEPS, backend=Backend("warp"), render_in_place=True, **SMALL) as inplace:
        assert inplace.render_in_place and all(env.write_render_state is False for env in inplace.physics.envs.values())
        a, b = warp.reset(SEEDS), inplace.reset(SEEDS)
        torch.testing.assert_close(a[keys.POINT_CLOUD], b[keys.POINT_CLOUD], rtol=0, atol=0)
        act = torch.tensor([[0.3, 0.2, -0.1, 1.0]]).expand(3, 4)
        a, b = warp.step(act), inplace.step(act)
        torch.testing.assert_close(a[keys.POINT_CLOUD], b[keys.POINT_CLOUD], rtol=0, atol=0)
