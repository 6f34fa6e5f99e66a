"""Behaviour cloning that keeps its best (issue 34): the weight average, the learning-rate schedule,
per-task gradient clipping and input noise as values; the `selected` checkpoint (chosen without the
evaluation rollouts) and its rules; the protocol switch; demos and evaluations without rendering;
a resumed run that selects and averages exactly as the uninterrupted one."""

from __future__ import annotations

import json
import math

import pytest
import torch

from clar_rl.core import keys
from clar_rl.data.demos import DemoConfig, DemoSetMismatch, collect_demos, load_demos
from clar_rl.envs.backend import Backend
from clar_rl.policies import BCPolicy, StackedHead
from clar_rl.stages.bc import _training as bc_mod
from clar_rl.stages.bc import BCConfig, EncoderConfig, evaluate_run, load_policy, selected_epochs, train_bc

TASKS = ["handle-press", "coffee-button"]


@pytest.fixture(scope="module")
def state_demos(tmp_path_factory):
    """handle-press and coffee-button without clouds (nothing rendered)."""
    out = tmp_path_factory.mktemp("bcp") / "demos"
    collect_demos(DemoConfig(tasks=TASKS, out_dir=str(out), episodes=3, steps=60, envs_per_task=4,
                             device="cpu", backend="cpu", clouds=False), progress=False)
    return out


def state_cfg(demos, run_dir, **kw) -> BCConfig:
    base = dict(tasks=TASKS, demos=str(demos), num_train=2, num_val=1,
                encoder=EncoderConfig(kind="state"), hidden=[16, 16], epochs=4, eval_every=1, eval_episodes=2,
                eval_steps=30, run_dir=str(run_dir), progress=False, device="cpu", render_device="cpu", backend="cpu",
                protocol="ours", select="val_rollouts", val_episodes=1,
                # a large constant lr and a short average: the two heads pick different epochs here
                lr=0.05, lr_schedule="constant", ema=0.5)
    base.update(kw)
    return BCConfig(**base)


# ---------------------------------------------------------------------------------------------- values
def test_weight_average_follows_its_formula_and_copies_integer_buffers():
    torch.manual_seed(0)
    policy = BCPolicy(None, StackedHead(2, 5, (3,)), feature_dim=1)
    avg = bc_mod.WeightAverage(policy, 0.9)
    w0 = policy.head.weights[0].detach().clone()
    expect = w0.clone()
    for n, c in enumerate([1.0, -2.0, 3.0, 0.5]):
        with torch.no_grad():
            policy.head.weights[0].fill_(c)
            policy.head.num_batches_tracked.fill_(n + 7)
        avg.update(n)
        d = min(0.9, (1 + n) / (10 + n))  # warm-up: 0.1, 0.18..., then 0.9 caps it
        expect = d * expect + (1 - d) * c
        torch.testing.assert_close(avg.model.head.weights[0], expect)
    assert avg.rate(0) == pytest.approx(0.1) and avg.rate(1000) == 0.9
    assert int(avg.model.head.num_batches_tracked) == 10
    assert not torch.equal(avg.model.head.weights[0], policy.head.weights[0])  # a copy, not the live tensors


