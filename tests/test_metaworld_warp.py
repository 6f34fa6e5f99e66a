"""MetaWorldWarpEnv (MetaWorld physics batched on mujoco-warp) against MetaWorld on MuJoCo's C engine.

Everything runs on Warp's CPU device with 1-10 worlds.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from clar_rl.core import keys
from clar_rl.envs import make_metaworld_env
from clar_rl.envs.experts import ScriptedExpert
from clar_rl.envs.experts import BatchedScriptedExpert, batched_expert_action
from clar_rl.envs import EVAL_TASKS
from clar_rl.envs.warp import (
    TOUCHING_KINDS as _TOUCHING_KINDS,
    WARP_TASKS,
    MetaWorldWarpEnv,
    matrix_to_quat_scipy,
    shutdown_reset_workers,
    touching_main_object,
)

# Largest |warp - C| of hand and object positions (metres) over 50 expert steps from the same
# initial state, measured here on seeds 0 and 1, with about 2x margin. Free-space reaching tracks to
# ~1e-5 m; contact-rich pushes/grasps (sweep-into, peg-unplug-side) drift to ~1 cm by step 50:
# float32 (warp) vs float64 (C) contact solutions amplify.
TRACKING_TOL = {
    "reach": 1e-3, "lever-pull": 1e-3, "handle-pull": 1e-3, "peg-unplug-side": 3e-2, "dial-turn": 3e-3,
    "hammer": 3e-3, "sweep-into": 3e-2, "bin-picking": 1e-3, "push-wall": 3e-3, "box-close": 1e-2,
    "assembly": 2e-3, "hand-insert": 1e-2, "shelf-place": 1e-2, "pick-place-wall": 1e-3, "disassemble": 3e-3,
    "door-close": 1e-3, "door-lock": 1e-3, "door-open": 3e-3, "door-unlock": 1e-3, "drawer-close": 1e-3,
    "drawer-open": 1e-3, "faucet-close": 2e-3, "faucet-open": 1e-3, "window-close": 1e-3, "window-open": 1e-3,
    # measured (seeds 0, 1): basketball 1.4e-4, peg-insert-side 1.7e-5, pick-out-of-hole 1.4e-4, pick-place
    # 1.8e-4, plate-slide 1.2e-5, plate-slide-back 1.0e-5, plate-slide-back-side 9.2e-6 (the pucks with
    # their flush_geoms margin; 4e-2 without), plate-slide-side 1.3e-3 (the closed gripper's push
    # switches between 1 and 3 contacts); 1e-3 is the floor, as above
    "basketball": 1e-3, "peg-insert-side": 1e-3, "pick-out-of-hole": 1e-3, "pick-place": 1e-3,
    "plate-slide": 1e-3, "plate-slide-back": 1e-3, "plate-slide-back-side": 1e-3, "plate-slide-side": 3e-3,
    # measured (seeds 0, 1): button-press 5.0e-4, button-press-topdown 2.9e-5, button-press-topdown-wall
    # 2.9e-5, button-press-wall 1.4e-5, coffee-button 4.5e-5, coffee-push 1.4e-4, handle-press 1.8e-5,
    # handle-press-side 3.6e-5, handle-pull-side 1.6e-5; 1e-3 is the floor, as above (Warp's CPU code
    # is compiled for the host CPU: last bits may differ on another machine)
    "button-press": 1e-3, "button-press-topdown": 1e-3, "button-press-topdown-wall": 1e-3,
    "button-press-wall": 1e-3, "coffee-button": 1e-3, "coffee-push": 1e-3, "handle-press": 1e-3,
    "handle-press-side": 1e-3, "handle-pull-side": 1e-3,
    # seed 0 (the test's): 2e-5. Seed 1 leaves this bound at step 37: mujoco-warp's float32 GJK/EPA
    # returns a phantom 0.76 m deep mug/table contact (cylinder resting flat on the table box; C
    # MuJoCo's float64 collider gives the 4 shallow contacts at the identical state, and perturbing
    # that state by ~1e-6 m makes the phantom rare) and the mug is thrown off the table.
    "coffee-pull": 1e-3,
    # measured (seeds 0, 1): push 3.0e-4, push-back 2.0e-5, reach-wall 2.1e-5, soccer 1.6e-4, stick-pull
    # 1.8e-4, stick-push 6.1e-5, sweep 2.1e-5; 1e-3 is the floor, as above
    "push": 1e-3, "push-back": 1e-3, "reach-wall": 1e-3, "soccer": 1e-3, "stick-pull": 1e-3, "stick-push": 1e-3,
    "sweep": 1e-3,
}


def _cpu_rollout_pair(task: str, seed: int, steps: int):
    """Warp env (1 world, exact reset) and C env from the same seed, stepped with the C side's expert."""
    env = MetaWorldWarpEnv(task, 1, device="cpu", seed=seed, exact_reset=True)
    cpu = make_metaworld_env(task, seed=seed)
    expert = ScriptedExpert(task)
    td, ctd = env.reset(), cpu.reset()
    yield 0, td, ctd
    for k in range(steps):
        action = expert(ctd.select(keys.STATE))["action"]
        td["action"] = action[None]
        td = env.step(td)["next"]
        ctd["action"] = action
        ctd = cpu.step(ctd)["next"]
        yield k + 1, td, ctd
    cpu.close()