def test_cosine_schedule_and_per_task_gradient_clipping():
    cfg = BCConfig(protocol="ours", run_dir="x")
    assert [bc_mod._lr_factor(cfg, s, 100) for s in (0, 50, 100)] == pytest.approx([1.0, 0.5, 0.0])
    assert bc_mod._lr_factor(BCConfig(run_dir="x"), 50, 100) == 1.0  # the paper's: constant
    # two heads: head 0's gradient of norm 5 is scaled to 1, head 1's (norm 0.5) is left as it is
    w = torch.nn.Parameter(torch.zeros(2, 2))
    w.grad = torch.tensor([[3.0, 4.0], [0.3, 0.4]])
    opt = torch.optim.SGD([w], lr=1.0)
    norms = bc_mod._clip_per_head(opt, 2, 1.0)
    torch.testing.assert_close(norms, torch.tensor([5.0, 0.5]))
    torch.testing.assert_close(w.grad, torch.tensor([[0.6, 0.8], [0.3, 0.4]]), atol=1e-6, rtol=0)
    # one head: torch's own clip_grad_norm_ over every tensor
    a, b = torch.nn.Parameter(torch.zeros(3)), torch.nn.Parameter(torch.zeros(2, 2))
    a.grad, b.grad = torch.tensor([1.0, 2.0, 2.0]), torch.full((2, 2), 2.0)
    ra, rb = torch.nn.Parameter(torch.zeros(3)), torch.nn.Parameter(torch.zeros(2, 2))
    ra.grad, rb.grad = a.grad.clone(), b.grad.clone()
    torch.nn.utils.clip_grad_norm_([ra, rb], 1.0)
    norms = bc_mod._clip_per_head(torch.optim.SGD([a, b], lr=1.0), 1, 1.0)
    torch.testing.assert_close(norms, torch.tensor([math.sqrt(9 + 16)]))
    torch.testing.assert_close(a.grad, ra.grad)
    torch.testing.assert_close(b.grad, rb.grad)


def test_input_noise_is_scaled_per_column_and_drawn_from_seed_and_epoch():
    cfg = BCConfig(protocol="ours", obs_noise=0.5, run_dir="x", seed=3)
    seen = []

    class Spy(torch.nn.Module):
        num_heads = 1

        def forward(self, x):
            seen.append(x.detach().clone())
            return x[..., :4] * self.w

    spy = Spy()
    spy.w = torch.nn.Parameter(torch.ones(()))
    policy = type("P", (), {"head": spy})()
    x = torch.stack([torch.linspace(-1, 1, 64), torch.full((64,), 2.0), torch.zeros(64), torch.zeros(64)], -1)[None]
    opt = torch.optim.SGD(spy.parameters(), lr=0.0)
    for _ in range(2):
        gen = bc_mod._epoch_generator(cfg, 7, torch.device("cpu"), "noise")
        bc_mod._fit(policy, opt, x, torch.zeros(1, 64, 4), noise=(0.5, gen))
    assert torch.equal(seen[0], seen[1])  # the same (seed, epoch): the same draws (a resumed epoch repeats them)
    delta = seen[0] - x
    assert torch.all(delta[..., 1:] == 0)  # constant columns: no noise (their batch std is 0)
    assert 0.3 < float(delta[..., 0].std() / x[..., 0].std()) < 0.7  # about 0.5 of the column's std
    assert bc_mod._epoch_generator(BCConfig(run_dir="x"), 7, torch.device("cpu"), "noise") is None


def test_selection_rules_on_a_history():
    def row(epoch, **tasks):
        return {"epoch": epoch, "tasks": {t: {"val_mse": m, "val_successes": s, "success_rate": 0.0, "successes": 0,
                                              "n": 4} for t, (m, s) in tasks.items()}}

    h = [row(10, a=(0.5, 1), b=(0.3, 4)), row(20, a=(0.2, 3), b=(0.3, 4)), row(30, a=(0.4, 3), b=(0.1, 2))]
    assert selected_epochs(h, ["a", "b"], "val_mse") == {"a": 20, "b": 30}
    # most validation successes; a tie (a: 3 at 20 and 30) goes to the lower MSE, b's tie at 10/20 to the earlier
    assert selected_epochs(h, ["a", "b"], "val_rollouts") == {"a": 20, "b": 10}
    # one head over both tasks: mean MSE (0.4, 0.25, 0.25: the earlier of the tie), summed successes (5, 7, 5)
    assert selected_epochs(h, ["a", "b"], "val_mse", multitask=True) == {"a": 20, "b": 20}
    assert selected_epochs(h, ["a", "b"], "val_rollouts", multitask=True) == {"a": 20, "b": 20}
    # no validation demos: the last evaluation
    nan = [row(10, a=(float("nan"), 0)), row(20, a=(float("nan"), 0))]
    assert selected_epochs(nan, ["a"], "val_mse") == {"a": 20}
    # over every prefix the choice is the prefix's own or its new last row (a run updates it as it goes)
    for k in range(1, len(h)):
        for rule in ("val_mse", "val_rollouts"):
            before, now = selected_epochs(h[:k], ["a", "b"], rule), selected_epochs(h[:k + 1], ["a", "b"], rule)
            assert all(now[t] in (before[t], h[k]["epoch"]) for t in now)