# Run by default: the 15 tasks the tables evaluate and six more (coffee-pull's phantom mug contact,
# a puck with flush margins, plate-slide-side's 1-3 contact switching, a hinged door, a thrown ball,
# and button-press of the multi-task and perspective tables); the other 29 are slow (README).
TRACKED_BY_DEFAULT = set(EVAL_TASKS) | {"coffee-pull", "plate-slide-back-side", "plate-slide-side", "basketball",
                                        "door-open", "button-press"}


@pytest.mark.parametrize("task", [t if t in TRACKED_BY_DEFAULT else pytest.param(t, marks=pytest.mark.slow)
                                  for t in WARP_TASKS])
def test_tracks_c_mujoco_for_50_steps(task):
    hand = obj = 0.0
    for k, td, ctd in _cpu_rollout_pair(task, seed=0, steps=50):
        w, c = td[keys.STATE][0], ctd[keys.STATE]
        if k == 0:
            torch.testing.assert_close(w, c, rtol=0, atol=1e-6)  # same initial state
        hand = max(hand, (w[:3] - c[:3]).abs().max().item())
        obj = max(obj, (w[4:7] - c[4:7]).abs().max().item())
        assert td[keys.ROBOT_STATE].shape == (1, 4)
    tol = TRACKING_TOL[task]
    assert hand <= tol and obj <= tol, f"{task}: hand {hand:.2e}, object {obj:.2e} > {tol:.0e}"


def test_static_fixture_poses_follow_reset_edits():
    """lever-pull moves a world-welded fixture (body_pos) at reset; mujoco-warp computes such
    geoms' poses only in make_data, so the env must upload them (else phantom contacts)."""
    env = MetaWorldWarpEnv("lever-pull", 2, device="cpu", seed=3, exact_reset=True)
    td = env.reset()
    for i in range(2):
        cpu = make_metaworld_env("lever-pull", seed=3 + i)
        ctd = cpu.reset()
        torch.testing.assert_close(
            td[keys.RENDER_STATE, keys.GEOM_XPOS][i], ctd[keys.RENDER_STATE, keys.GEOM_XPOS], rtol=0, atol=1e-5
        )
        cpu.close()
    td["action"] = torch.zeros(2, 4)
    env.step(td)
    assert int(env.warp_data.nacon.numpy()[0]) == 0  # the idle robot touches nothing


def _recorded(task: str, seed: int, steps: int = 200):
    """States of a C-MuJoCo expert episode with MetaWorld's success and what success reads."""
    cpu = make_metaworld_env(task, seed=seed)
    mw = cpu.metaworld_env
    expert = ScriptedExpert(task)
    td = cpu.reset()
    attrs = {a: torch.as_tensor(np.asarray(getattr(mw, a), dtype=np.float32).reshape(-1))
             for a in WARP_TASKS[task].reset_attrs}
    rec = {k: [] for k in ("state", "success", "target", "tcp", "qpos", "site_xpos", "touching")}
    touching = isinstance(WARP_TASKS[task].success, _TOUCHING_KINDS)
    for _ in range(steps):
        td = cpu.step(expert(td))["next"]
        rec["state"].append(td[keys.STATE].double())
        rec["success"].append(bool(td[keys.SUCCESS]))
        rec["target"].append(torch.as_tensor(np.array(mw._target_pos)))
        rec["tcp"].append(torch.as_tensor(np.array(mw.tcp_center)))
        rec["qpos"].append(torch.as_tensor(np.array(cpu.mj_data.qpos)))
        rec["site_xpos"].append(torch.as_tensor(np.array(cpu.mj_data.site_xpos)))
        # only where success reads it (hammer's and assembly's _get_id_main_object call a removed
        # mujoco API)
        rec["touching"].append(bool(mw.touching_main_object) if touching else False)
    cpu.close()
    out = {k: (torch.tensor(v) if k in ("success", "touching") else torch.stack(v)) for k, v in rec.items()}
    out["reset_attrs"] = {a: v.expand(steps, -1) for a, v in attrs.items()}
    return out


# Seeds of the recorded episodes: 0..2, more where MetaWorld's expert fails all three (push-back:
# it fails seeds 0-2 and succeeds first on seed 3; 5 of seeds 0..11 and 13 of 20 from seed 1000).
SUCCESS_SEEDS = {"push-back": range(4)}


@pytest.mark.parametrize("task", WARP_TASKS)
def test_success_equals_metaworld_on_recorded_states(task):
    env = MetaWorldWarpEnv(task, 1, device="cpu", seed=0)
    seen = set()
    for seed in SUCCESS_SEEDS.get(task, range(3)):
        rec = _recorded(task, seed)
        ours = env.success_from(rec["state"], rec["target"],
                                {"tcp": rec["tcp"], "qpos": rec["qpos"], "site_xpos": rec["site_xpos"],
                                 "reset_attrs": rec["reset_attrs"], "touching": rec["touching"]})
        assert torch.equal(ours, rec["success"]), f"{task} seed {seed}: success differs at steps " \
            f"{torch.nonzero(ours != rec['success']).flatten().tolist()}"
        seen |= set(rec["success"].tolist())
        if seen == {True, False}:
            break
    assert seen == {True, False}, f"{task}: recorded episodes never showed both outcomes"


def test_touching_main_object_equals_metaworld_on_c_states():
    """stick-push's success reads MetaWorld's touching_main_object (contact forces of both pads on
    the stick): the env's own value, from mujoco-warp's contacts after a forward at C MuJoCo's
    states of an expert episode (one state per world), equals MetaWorld's at every step."""
    task, steps = "stick-push", 200
    cpu = make_metaworld_env(task, seed=0)
    mw, expert = cpu.metaworld_env, ScriptedExpert(task)
    fields = ("qpos", "qvel", "mocap_pos", "mocap_quat", "ctrl", "qacc_warmstart")
    states, touching = {f: [] for f in fields}, []
    td = cpu.reset()
    for _ in range(steps):
        td = cpu.step(expert(td))["next"]
        for f in fields:
            states[f].append(np.array(getattr(cpu.mj_data, f)))
        touching.append(bool(mw.touching_main_object))
    cpu.close()
    env = MetaWorldWarpEnv(task, steps, device="cpu", render_state=False)
    env.set_world_seeds([0] * steps)  # every world: seed 0's reset (the same model edits)
    env.reset()
    for f, v in states.items():
        env._v[f].copy_(torch.as_tensor(np.stack(v), dtype=torch.float32).reshape(env._v[f].shape))
    env._run(lambda stream: env._after_step())
    ref = torch.tensor(touching)
    assert ref.any() and not ref.all()
    assert torch.equal(touching_main_object(env._contact_v, env._touch_geoms, steps, env.device), ref)


def test_matrix_to_quat_matches_scipy():
    from scipy.spatial.transform import Rotation

    rots = Rotation.random(200, random_state=0)
    mats = rots.as_matrix()
    mats[:3] = np.eye(3)  # trace branch
    mats[3] = Rotation.from_euler("x", 179.9, degrees=True).as_matrix()  # diagonal branches
    mats[4] = Rotation.from_euler("y", 179.9, degrees=True).as_matrix()
    mats[5] = Rotation.from_euler("z", 179.9, degrees=True).as_matrix()
    ref = Rotation.from_matrix(mats).as_quat()
    ours = matrix_to_quat_scipy(torch.as_tensor(mats))
    np.testing.assert_allclose(ours.numpy(), ref, atol=1e-12)