def test_protocol_switch_is_checked_and_recorded():
    paper = BCConfig(run_dir="x")
    assert paper.protocol_settings() == {"ema": 0.0, "lr_schedule": "constant", "weight_decay": 0.0, "grad_clip": 0.0,
                                         "obs_noise": 0.0}
    assert paper.identity()["protocol"] == "paper" and "epochs" not in paper.identity()
    ours = BCConfig(run_dir="x", protocol="ours")
    assert ours.identity()["protocol"] == "ours" and ours.identity()["ema"] == ours.ema > 0
    assert ours.identity()["epochs"] == 150  # the schedule spans the run: its length is part of the weights
    assert BCConfig.from_dict(ours.to_dict()).identity() == ours.identity()
    with pytest.raises(ValueError, match=r"protocol=paper is Lift3D's protocol exactly .* no other ema=0.99"):
        BCConfig(run_dir="x", ema=0.99)
    with pytest.raises(ValueError, match="protocol must be one of paper, ours"):
        BCConfig(run_dir="x", protocol="mine")
    with pytest.raises(ValueError, match=r"ema must be a number in \[0, 1\)"):
        BCConfig(run_dir="x", protocol="ours", ema=1.0)
    with pytest.raises(ValueError, match="lr_schedule must be one of constant, cosine"):
        BCConfig(run_dir="x", protocol="ours", lr_schedule="step")
    with pytest.raises(ValueError, match="select must be one of val_mse, val_rollouts"):
        BCConfig(run_dir="x", select="best")
    # the protocol is part of what a run is: a paper run does not resume under ours
    from clar_rl.stages.bc import ConfigMismatch, check_resume

    assert check_resume(paper.identity(), paper.identity(), checkpoint="c") == []
    with pytest.raises(ConfigMismatch, match=r"protocol: stored 'paper', requested 'ours'"):
        check_resume(paper.identity(), ours.identity(), checkpoint="c")