@pytest.mark.parametrize("task", WARP_TASKS)
def test_batched_expert_equals_metaworld_policies_on_recorded_states(task):
    """Same actions as metaworld.policies on states from expert and random-action rollouts."""
    gen = torch.Generator().manual_seed(0)
    cpu = make_metaworld_env(task, seed=1)
    expert = ScriptedExpert(task)
    td = cpu.reset()
    states = [td[keys.STATE]]
    for t in range(120):
        if t < 90:
            td = cpu.step(expert(td))["next"]
        else:
            td["action"] = torch.rand(4, generator=gen) * 2 - 1
            td = cpu.step(td)["next"]
        states.append(td[keys.STATE])
    cpu.close()
    states = torch.stack(states)
    ref = torch.from_numpy(expert.act(states.numpy()))
    torch.testing.assert_close(batched_expert_action(task, states), ref, rtol=0, atol=0, msg=task)
    out = BatchedScriptedExpert(task)(TensorDict({keys.STATE: states[:4]}, [4]))
    assert out["action"].shape == (4, 4) and out["action"].dtype == torch.float32


def _success_rate_cpu(task, seeds, max_steps):
    wins = 0
    for s in seeds:
        env = make_metaworld_env(task, seed=s, max_steps=max_steps)
        expert = ScriptedExpert(task)
        td = env.reset()
        ok = False
        for _ in range(max_steps):
            td = env.step(expert(td))["next"]
            ok |= bool(td[keys.SUCCESS])
        wins += ok
        env.close()
    return wins / len(seeds)


def _success_rate_warp(task, n, seed, max_steps):
    env = MetaWorldWarpEnv(task, n, device="cpu", seed=seed, max_steps=max_steps, render_state=False)
    expert = BatchedScriptedExpert(task)
    td = env.reset()
    ever = torch.zeros(n, dtype=torch.bool)
    for _ in range(max_steps):
        td = env.step(expert(td))["next"]
        ever |= td[keys.SUCCESS][:, 0]
    assert bool(td["truncated"].all())
    return ever.float().mean().item()


@pytest.mark.parametrize("task,max_steps", [("reach", 60), ("lever-pull", 100)])
def test_expert_success_rates_agree(task, max_steps):
    n = 10
    cpu = _success_rate_cpu(task, range(100, 100 + n), max_steps)
    warp = _success_rate_warp(task, n, 100, max_steps)
    assert abs(cpu - warp) <= 0.1 + 1e-9, f"{task}: C {cpu:.0%} vs warp {warp:.0%}"


@pytest.mark.parametrize("box_box", ["primitive", "convex"])
def test_shelf_place_grasp_slips_like_c_mujoco_with_the_primitive_box_box_collider(box_box, monkeypatch):
    """Seed 1001: C MuJoCo's expert drops shelf-place's block during the lift (steps 50-80) and
    fails. With C's box-box collider (the default) the warp env drops it at the same steps; with
    mujoco-warp's convex path (2 instead of 4 contacts per pad/block pair) the grasp holds."""
    assert WARP_TASKS["shelf-place"].box_box == "primitive"
    monkeypatch.setitem(WARP_TASKS, "shelf-place", dataclasses.replace(WARP_TASKS["shelf-place"], box_box=box_box))
    env = MetaWorldWarpEnv("shelf-place", 1, device="cpu", max_steps=200, render_state=False)
    env.set_world_seeds([1001])
    cpu = make_metaworld_env("shelf-place", seed=1001)
    expert_w, expert_c = BatchedScriptedExpert("shelf-place"), ScriptedExpert("shelf-place")
    td, ctd = env.reset(), cpu.reset()
    gap = 0.0
    for _ in range(90):
        td = env.step(expert_w(td))["next"]
        ctd = cpu.step(expert_c(ctd))["next"]
        gap = max(gap, abs(float(td[keys.STATE][0, 6]) - float(ctd[keys.STATE][6])))  # block height
    cpu.close()
    assert float(ctd[keys.STATE][6]) < 0.05  # C MuJoCo dropped the block (lifted to ~0.23 first)
    if box_box == "primitive":
        assert gap < 5e-3, f"block height differs from C MuJoCo's by {gap:.3f} m"
    else:
        assert float(td[keys.STATE][0, 6]) > 0.2  # still held: the documented divergence


def test_box_box_collider_choices():
    with pytest.raises(ValueError, match=r"box_box must be one of \('primitive', 'convex'\), got 'gjk'"):
        dataclasses.replace(WARP_TASKS["reach"], box_box="gjk")