def test_a_run_without_the_protocol_or_its_selection_is_an_older_artifact(state_demos, tmp_path):
    """A checkpoint whose identity lacks the protocol (written before it was recorded), or without
    the selection so far, is refused like any older artifact: no default stands in for it."""
    from clar_rl.storage.store import OlderArtifact

    run = tmp_path / "run"
    train_bc(state_cfg(state_demos, run, epochs=1, select="val_mse"))
    (step,) = sorted((run / "checkpoints").glob("step_*"))
    original = (step / "state.json").read_text()
    state = json.loads(original)
    identity = json.loads(state["extra"]["run_identity"])
    del identity["protocol"]
    state["extra"]["run_identity"] = json.dumps(identity)
    (step / "state.json").write_text(json.dumps(state))
    older = r"written by an older clar_rl \(it records no identity protocol\); not read"
    with pytest.raises(OlderArtifact, match=older):
        train_bc(state_cfg(state_demos, run, epochs=2, select="val_mse", resume=True))
    with pytest.raises(OlderArtifact, match=older):
        evaluate_run(run, which="last", render_device="cpu", device="cpu", progress=False)
    state = json.loads(original)
    del state["extra"]["selected_state"]
    (step / "state.json").write_text(json.dumps(state))
    from clar_rl.storage.manifest import sha256_file

    manifest = json.loads((step / "manifest.json").read_text())  # the checksum of the edited file (not damaged)
    manifest["checksums"]["state.json"] = sha256_file(step / "state.json")
    (step / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(OlderArtifact, match=r"it records no selected_state"):
        train_bc(state_cfg(state_demos, run, epochs=2, select="val_mse", resume=True))


# ---------------------------------------------------------------------------------------------- demos, rendering
def test_demos_without_clouds_serve_only_the_state(state_demos, tmp_path):
    d = load_demos(state_demos, "handle-press")
    assert keys.POINT_CLOUD not in d.keys() and d.get(keys.STATE).shape == (3, 60, 39)
    assert json.loads((state_demos / "manifest.json").read_text())["identity"]["clouds"] is False
    with pytest.raises(DemoSetMismatch, match="clouds: stored False, requested True"):
        collect_demos(DemoConfig(tasks=["handle-press"], out_dir=str(state_demos), episodes=3, steps=60, envs_per_task=4,
                                 device="cpu", backend="cpu"), progress=False)
    with pytest.raises(DemoSetMismatch, match="collected with clouds=false .* encoder.kind=dp3 reads them"):
        train_bc(state_cfg(state_demos, tmp_path / "dp3", encoder=EncoderConfig(kind="dp3")))


def test_a_state_policy_is_evaluated_without_rendering_and_succeeded_slots_stop_stepping(state_demos, tmp_path,
                                                                                          monkeypatch):
    """An evaluation stops stepping the slots that succeeded without changing any outcome, and the
    evaluation pool of a state run renders nothing."""
    from clar_rl.envs.experts import TaskExperts
    from clar_rl.rollout import TaskPool, eval_seeds

    tasks = ["reach", "handle-press", "handle-press"]
    seeds = eval_seeds("reach", 1) + eval_seeds("handle-press", 2)
    out = {}
    for stop in (False, True):
        with TaskPool(tasks, device="cpu", backend=Backend("cpu"), max_steps=70, render=False) as pool:
            out[stop] = pool.rollout(TaskExperts(pool.task_names), seeds, 70, record=[keys.STATE],
                                     stop_when_all_succeeded=stop)
            assert keys.POINT_CLOUD not in pool.reset(seeds).keys()
    full, early = out[False], out[True]
    assert full.success.tolist() == early.success.tolist() == [True, True, True]
    # fewer slots than episodes (eval_slots): the same episodes in rounds, in the same order
    by_pool = []
    for slots in (3, 2, 1):
        with TaskPool(["reach"] * slots, device="cpu", backend=Backend("cpu"), max_steps=45, render=False) as pool:
            by_pool.append(bc_mod.rollout_episodes(pool, TaskExperts(pool.task_names), {"reach": eval_seeds("reach", 3)},
                                                   45)["reach"])
    assert by_pool[0] == by_pool[1] == by_pool[2] == [True, True, False]  # first successes at steps 44, 37 and 50
    assert early.first_success.tolist() == full.first_success.tolist() and early.steps <= full.steps
    for i, f in enumerate(early.first_success.tolist()):  # until its success a slot steps as before, then not at all
        last = min(f + 1, early.steps - 1)
        assert torch.equal(early.records[keys.STATE][: last + 1, i], full.records[keys.STATE][: last + 1, i])
        assert bool((early.records[keys.STATE][last:, i] == early.records[keys.STATE][last, i]).all())
    # the evaluation pool of a state run renders nothing
    built = []
    real = bc_mod.TaskPool

    def spy(*a, **k):
        built.append(k["render"])
        return real(*a, **k)

    monkeypatch.setattr(bc_mod, "TaskPool", spy)
    bc_mod.make_eval_pool(state_cfg(state_demos, tmp_path / "r"), json.loads((state_demos / "manifest.json").read_text())
                          ["identity"], ["handle-press"], Backend("cpu")).close()
    assert built == [False]


# ---------------------------------------------------------------------------------------------- runs
def test_selected_checkpoint_is_deployable_and_a_resumed_run_selects_the_same(state_demos, tmp_path, monkeypatch,
                                                                              kill_bc_in_epoch):
    evaluated = {}  # epoch -> the weights evaluated (and saved as the last checkpoint) at that epoch
    real_save = bc_mod._save

    def spy(run_dir, sub, policy, *a, **k):
        if sub == "checkpoints":
            evaluated[a[1]] = {n: v.clone() for n, v in policy.state_dict().items()}
        return real_save(run_dir, sub, policy, *a, **k)

    steps = []  # the optimizer steps the average was updated at (its warm-up counts over the whole run)
    real_update = bc_mod.WeightAverage.update

    def update(self, step):
        steps.append(step)
        return real_update(self, step)

    monkeypatch.setattr(bc_mod.WeightAverage, "update", update)
    monkeypatch.setattr(bc_mod, "_save", spy)
    full = train_bc(state_cfg(state_demos, tmp_path / "full"))
    monkeypatch.setattr(bc_mod, "_save", real_save)
    full_steps, steps[:] = list(steps), []
    assert full_steps == list(range(len(full_steps))) and len(full_steps) == 4 * 7  # 4 epochs of 7 batches (120 rows / 16)
    last = sorted((tmp_path / "full" / "checkpoints").glob("step_*"))[-1]
    hist = json.loads(json.loads((last / "state.json").read_text())["extra"]["history"])
    picked = selected_epochs(hist, TASKS, "val_rollouts")
    assert sorted(full["tasks"][t]["selected_epoch"] for t in TASKS) == [2, 4]  # each head its own epoch
    # selected/ holds task t's head as it was evaluated at t's selected epoch
    chosen, _ = load_policy(tmp_path / "full", which="selected")
    for h, t in enumerate(TASKS):
        for n, v in chosen.state_dict().items():
            if n.startswith("head.") and v.dim() and v.shape[0] == len(TASKS):
                torch.testing.assert_close(v[h], evaluated[picked[t]][n][h], rtol=0, atol=0, msg=f"{t}: {n}")
    by_epoch = {h["epoch"]: h for h in hist}
    for t, r in full["tasks"].items():
        assert r["selected_epoch"] == picked[t]
        assert r["selected_success"] == by_epoch[picked[t]]["tasks"][t]["success_rate"]  # its evaluation, never a choice by it
        assert r["last3_success"] == pytest.approx(sum(h["tasks"][t]["success_rate"] for h in hist[-3:]) / 3)
        assert all("val_successes" in h["tasks"][t] for h in hist)
    assert full["protocol"] == "ours" and full["select"] == "val_rollouts"
    assert "selected success" in (tmp_path / "full" / "results.md").read_text()
    # the selected checkpoint holds each task's head of its own epoch: evaluated again, it gives those evaluations
    ev = evaluate_run(tmp_path / "full", which="selected", device="cpu", render_device="cpu", progress=False)
    assert {t: r["success_rate"] for t, r in ev["tasks"].items()} == {t: r["selected_success"] for t, r in full["tasks"].items()}
    # the evaluated and saved weights are the average, not the live ones (kept for the resume)
    live = bc_mod.load_checkpoint(last, bc_mod.build_policy(state_cfg(state_demos, tmp_path / "x")),
                                  restore_rng=False).extra["train_state"]
    avg, _ = load_policy(tmp_path / "full", which="last")
    assert not torch.equal(avg.state_dict()["head.weights.0"], live["head.weights.0"])

    # interrupted in epoch 3 (after the checkpoint of epoch 2: the resume starts from the epoch one
    # task selected, so its head is the same live or restored) and in epoch 4 (after the checkpoint of
    # epoch 3: the head selected at epoch 2 exists only in the checkpoint's selected_state), then resumed:
    # the same selection, average, weights and results as the uninterrupted run
    assert min(r["selected_epoch"] for r in full["tasks"].values()) == 2
    for cut in (2, 3):  # 0-based epoch index the run is killed in
        kill_bc_in_epoch(state_cfg(state_demos, tmp_path / f"cut{cut}"), cut)
        resumed = train_bc(state_cfg(state_demos, tmp_path / f"cut{cut}", resume=True))
        assert resumed["tasks"] == full["tasks"], cut
        assert steps == full_steps, cut  # the resumed part goes on counting where the interrupted one stopped
        steps.clear()
        for which in ("selected", "last", "best"):
            a, _ = load_policy(tmp_path / "full", which=which)
            b, _ = load_policy(tmp_path / f"cut{cut}", which=which)
            for (n, x), (_, y) in zip(a.state_dict().items(), b.state_dict().items()):
                torch.testing.assert_close(x, y, msg=f"cut in epoch {cut + 1}, {which}: {n}", rtol=0, atol=0)


def test_a_run_resumes_from_its_travel_checkpoint_in_a_fresh_run_dir(state_demos, tmp_path, monkeypatch, kill_bc_in_epoch):
    """A GPU window's end: the run is interrupted in epoch 3, its last checkpoint (epoch 2) goes out as a
    travel checkpoint (bf16 weights, selection and live weights; no Adam), seeds a new run_dir's
    checkpoints/ and resumes there: the same epochs, history and selection so far, Adam from zero
    moments, recorded in the results; another config is refused."""
    import shutil
    from safetensors.torch import load_file

    from clar_rl.stages.bc import ConfigMismatch
    from clar_rl.storage.checkpoint_travel import export_travel_checkpoint, travel_record

    kill_bc_in_epoch(state_cfg(state_demos, tmp_path / "cut"), 2)
    source = sorted((tmp_path / "cut" / "checkpoints").glob("step_*"))[-1]
    assert source.name == "step_000002"
    policy = bc_mod.build_policy(state_cfg(state_demos, tmp_path / "x"))
    src = bc_mod.load_checkpoint(source, policy, restore_rng=False)
    src_model = {n: v.clone() for n, v in policy.state_dict().items()}
    params = {n for n, _ in policy.named_parameters()}
    assert params and set(src_model) - params  # BatchNorm buffers beside the trained tensors

    travel = export_travel_checkpoint(tmp_path / "cut", tmp_path / "carried")
    manifest = json.loads((travel / "manifest.json").read_text())
    assert manifest["travel"]["dtype"] == "bfloat16" and manifest["travel"]["cast"] == len(params)
    assert manifest["travel"]["cast_extra"] == ["selected_state", "train_state"]
    assert sorted(manifest["travel"]["kept"]) == sorted(n for n, v in src_model.items() if n not in params
                                                        and v.is_floating_point())
    index = json.loads((travel / "index.json").read_text())
    assert "optimizer" not in index["groups"] and not list(travel.glob("optimizer-*"))
    assert json.loads((travel / "state.json").read_text())["optimizer"] is None
    stored = {}
    for f in travel.glob("*.safetensors"):
        stored.update(load_file(str(f)))
    payload = {"model": src_model, "selected_state": src.extra["selected_state"], "train_state": src.extra["train_state"]}
    full_bytes = cast_bytes = 0
    for group, state in payload.items():
        for n, v in state.items():
            t = stored[n if group == "model" else f"extra/{group}/{n}"]
            want = v.to(torch.bfloat16) if n in params else v  # trained: rounded to bf16; buffers: exact
            assert t.dtype == want.dtype and torch.equal(t, want), (group, n)
            full_bytes += v.numel() * v.element_size()
            cast_bytes += t.numel() * t.element_size()
    kept_bytes = sum(v.numel() * v.element_size() for st in payload.values() for n, v in st.items() if n not in params)
    assert cast_bytes - kept_bytes == (full_bytes - kept_bytes) // 2  # the weights in half the bytes
    extra = json.loads((travel / "state.json").read_text())["extra"]
    for k in ("history", "epoch", "identity", "run_identity", "timings"):  # the rest exactly
        assert extra[k] == json.loads((source / "state.json").read_text())["extra"][k], k

    def seeded(name):
        shutil.copytree(travel.parent, tmp_path / name / "checkpoints")
        return tmp_path / name

    with pytest.raises(ConfigMismatch, match="hidden"):  # the identity is checked as for any checkpoint
        train_bc(state_cfg(state_demos, seeded("other"), hidden=[8, 8], resume=True))

    loaded, epochs = {}, []
    real_load, real_epoch = bc_mod._load_saved_state, bc_mod.train_epoch

    def load_spy(model, state, cfg, what):
        real_load(model, state, cfg, what)
        loaded[what.rsplit(" ", 1)[-1]] = {n: v.clone() for n, v in model.state_dict().items()}

    def first_epoch(policy, opt, data, cfg, epoch, device, **kw):
        if not epochs:
            loaded["adam_state"] = len(opt.state)
            loaded["evaluated"] = {n: v.clone() for n, v in kw["average"].model.state_dict().items()}
        epochs.append(epoch)
        return real_epoch(policy, opt, data, cfg, epoch, device, **kw)

    monkeypatch.setattr(bc_mod, "_load_saved_state", load_spy)
    monkeypatch.setattr(bc_mod, "train_epoch", first_epoch)
    with pytest.warns(UserWarning, match=r"resumed at epoch 2 from a travel checkpoint \(bfloat16 weights, Adam "
                                         r"moments reset\); not bit-identical"):
        resumed = train_bc(state_cfg(state_demos, seeded("new"), resume=True))
    assert epochs == [2, 3] and loaded["adam_state"] == 0
    for which, want in (("evaluated", src_model), ("train_state", src.extra["train_state"]),
                        ("selected_state", src.extra["selected_state"])):
        for n, v in want.items():  # fp32 again, equal to the original's bf16-rounded weights
            got = loaded[which][n]
            assert got.dtype == v.dtype and torch.equal(got, v.to(torch.bfloat16).to(v.dtype) if n in params else v), \
                (which, n)
    note = {"epoch": 2, "dtype": "bfloat16", "optimizer": "Adam moments reset",
            "source_sha256": manifest["travel"]["source_sha256"],
            "note": "resumed at epoch 2 from a travel checkpoint (bfloat16 weights, Adam moments reset)"}
    assert resumed["travel_resumes"] == [note]
    assert all(r["final_epoch"] == 4 for r in resumed["tasks"].values())
    assert "resumed at epoch 2 from a travel checkpoint" in (tmp_path / "new" / "results.md").read_text()
    last = sorted((tmp_path / "new" / "checkpoints").glob("step_*"))[-1]
    assert last.name == "step_000004" and travel_record(last) is None and list(last.glob("optimizer-*"))
    done = json.loads((last / "state.json").read_text())["extra"]
    assert json.loads(done["travel_resumes"]) == [note]  # carried on (and by its own travel form)
    history = json.loads(done["history"])
    assert [h["epoch"] for h in history] == [1, 2, 3, 4] and history[:2] == json.loads(extra["history"])


def test_bf16_autocasts_a_trained_encoders_forward_and_is_recorded_only_where_it_acts():
    from clar_rl.stages.bc import build_policy, train_step
    from tensordict import TensorDict

    trained = dict(tasks=TASKS, encoder=EncoderConfig(kind="pointnet", checkpoint=None), run_dir="x")
    assert BCConfig(**trained, bf16=True).identity()["bf16"] is True
    assert "bf16" not in BCConfig(**trained).identity()  # runs made before the option keep their identity
    assert "bf16" not in BCConfig(tasks=TASKS, run_dir="x", bf16=True).identity()  # frozen clar: float32 features
    with pytest.raises(ValueError, match="bf16"):
        BCConfig(**trained, bf16="yes")
    # one task: the encoder runs outside vmap (on the CPU, autocast does not reach into a stacked vmap call)
    cfg = BCConfig(**{**trained, "tasks": TASKS[:1]})
    g = torch.Generator().manual_seed(0)
    batch = TensorDict({keys.POINT_CLOUD: torch.rand(1, 4, 64, 3, generator=g), keys.ROBOT_STATE: torch.rand(1, 4, 4, generator=g),
                        "action": torch.rand(1, 4, 4, generator=g) * 2 - 1}, batch_size=[1, 4])
    losses, dtypes = {}, {}
    for bf16 in (False, True):
        torch.manual_seed(0)
        policy = build_policy(cfg).train()
        seen = []
        handles = [m.register_forward_hook(lambda m, i, o: seen.append(o.dtype)) for m in policy.modules()
                   if isinstance(m, (torch.nn.Linear, torch.nn.Conv1d, torch.nn.Conv2d))]
        losses[bf16] = train_step(policy, torch.optim.Adam(policy.parameters(), 1e-3), batch, bf16=bf16)
        for h in handles:
            h.remove()
        dtypes[bf16] = set(seen)
        assert all(p.dtype == torch.float32 for p in policy.parameters())
    assert dtypes[False] == {torch.float32} and torch.bfloat16 in dtypes[True]
    assert losses[True].dtype == torch.float32
    torch.testing.assert_close(losses[True], losses[False], rtol=0.05, atol=1e-3)  # bf16 rounding only