def test_check_env_specs_and_keys_match_cpu_env():
    from torchrl.envs.utils import check_env_specs

    env = MetaWorldWarpEnv("reach", 2, device="cpu", seed=0)
    check_env_specs(env)
    cpu = make_metaworld_env("reach", seed=0)
    assert set(env.observation_spec.keys(True, True)) == set(cpu.observation_spec.keys(True, True))
    for key in cpu.observation_spec.keys(True, True):
        assert env.observation_spec[key].shape[1:] == cpu.observation_spec[key].shape, key
        assert env.observation_spec[key].dtype == cpu.observation_spec[key].dtype, key
    assert env.action_spec.shape == (2, 4) and env.done_spec["truncated"].shape == (2, 1)
    cpu.close()


def test_partial_reset_touches_only_masked_worlds():
    env = MetaWorldWarpEnv("push-wall", 3, device="cpu", seed=5)
    td = env.reset()
    expert = BatchedScriptedExpert("push-wall")
    for _ in range(3):
        td = env.step(expert(td))["next"]
    before = {k: env._v[k].clone() for k in ("qpos", "qvel", "mocap_pos", "body_pos", "site_pos")}
    state_before = td[keys.STATE].clone()
    mask = torch.tensor([[False], [True], [False]])
    td.set("_reset", mask)
    out = env.reset(td)  # as collectors do: the current tensordict with the mask
    keep = [0, 2]
    for k, v in before.items():
        assert torch.equal(env._v[k][keep], v[keep]), k
    assert torch.equal(out[keys.STATE][keep], state_before[keep])
    assert not torch.equal(env._v["qpos"][1], before["qpos"][1])
    assert env.step_count.tolist() == [3, 0, 3]
    # world 1's second episode is MetaWorld's second reset for seed 5 + 1
    cpu = make_metaworld_env("push-wall", seed=6)
    cpu.reset()
    second = cpu.reset()
    torch.testing.assert_close(out[keys.STATE][1], second[keys.STATE], rtol=0, atol=1e-6)
    cpu.close()


def test_same_seed_same_episode_and_world_seeds():
    def episode(seed):
        env = MetaWorldWarpEnv("bin-picking", 2, device="cpu", seed=seed, render_state=False)
        expert = BatchedScriptedExpert("bin-picking")
        td = env.reset()
        states = [td[keys.STATE]]
        for _ in range(5):
            td = env.step(expert(td))["next"]
            states.append(td[keys.STATE])
        return torch.stack(states)

    a, b, c = episode(11), episode(11), episode(12)
    assert torch.equal(a, b)
    assert not torch.equal(a[0], c[0])
    torch.testing.assert_close(a[0, 1], c[0, 0])  # world 1 of seed 11 is world 0 of seed 12
    cpu = make_metaworld_env("bin-picking", seed=12)
    torch.testing.assert_close(a[0, 1], cpu.reset()[keys.STATE], rtol=0, atol=1e-6)
    cpu.close()


# Largest |fast - exact| reset state (any of the 39 numbers) over 4 seeds, measured: 0 or < 1e-4 for
# all tasks but box-close (~1e-3: its reset steps the physics once more) and disassemble (~0.04:
# the nut's orientation after the hand homing depends on where MetaWorld's first reset_model call
# of the same reset put the peg). door-lock/door-unlock: MetaWorld's second hand homing of a reset
# runs with the door where the first reset_model call put it, and for ~2 seeds in 5 the fingers touch
# the lock and the hand ends up to ~2.6 cm (40 seeds) from the contact-free homing that the fast
# reset replays (7e-3 on these 4 seeds).
FAST_RESET_TOL = {"box-close": 5e-3, "disassemble": 0.1, "door-lock": 0.05, "door-unlock": 0.05}


@pytest.mark.parametrize("task", WARP_TASKS)
def test_fast_reset_matches_exact_reset(task):
    fast = MetaWorldWarpEnv(task, 4, device="cpu", seed=20)
    exact = MetaWorldWarpEnv(task, 4, device="cpu", seed=20, exact_reset=True)
    a, b = fast.reset()[keys.STATE], exact.reset()[keys.STATE]
    torch.testing.assert_close(a[:, -3:], b[:, -3:], rtol=0, atol=1e-6)  # same goals
    assert (a - b).abs().max().item() <= FAST_RESET_TOL.get(task, 2e-4)


@pytest.mark.parametrize("task", ["door-lock", "door-unlock"])
def test_contact_free_homing_equals_exact_resets_that_touch_nothing(task):
    """Seeds 21 and 23: MetaWorld's own homing touches nothing, so the fast reset (homing replayed
    without contacts) gives the exact reset's state; a homing cached with contacts, with the door
    at its construction-time placement, touched the lock and put every hand ~9 mm off."""
    fast = MetaWorldWarpEnv(task, 2, device="cpu", render_state=False)
    exact = MetaWorldWarpEnv(task, 2, device="cpu", render_state=False, exact_reset=True)
    for env in (fast, exact):
        env.set_world_seeds([21, 23])
    a, b = fast.reset()[keys.STATE], exact.reset()[keys.STATE]
    assert (a - b).abs().max().item() <= 2e-4


def test_unknown_task_and_bad_sizes_raise():
    # every MetaWorld task is ported (both tables cover ALL_TASKS): only a bad name is refused
    with pytest.raises(ValueError, match="Unknown MetaWorld task 'hamer'. Did you mean 'hammer'.*reach"):
        MetaWorldWarpEnv("hamer", 2, device="cpu")
    with pytest.raises(ValueError, match="Unknown MetaWorld task 'hamer'. Did you mean 'hammer'.*reach"):
        BatchedScriptedExpert("hamer")
    with pytest.raises(ValueError, match="num_worlds"):
        MetaWorldWarpEnv("reach", 0, device="cpu")


def test_reset_workers_give_the_same_resets():
    """Prefetched resets in worker processes equal in-process resets (same per-world RNG streams)."""
    envs = [MetaWorldWarpEnv("hammer", 3, device="cpu", seed=7, reset_workers=w, render_state=False) for w in (0, 2)]
    try:
        outs = [[env.reset()[keys.STATE]] for env in envs]
        for env, out in zip(envs, outs):
            td = env.reset()
            td.set("_reset", torch.tensor([[True], [False], [True]]))
            out.append(env.reset(td)[keys.STATE])  # partial: worlds 0 and 2 draw their third reset
            out.append(env.reset()[keys.STATE])
        for a, b in zip(*outs):
            assert torch.equal(a, b)
        assert not torch.equal(outs[0][0], outs[0][1])
    finally:
        for env in envs:
            env.close()
        shutdown_reset_workers()


def test_auto_backend_without_a_gpu_is_cpu():
    from clar_rl.envs.backend import Backend

    assert Backend.parse("auto", "reach") == "cpu"  # no GPU here
    assert Backend.parse("auto", "door-open") == "cpu"
    with pytest.raises(ValueError, match="backend must be one of"):
        Backend.parse("gpu", "reach")


def test_constraint_budget_overflow_warns(monkeypatch):
    monkeypatch.setitem(WARP_TASKS, "assembly", dataclasses.replace(WARP_TASKS["assembly"], njmax=4))
    env = MetaWorldWarpEnv("assembly", 1, device="cpu", seed=0)
    td = env.reset()
    td["action"] = torch.zeros(1, 4)
    env.step(td)
    with pytest.warns(RuntimeWarning, match="njmax"):
        env.reset()


def test_terminate_on_success_and_truncation():
    env = MetaWorldWarpEnv("reach", 2, device="cpu", seed=0, max_steps=40, terminate_on_success=True,
                           render_state=False)
    expert = BatchedScriptedExpert("reach")
    td = env.reset()
    for _ in range(40):
        td = env.step(expert(td))["next"]
        assert torch.equal(td["terminated"], td[keys.SUCCESS])
        assert torch.equal(td["done"], td["terminated"] | td["truncated"])
    assert bool(td["truncated"].all()) and env.step_count.tolist() == [40, 40]


def test_graph_capture_failure_falls_back_with_identical_steps():
    """The CUDA-graph path's fallback: a failed capture warns once and the steps stay the same
    (forced here on the CPU device, where capture always fails)."""
    plain = MetaWorldWarpEnv("reach", 2, device="cpu", seed=1, render_state=False)
    tried = MetaWorldWarpEnv("reach", 2, device="cpu", seed=1, render_state=False)
    tried._graph_tried = False  # as on CUDA
    expert = BatchedScriptedExpert("reach")
    a, b = plain.reset(), tried.reset()
    with pytest.warns(RuntimeWarning, match="graph capture failed"):
        b = tried.step(expert(b))["next"]
    a = plain.step(expert(a))["next"]
    for _ in range(3):
        a, b = plain.step(expert(a))["next"], tried.step(expert(b))["next"]
    assert torch.equal(a[keys.STATE], b[keys.STATE]) and tried.graph_error is not None
