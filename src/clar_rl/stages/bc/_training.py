"""Behaviour cloning on point-cloud features: training, batched evaluation, results.

Lift3D's protocol (``shared/REFERENCE.md``): per task 25 train + 5 validation expert episodes of
200 steps, an MLP head on [visual feature, robot state], MSE, Adam 1e-3, batch 16, 150 epochs; every
10 epochs 25 rollouts from seeds disjoint from the demos', success at any step. ``protocol=ours``
adds :data:`clar_rl.stages.bc.PROTOCOLS` (weight average, cosine LR, ...), all in :func:`train_epoch`.

Several tasks train concurrently: their heads are one :class:`~clar_rl.policies.StackedHead` (the
loss is the sum of per-head means: every head gets the gradient it would get alone), trained
encoders one :class:`~clar_rl.policies.StackedEncoder`; one evaluation rolls out every task's
episodes as one batch (:class:`~clar_rl.rollout.TaskPool`). ``multitask=True``: one head on all
tasks with a language feature.

Run directory (:mod:`clar_rl.stages.bc._run`)::

    run.json               the run's marker: identity (config, demo data, cameras, backend), paths
    config.json            the resolved config
    checkpoints/step_*/    the last checkpoints, one per evaluation: the evaluated weights (with ema
                           the average; the live ones and the selection so far ride along)
    best/step_*/           the checkpoint of the best mean success so far
    selected/step_*/       every task's head (and trained encoder) of its selected epoch
    history.csv            one row per (evaluation, task)
    results.json / .csv / .md, success.png   best, final, last-3 and selected success per task
    eval_rollouts/*.rrd    rerun logs of some evaluation rollouts (rerun_episodes > 0)
    .lock                  held by the process training the run

A run resumes from ``checkpoints/``; there a travel checkpoint (``python -m
clar_rl.storage.checkpoint_travel RUN_DIR DST``: weights in bf16, no optimizer state; copied into
``checkpoints/`` of a new ``run_dir``) resumes it with Adam from zero moments, the same history,
selection and epoch, and says so in the results (``travel_resumes``): not bit-identical.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import json
import math
import os
import time
import warnings
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict

from clar_rl.core import keys
from clar_rl.envs.backend import Backend
from clar_rl.policies import BCPolicy, StackedEncoder, StackedHead, build_encoder
from clar_rl.rollout import TaskPool, eval_seeds, val_seeds
from clar_rl.stages.bc import _run as bc_run
from clar_rl.stages.bc._config import CHECKPOINT_KINDS, BCConfig, EvalConfig
from clar_rl.stages.bc._data import TaskData, instruction_features, load_text_features, prepare_data
from clar_rl.stages.bc._results import selected_epochs, summarize, wilson_interval, write_results
from clar_rl.stages.bc._run import ConfigMismatch, NothingToResume
from clar_rl.storage.checkpoint import latest_checkpoint, load_checkpoint, save_checkpoint
from clar_rl.storage.checkpoint_travel import travel_record
from clar_rl.storage.manifest import MANIFEST_NAME, read_manifest, to_json, write_manifest
from clar_rl.storage.store import Difference, FolderLock, OlderArtifact, check_identity, check_owned_dir, owned_dir
from clar_rl.training import NonFiniteLoss, RunClock, resolve_device, resume_point
from clar_rl.transforms import CloudSpec, RerunLogger

BC_FORMAT_VERSION = 1


def build_policy(cfg: BCConfig, lang_dim: int | None = None, *, checkpoint: str | None = None) -> BCPolicy:
    """The policy of ``cfg``: encoder (+ language projection) and one head per task (one for
    multitask); a trained encoder over several tasks is a :class:`StackedEncoder` of copies of one
    seeded initialisation. ``checkpoint``: the frozen encoder's (default ``cfg.encoder.checkpoint``,
    :func:`clar_rl.stages.bc._run.find_recorded_path`)."""
    torch.manual_seed(cfg.seed)
    if cfg.encoder.kind == "clar" and checkpoint is None:
        checkpoint = bc_run.find_recorded_path(cfg.encoder.checkpoint, "encoder.checkpoint")
    enc = build_encoder(cfg.encoder.kind, checkpoint=checkpoint, preset=cfg.encoder.preset,
                        normalize=cfg.encoder.normalize, state_goal=cfg.encoder.state_goal,
                        readout=cfg.encoder.readout)
    frozen, heads = cfg.encoder.is_frozen, 1 if cfg.multitask else len(cfg.tasks)
    in_dim = enc.out_dim * (2 if lang_dim else 1) + 4
    if not frozen:
        enc.requires_grad_(True)
        enc = StackedEncoder([enc] * heads) if heads > 1 else enc
    return BCPolicy(enc, StackedHead(heads, in_dim, cfg.hidden), lang_dim=lang_dim, frozen_encoder=frozen)


def _param_groups(cfg: BCConfig, policy: BCPolicy) -> list[dict[str, Any]]:
    """The head's and a trained encoder's parameters, with their state-dict names (``param_names``: a
    travel checkpoint casts these and keeps the buffers, :mod:`clar_rl.storage.checkpoint_travel`)."""
    head = [(n, p) for n, p in policy.named_parameters() if not n.startswith("encoder.")]
    groups = [{"params": [p for _, p in head], "param_names": [n for n, _ in head], "lr": cfg.lr}]
    if not cfg.encoder.is_frozen:
        enc = list(policy.encoder.named_parameters())
        groups.append({"params": [p for _, p in enc], "param_names": [f"encoder.{n}" for n, _ in enc],
                       "lr": cfg.encoder.lr or cfg.lr})
    return groups


def make_optimizer(cfg: BCConfig, policy: BCPolicy) -> torch.optim.Optimizer:
    """Adam over the head (and a trained encoder, at its own lr); AdamW with ``cfg.weight_decay``.
    Fused kernels on CPU / CUDA (on a 2-core CPU 20 ms against 39 ms a step for 4 heads)."""
    fused = {"fused": True} if all(p.device.type in ("cpu", "cuda") for p in policy.parameters()) else {}
    if cfg.weight_decay:
        return torch.optim.AdamW(_param_groups(cfg, policy), weight_decay=cfg.weight_decay, **fused)
    return torch.optim.Adam(_param_groups(cfg, policy), **fused)


def _lr_factor(cfg: BCConfig, step: int, total: int) -> float:
    """Learning-rate multiplier of optimizer step ``step`` of ``total`` (of the step alone: resumable)."""
    if cfg.lr_schedule == "cosine":
        return 0.5 * (1.0 + math.cos(math.pi * step / max(1, total)))
    return 1.0


def _saved_prefixes(cfg: BCConfig) -> tuple[str, ...]:
    """State-dict prefixes a checkpoint leaves out: a frozen encoder (rebuilt from its own weights)."""
    return ("encoder.",) if cfg.encoder.is_frozen else ()


def _saved_state(model: torch.nn.Module, cfg: BCConfig) -> dict[str, torch.Tensor]:
    """Detached copies of the tensors of ``model`` a checkpoint holds."""
    return {k: v.detach().clone() for k, v in model.state_dict().items() if not k.startswith(_saved_prefixes(cfg))}


def _load_saved_state(model: torch.nn.Module, state: dict[str, torch.Tensor], cfg: BCConfig, what: str) -> None:
    result = model.load_state_dict(state, strict=False)
    missing = [k for k in result.missing_keys if not k.startswith(_saved_prefixes(cfg))]
    if missing or result.unexpected_keys:
        raise ConfigMismatch(f"{what} does not fit the policy: missing {missing[:5]}, unexpected {result.unexpected_keys[:5]}")


class WeightAverage:
    """An exponential moving average of a policy's weights (``cfg.ema``, in (0, 1)): what is evaluated
    and saved. :attr:`model`'s float tensors (those a checkpoint holds) follow ``avg <- d * avg +
    (1 - d) * live`` after optimizer step ``n`` of the run, ``d = min(decay, (1 + n) / (10 + n))``;
    integer buffers are copied. A function of the live weights and ``n`` alone: resumable."""

    def __init__(self, policy: BCPolicy, decay: float, skip: tuple[str, ...] = ()) -> None:
        self.decay = float(decay)
        self.model = copy.deepcopy(policy)
        live, avg = policy.state_dict(), self.model.state_dict()  # views of the modules' own tensors
        names = [n for n in live if not n.startswith(skip)]
        self._avg = [avg[n] for n in names if live[n].is_floating_point()]
        self._live = [live[n] for n in names if live[n].is_floating_point()]
        self._copied = [(avg[n], live[n]) for n in names if not live[n].is_floating_point()]

    def rate(self, step: int) -> float:
        return min(self.decay, (1.0 + step) / (10.0 + step))

    @torch.no_grad()
    def update(self, step: int) -> None:
        torch._foreach_lerp_(self._avg, self._live, 1.0 - self.rate(step))
        for a, b in self._copied:
            a.copy_(b)


def make_eval_pool(cfg: BCConfig, identity: dict[str, Any], tasks: list[str], backend: Backend, *,
                   keep_images: bool = False, camera_poses: dict | None = None, episodes: int | None = None,
                   render: bool | None = None) -> TaskPool:
    """A pool of one slot per episode and task (``episodes``, default ``cfg.eval_episodes``; at most
    ``cfg.eval_slots``: then in rounds) with the demos' cloud settings (``CloudSpec.from_record`` of
    ``identity``), the run's evaluation cameras (``camera_poses``: moved ones) on ``backend``.
    ``render=None``: only for a policy that reads clouds or kept images (rendering never touches
    the physics); ``False``: never (the scripted expert reads the state)."""
    cloud = CloudSpec.from_record(identity)
    if cfg.eval_cameras or camera_poses:
        cloud = cloud.replace(cameras=cfg.eval_cameras or cloud.cameras, camera_poses=camera_poses)
    if render is None:
        render = cfg.encoder.reads_clouds or keep_images
    return TaskPool(
        [t for t in tasks for _ in range(min(episodes or cfg.eval_episodes, cfg.eval_slots or math.inf))],
        cloud=cloud if render else cloud.replace(camera_poses=None), num_workers=cfg.num_workers,
        max_steps=cfg.eval_steps or identity["steps"], device=cfg.render_device, keep_images=keep_images,
        backend=backend, render=render)


@torch.no_grad()
def rollout_episodes(pool: TaskPool, policy: Any, seeds: dict[str, list[int]], steps: int, *,
                     extra: Any = None, stop_when_all_succeeded: bool = True, on_step: Any = None,
                     progress: bool = False, desc: str = "rollout", task_steps: dict[str, int] | None = None,
                     skip_finished: bool = False) -> dict[str, list[bool]]:
    """task -> success of each episode of ``seeds[task]``, in rounds of one batch of every slot: slot
    j of a task runs episode ``r * slots + j`` in round r (past the last: repeats it, uncounted).
    ``extra(episode)``: a round's per-slot entries from each slot's episode index; ``on_step``: the
    first round only; ``task_steps``: a task's own horizon (at most ``steps``)."""
    from tqdm import tqdm

    slots = {t: pool.groups[t].tolist() for t in pool.task_names}
    slot_steps = [min(steps, task_steps.get(t, steps)) for t in pool.tasks] if task_steps else None
    rounds = max(math.ceil(len(seeds[t]) / len(slots[t])) for t in slots)
    success: dict[str, list[bool]] = {t: [] for t in slots}

    def add_values(td):  # to every slot, or to those td["slot"] names (TaskPool.rollout's skip_finished)
        slot = td.get("slot", None)
        for k, v in values.items():
            v = v if slot is None else v[slot.to(v.device)]
            td.set(k, v.to(td.device) if td.device is not None else v)
        return td

    for r in range(rounds):
        episode = [0] * pool.num_slots
        for t, idx in slots.items():
            for j, i in enumerate(idx):
                episode[i] = min(r * len(idx) + j, len(seeds[t]) - 1)
        values = extra(episode) if extra is not None else None
        with tqdm(total=steps, desc=desc if rounds == 1 else f"{desc} ({r + 1}/{rounds})", unit="step", leave=False,
                  disable=not progress) as bar:
            result = pool.rollout(
                policy, [seeds[pool.tasks[i]][e] for i, e in enumerate(episode)], steps,
                transform=add_values if values else None,
                stop_when_all_succeeded=stop_when_all_succeeded, on_step=on_step if r == 0 else None, progress=bar,
                slot_steps=slot_steps, skip_finished=skip_finished)
        for t, idx in slots.items():
            success[t] += [bool(result.success[i]) for j, i in enumerate(idx) if r * len(idx) + j < len(seeds[t])]
    return success


@torch.no_grad()
def evaluate_policy(policy: BCPolicy, pool: TaskPool, cfg: BCConfig, *,
                    text_table: dict[str, torch.Tensor] | None = None, rerun_dir: Path | None = None,
                    rerun_episodes: int = 0, desc: str = "eval", seeds_of: Any = eval_seeds,
                    episodes: int | None = None) -> dict[str, dict[str, Any]]:
    """Roll ``policy`` out for ``episodes`` episodes per task (``None``: one per slot of ``pool``);
    returns task -> {n, successes, success_rate, seeds, success, ci95}. Episode i of a task starts
    from ``seeds_of(task, n)[i]`` (:func:`~clar_rl.rollout.val_seeds` for validation rollouts) and,
    with language, gets instruction ``i % k``, whichever round and slot runs it."""
    policy.eval()
    tasks = pool.task_names
    seeds = {t: seeds_of(t, episodes or len(pool.groups[t])) for t in tasks}

    def extra(episode: list[int]) -> dict[str, torch.Tensor]:
        values = {}
        if policy.lang_dim:
            feats = torch.zeros(pool.num_slots, policy.lang_dim)
            for t in tasks:
                idx = pool.groups[t].tolist()
                feats[idx] = instruction_features(t, len(seeds[t]), text_table)[[episode[i] for i in idx]]
            values[keys.TEXT_FEATURE] = feats
        if policy.head.num_heads > 1:
            values[keys.TASK_ID] = torch.tensor([cfg.tasks.index(t) for t in pool.tasks])
        return values

    loggers = []
    if rerun_dir is not None and rerun_episodes > 0:
        import rerun as rr

        rerun_dir.mkdir(parents=True, exist_ok=True)
        loggers = [(i, RerunLogger(rerun_dir / f"{t}_ep{j}.rrd", env_index=i))
                   for t in tasks for j, i in enumerate(pool.groups[t].tolist()[:rerun_episodes])]

    def on_step(step, td):
        for i, lg in loggers:
            lg.log(td, step=step)
            try:
                for d, v in enumerate(td.get("action")[i].tolist()):
                    lg.rec.log(f"action/{d}", rr.Scalars([v]))
            except Exception:  # noqa: BLE001 - action plots are a nicety of newer rerun versions
                pass

    try:
        success = rollout_episodes(pool, policy, seeds, cfg.eval_steps or pool.max_steps, extra=extra,
                                   stop_when_all_succeeded=cfg.stop_when_all_succeeded and not loggers,
                                   task_steps=cfg.eval_task_steps, skip_finished=cfg.eval_skip_finished and not loggers,
                                   on_step=on_step if loggers else None, progress=cfg.progress, desc=desc)
    finally:
        for _, lg in loggers:
            lg.close()
    return {t: {"n": len(seeds[t]), "successes": (k := sum(success[t])), "success_rate": k / len(seeds[t]),
                "seeds": seeds[t], "success": success[t], "ci95": wilson_interval(k, len(seeds[t]))} for t in tasks}


@torch.no_grad()
def _val_mse(policy: BCPolicy, data: list[TaskData], device: torch.device, chunk: int = 1024) -> list[float]:
    """Per task the MSE of the policy's actions on its validation rows, ``chunk`` rows a forward (NaN: none)."""
    policy.eval()
    out = []
    for h, d in enumerate(data):
        head, preds = 0 if policy.head.num_heads == 1 else h, []
        for i in range(0, d.val.batch_size[0], chunk):
            r = d.val[i:i + chunk].to(device)
            if policy.encoder is None or keys.FEATURE in r.keys():
                feat = r.get(keys.FEATURE)
            else:
                index = {k: r.get(k) for k in (keys.PATCH_CENTER_INDEX, keys.PATCH_INDEX) if k in r.keys()} or None
                tid = torch.full((r.batch_size[0],), head, dtype=torch.long, device=device) if policy.stacked else None
                feat = policy.encode(r.get(policy.encoder_key), tid, index)
            x = policy.head_input(feat, r.get(keys.ROBOT_STATE), r.get(keys.TEXT_FEATURE, None))
            preds.append(policy.head(x.unsqueeze(0).expand(policy.head.num_heads, -1, -1))[head])
        out.append(float(((torch.cat(preds) - d.val.get("action").to(device)) ** 2).mean()) if preds else float("nan"))
    return out


def _epoch_order(cfg: BCConfig, epoch: int, n: int, streams: int) -> torch.Tensor:
    """(streams, n) sample permutations of ``epoch``: a function of (seed, epoch) only (resumable)."""
    g = torch.Generator().manual_seed(cfg.seed * 1_000_003 + epoch)
    return torch.stack([torch.randperm(n, generator=g) for _ in range(streams)])


def _epoch_generator(cfg: BCConfig, epoch: int, device: torch.device, use: str) -> torch.Generator | None:
    """The draws of ``epoch`` for ``use`` (``augment`` or ``noise``: ``cfg.obs_noise``), of (seed, epoch)
    only like the sample order; ``None`` where that is off."""
    if not (cfg.augment.enabled if use == "augment" else cfg.obs_noise):
        return None
    offset = 2**40 if use == "augment" else 2**41
    return torch.Generator(device=device).manual_seed(offset + cfg.seed * 1_000_003 + epoch)


def train_step(policy: BCPolicy, opt: torch.optim.Optimizer, batch: TensorDict, *,
               noise: tuple[float, torch.Generator] | None = None, clip: float = 0.0, bf16: bool = False) -> torch.Tensor:
    """One optimizer step on ``batch (T, B)``, row block t task t's (T = the heads); returns the (T,)
    per-task losses. The loss is the sum of the tasks' MSEs, so every head (and stacked encoder)
    gets the gradient of its own task's loss. ``noise``, ``clip``: :func:`_fit`'s; ``bf16``: the
    forward passes under bf16 autocast, the loss and step in float32."""
    with torch.autocast(batch.device.type if batch.device is not None else "cpu", dtype=torch.bfloat16, enabled=bf16):
        x = policy.head_inputs(batch)
    return _fit(policy, opt, x, batch.get("action"), noise=noise, clip=clip, bf16=bf16)


def _fit(policy: BCPolicy, opt: torch.optim.Optimizer, x: torch.Tensor, y: torch.Tensor, *,
         noise: tuple[float, torch.Generator] | None = None, clip: float = 0.0, bf16: bool = False) -> torch.Tensor:
    """Step on the heads' input ``x (T, B, in_dim)`` and targets ``y (T, B, 4)``; (T,) losses.
    ``noise = (scale, generator)``: Gaussian noise of ``scale`` times each input column's standard
    deviation over its head's batch added to ``x``. ``clip``: each task's gradient norm at most ``clip``."""
    if noise is not None:
        scale, generator = noise
        std = x.detach().std(1, correction=0, keepdim=True)
        x = x + scale * std * torch.randn(x.shape, generator=generator, device=x.device, dtype=x.dtype)
    with torch.autocast(x.device.type, dtype=torch.bfloat16, enabled=bf16):
        out = policy.head(x)
    per_head = ((out.float() - y) ** 2).mean(dim=(1, 2))
    opt.zero_grad(set_to_none=True)
    per_head.sum().backward()
    if clip:
        _clip_per_head(opt, policy.head.num_heads, clip)
    opt.step()
    return per_head.detach()


@torch.no_grad()
def _clip_per_head(opt: torch.optim.Optimizer, heads: int, max_norm: float) -> torch.Tensor:
    """``torch.nn.utils.clip_grad_norm_`` per head of ``opt``'s gradients (with several heads every
    trained tensor is stacked ``(heads, ...)``); returns the (heads,) norms before clipping."""
    grads = [p.grad for g in opt.param_groups for p in g["params"] if p.grad is not None]
    if heads > 1 and any(g.dim() == 0 or g.shape[0] != heads for g in grads):
        raise RuntimeError(f"grad_clip per task needs every trained tensor stacked ({heads}, ...)")
    norm = torch.stack([g.pow(2).reshape(heads, -1).sum(1) for g in grads]).sum(0).sqrt()
    factor = (max_norm / (norm + 1e-6)).clamp(max=1.0)
    for g in grads:
        g.mul_(factor.view(heads, *([1] * (g.dim() - 1))) if heads > 1 else factor)
    return norm


def train_epoch(policy: BCPolicy, opt: torch.optim.Optimizer, data: list[TaskData], cfg: BCConfig, epoch: int,
                device: torch.device, average: WeightAverage | None = None) -> float:
    """One epoch over the train rows, every head stepping on a batch of its own task; the protocol's
    settings act here (learning rate per step, input noise, clipping, ``average`` after every step)."""
    policy.train()
    if cfg.multitask:
        streams = [TensorDict.cat([d.train for d in data])] if len(data) > 1 else [data[0].train]
    else:
        streams = [d.train for d in data]
    n, bs = min(s.batch_size[0] for s in streams), cfg.batch_size
    steps = n // bs if n >= bs else 1
    order = _epoch_order(cfg, epoch, n, len(streams)).to(device)
    generator = _epoch_generator(cfg, epoch, device, "augment")
    noise_gen = _epoch_generator(cfg, epoch, device, "noise")
    noise = (cfg.obs_noise, noise_gen) if noise_gen is not None else None
    base_lrs = [g["lr"] for g in _param_groups(cfg, policy)] if cfg.lr_schedule != "constant" else None
    step_losses = torch.zeros(steps, len(streams), device=device)  # checked once per epoch: no per-batch sync
    fast = all(keys.FEATURE in s.keys() for s in streams) and policy.lang_proj is None
    rows = torch.arange(len(streams), device=device).unsqueeze(1)
    if fast:
        # frozen features, no language: the head inputs are fixed, so stack them once per epoch
        # and gather each step's (T, B, D) batch with one indexing op (launch-bound otherwise)
        X = torch.stack([torch.cat([s.get(keys.FEATURE)[:n], s.get(keys.ROBOT_STATE)[:n]], -1) for s in streams]).to(device)
        Y = torch.stack([s.get("action")[:n] for s in streams]).to(device)
    else:
        # (T, n) rows on the device (a trained encoder's rows already are); one gather per step
        S = torch.stack([s[:n].to(device) for s in streams])
    for i in range(steps):
        step = epoch * steps + i
        if base_lrs is not None:
            f = _lr_factor(cfg, step, cfg.epochs * steps)
            for group, lr in zip(opt.param_groups, base_lrs):
                group["lr"] = lr * f
        idx = order[:, i * bs:(i + 1) * bs]
        if fast:
            per_head = _fit(policy, opt, X[rows, idx], Y[rows, idx], noise=noise, clip=cfg.grad_clip)
        else:
            batch = TensorDict({k: v[rows, idx] for k, v in S.items(True, True)}, batch_size=idx.shape, device=S.device)
            if generator is not None:  # independent draws per cloud (T, B, N, 3)
                pc = batch.get(keys.POINT_CLOUD)
                batch.set(keys.POINT_CLOUD, cfg.augment(pc.reshape(-1, *pc.shape[2:]), generator=generator).reshape(pc.shape))
            per_head = train_step(policy, opt, batch, noise=noise, clip=cfg.grad_clip,
                                  bf16=cfg.bf16 and not cfg.encoder.is_frozen)
        if average is not None:
            average.update(step)
        step_losses[i] = per_head
    bad = ~torch.isfinite(step_losses)
    if bool(bad.any()):  # before the epoch is checkpointed or evaluated
        batch, head = (int(v) for v in bad.nonzero()[0])
        raise NonFiniteLoss(
            f"training stopped: the loss is {float(step_losses[batch, head])} at epoch {epoch + 1} of {cfg.epochs}, "
            f"batch {batch + 1} of {steps} (task {'all tasks (multitask)' if cfg.multitask else cfg.tasks[head]}). "
            "Nothing of this epoch was saved; the run resumes from its last checkpoint. Check the demos (values far "
            f"outside the actions' [-1, 1]) or lower lr (now {cfg.lr}).")
    return float(step_losses.mean(1).sum()) / steps


def _save(run_dir: Path, sub: str, policy: BCPolicy, opt, epoch: int, cfg: BCConfig, keep: int,
          extra: dict[str, Any]) -> Path:
    """Checkpoint ``policy`` (the evaluated weights) under ``run_dir/sub``; ``extra``: the run's record
    (history, identities, paths, timings) and in the last checkpoint state dicts ``selected_state``
    (the selection so far), ``train_state`` (the live weights under ema) and ``travel_resumes`` (JSON)."""
    return save_checkpoint(run_dir / sub, model=policy, optimizer=opt, step=epoch, config=cfg.to_dict(), extra=extra,
                           keep_last=keep, exclude_prefixes=_saved_prefixes(cfg), seed=cfg.seed)


@torch.no_grad()
def _take_heads(dst: BCPolicy, src: BCPolicy, heads: list[int], cfg: BCConfig) -> None:
    """Copy heads ``heads`` of ``src`` into ``dst``: the rows of every saved tensor stacked ``(T, ...)``
    per head (with a stacked encoder, those tasks' encoders too); the other tensors whole."""
    T, have, rows = src.head.num_heads, src.state_dict(), torch.tensor(heads, dtype=torch.long)
    for k, v in dst.state_dict().items():
        if k.startswith(_saved_prefixes(cfg)):
            continue
        if T > 1 and v.dim() >= 1 and v.shape[0] == T:
            v[rows.to(v.device)] = have[k][rows.to(v.device)]
        else:
            v.copy_(have[k])


def train_bc(cfg: BCConfig) -> dict[str, Any]:
    """Train (or resume) and evaluate; writes the run directory; returns the results dict. Refused
    before anything is written: a missing encoder checkpoint or text features (``FileNotFoundError``),
    a ``run_dir`` holding anything but a run (``ForeignFolder``), a run that trained more epochs than
    asked or a resume under another identity (:class:`ConfigMismatch` naming each field),
    ``resume=true`` without a checkpoint (:class:`NothingToResume`), missing demos (``MissingDemos``).
    One process trains a run at a time (the run's lock)."""
    clock = RunClock()
    run_dir = Path(cfg.run_dir)
    inputs = bc_run.check_inputs(cfg)  # the frozen encoder and the text features exist (nothing written yet)
    last = resume_point(run_dir, bc_run.check_run_dir(run_dir, cfg.demos), bool(cfg.resume))
    if last is None and cfg.resume is True:
        raise NothingToResume(f"resume=true, but {run_dir} holds no checkpoint to resume. Drop resume=true to start "
                              "the run, or pass resume=auto (continue a run if there is one, else start it)")
    stored = None
    if last is not None:
        stored = bc_run.stored_identity(last, BCConfig)  # an older run's checkpoint: OlderArtifact
        # the config first (cheap, before a demo is read)
        bc_run.check_resume({k: v for k, v in stored.items() if k in cfg.identity()}, cfg.identity(), checkpoint=last,
                            allow=cfg.resume_allow_changes)
        done = int(read_manifest(last)["counts"]["step"])
        if done > cfg.epochs:
            raise ConfigMismatch(f"cannot resume from checkpoint {last}: the run has trained {done} epochs and epochs="
                                 f"{cfg.epochs} asks for fewer (its results are those of {done} epochs). Pass epochs="
                                 f"{done} or more, or use another run_dir.", [Difference("epochs", done, cfg.epochs)])
        complete = done >= cfg.epochs and (run_dir / "results.json").exists()
        if complete and not (Path(cfg.demos) / "manifest.json").exists():
            warnings.warn(f"{cfg.demos} holds no demo set: returning the recorded results of the complete run "
                          f"{run_dir} without checking its data", stacklevel=2)
            return json.loads((run_dir / "results.json").read_text())
    backend = Backend.parse(cfg.backend, cfg.tasks, cfg.render_device)
    data_id = bc_run.data_identity(cfg.demos, cfg.tasks, cfg.num_train + cfg.num_val)
    identity = bc_run.run_identity(cfg, data_id, backend, inputs)
    accepted = bc_run.check_resume(stored, identity, checkpoint=last, allow=cfg.resume_allow_changes) if last else []
    if last is not None and complete:  # its results as recorded, without loading demos, features or the policy
        return json.loads((run_dir / "results.json").read_text())
    with FolderLock(run_dir, purpose="training a behaviour-cloning run in"):
        if bc_run.check_run_dir(run_dir, cfg.demos) != last:
            raise RuntimeError(f"{run_dir} changed while this run was starting (another process wrote a checkpoint)")
        bc_run.write_run_record(run_dir, identity, cfg.to_dict(), accepted, fresh=last is None)
        return _train(cfg, run_dir, last, identity, clock, inputs)


def _train(cfg: BCConfig, run_dir: Path, last: Path | None, identity: dict[str, Any], clock: RunClock,
           inputs: dict[str, str]) -> dict[str, Any]:
    """The training loop: every ``eval_every`` epochs the evaluated weights are scored on the validation
    demos (and rollouts with ``select=val_rollouts``) and the evaluation seeds; then ``selected/``
    (the heads whose validation score improved), ``best/`` and ``checkpoints/`` are written."""
    from tqdm import tqdm

    device = resolve_device(cfg.device)
    text_table = load_text_features(inputs["text_features"]) if cfg.multitask else None
    lang_dim = next(iter(text_table.values())).shape[-1] if cfg.multitask else None
    # the encoder whose content the identity records (the step its path resolved to when checked)
    policy = build_policy(cfg, lang_dim, checkpoint=inputs.get("encoder.checkpoint")).to(device)
    if cfg.compile:  # BCConfig allows it only where the encoder is a StackedEncoder
        policy.encoder.compile_forward()
    with clock.section("features_s"):
        data, demo_identity = prepare_data(cfg, policy.encoder, device)
    opt = make_optimizer(cfg, policy)
    average = WeightAverage(policy, cfg.ema, _saved_prefixes(cfg)) if cfg.ema else None
    evaluated = average.model if average is not None else policy  # what is evaluated and saved
    chosen = copy.deepcopy(evaluated)  # every task's selected head so far
    # before: the interrupted part's seconds; travels: the resumes from travel checkpoints (results' travel_resumes)
    history, start, before, travels = [], 0, {}, []
    if last is not None:
        travel = travel_record(last)  # it holds no optimizer state: Adam starts from zero moments (a fresh `opt`)
        extra = load_checkpoint(last, evaluated, None if travel is not None else opt, map_location=device,
                                restore_rng=True).extra
        history, start = json.loads(extra["history"]), int(extra["epoch"])
        before, travels = json.loads(extra.get("timings") or "{}"), json.loads(extra.get("travel_resumes") or "[]")
        if travel is not None:
            dtype = travel.get("dtype", "?")
            note = f"resumed at epoch {start} from a travel checkpoint ({dtype} weights, Adam moments reset)"
            travels.append({"epoch": start, "dtype": dtype, "optimizer": "Adam moments reset",
                            "source_sha256": travel.get("source_sha256"), "note": note})
            warnings.warn(f"{last}: {note}; not bit-identical to an uninterrupted run", stacklevel=2)
        if average is not None:  # the live weights (a checkpoint written without the average: its weights)
            _load_saved_state(policy, extra.get("train_state") or _saved_state(evaluated, cfg), cfg, f"{last}'s train_state")
        if "selected_state" not in extra:
            raise OlderArtifact(last, "it records no selected_state (the selection so far)",
                                "a fresh run: python recipes/bc.py run_dir=<a new dir> (the same settings)")
        _load_saved_state(chosen, extra["selected_state"], cfg, f"{last}'s selected_state")
    (run_dir / "config.json").write_text(json.dumps(cfg.to_dict(), indent=2, default=str))
    val_rollouts = cfg.select == "val_rollouts"
    with clock.section("pool_start_s"):  # one pool serves both rollouts (in rounds where it has fewer slots)
        pool = None if start >= cfg.epochs else make_eval_pool(
            cfg, demo_identity, cfg.tasks, identity["backend"], keep_images=cfg.rerun_episodes > 0,
            episodes=max(cfg.eval_episodes, cfg.val_episodes if val_rollouts else 0))
    clock.before = float(before.get("total_s", 0.0))  # the earlier parts' wall clock
    for k in ("train_s", "eval_s") + (("val_eval_s",) if val_rollouts else ()):
        clock.seconds[k] = float(before.get(k, 0.0))
    best_mean = max((h["mean_success"] for h in history), default=-1.0)
    paths = json.dumps(bc_run.recorded_paths(cfg.to_dict(), run_dir))
    bar = tqdm(range(start, cfg.epochs), initial=start, total=cfg.epochs, desc=f"bc {'+'.join(cfg.tasks)}",
               unit="epoch", disable=not cfg.progress)
    loss = float("nan")
    with contextlib.nullcontext() if pool is None else pool:
        for epoch in bar:
            threads = torch.get_num_threads()
            if device.type == "cpu" and cfg.encoder.is_frozen and not cfg.augment.enabled:
                torch.set_num_threads(1)  # a batch-16 MLP gains nothing from threads; on shared cores contention slows it
            try:
                with clock.section("train_s"):
                    loss = train_epoch(policy, opt, data, cfg, epoch, device, average=average)
            finally:
                torch.set_num_threads(threads)
            done = epoch + 1
            if done % cfg.eval_every == 0 or done == cfg.epochs:
                with clock.section("val_eval_s" if val_rollouts else "eval_s"):
                    val = _val_mse(evaluated, data, device)
                    vres = (evaluate_policy(evaluated, pool, cfg, text_table=text_table, seeds_of=val_seeds,
                                            episodes=cfg.val_episodes, desc=f"validation rollouts epoch {done}")
                            if val_rollouts else None)
                final = done == cfg.epochs
                with clock.section("eval_s"):
                    res = evaluate_policy(
                        evaluated, pool, cfg, text_table=text_table, episodes=cfg.eval_episodes,
                        rerun_dir=run_dir / "eval_rollouts" if final else None,
                        rerun_episodes=cfg.rerun_episodes if final else 0, desc=f"eval epoch {done}")
                mean = sum(r["success_rate"] for r in res.values()) / len(res)
                tasks = {t: {"success_rate": r["success_rate"], "successes": r["successes"], "n": r["n"],
                             "val_mse": val[0 if cfg.multitask else cfg.tasks.index(t)],
                             **({"val_successes": vres[t]["successes"], "val_n": vres[t]["n"]} if vres else {})}
                         for t, r in res.items()}
                history.append({"epoch": done, "train_loss": loss, "mean_success": mean, "backend": pool.backend,
                                "cameras": list(identity["eval_cameras"]), "tasks": tasks})
                bar.set_postfix(loss=f"{loss:.4f}", success=f"{mean:.2f}")
                record = {"history": json.dumps(history), "identity": json.dumps(cfg.identity()), "epoch": done,
                          "run_identity": json.dumps(identity), "paths": paths, "format_version": BC_FORMAT_VERSION,
                          "timings": json.dumps({**clock.seconds, "total_s": clock.total()})}
                picked = selected_epochs(history, cfg.tasks, cfg.select, multitask=cfg.multitask)
                heads = sorted({0 if cfg.multitask else cfg.tasks.index(t) for t, e in picked.items() if e == done})
                if heads:
                    _take_heads(chosen, evaluated, heads, cfg)
                    _save(run_dir, "selected", chosen, None, done, cfg, 1, record)
                if mean > best_mean:
                    best_mean = mean
                    _save(run_dir, "best", evaluated, opt, done, cfg, 1, record)
                # last: a resume continues from it, so the selection and best above are never behind it;
                # travel_resumes: carried on by every later checkpoint (and its travel form)
                _save(run_dir, "checkpoints", evaluated, opt, done, cfg, 2,
                      {**record, "selected_state": _saved_state(chosen, cfg),
                       **({"train_state": _saved_state(policy, cfg)} if average is not None else {}),
                       **({"travel_resumes": json.dumps(travels)} if travels else {})})
    results = summarize(cfg, history, demo_identity, {**clock.seconds, "total_s": clock.total()})
    if travels:
        results["travel_resumes"] = travels
    return write_results(run_dir, results, history)


def load_policy(run_dir: str | Path, *, which: str = "best", cfg: BCConfig | None = None,
                device: str | torch.device = "cpu") -> tuple[BCPolicy, BCConfig]:
    """The policy (the evaluated weights) of a run's ``which`` checkpoint (:data:`CHECKPOINT_KINDS`) and
    its config. With ``cfg``, the checkpoint must have been made under it (else :class:`ConfigMismatch`
    naming the fields). The encoder's checkpoint and text features are found from any directory."""
    return _load_run_policy(run_dir, which=which, cfg=cfg, device=device)[:2]


def run_checkpoint(run_dir: str | Path, *, which: str = "best",
                   cfg: BCConfig | None = None) -> tuple[Path, BCConfig, dict[str, Any]]:
    """(path, config, recorded identity) of a run's ``which`` checkpoint (:data:`CHECKPOINT_KINDS`),
    without building the policy; the config's encoder checkpoint and text features are found from any
    directory. With ``cfg``, the checkpoint must have been made under it (else :class:`ConfigMismatch`)."""
    run_dir = Path(run_dir)
    sub = CHECKPOINT_KINDS.get(which)
    if sub is None:
        raise ValueError(f"which must be one of {', '.join(CHECKPOINT_KINDS)}, got {which!r}")
    path = latest_checkpoint(run_dir / sub)
    if path is None:
        raise FileNotFoundError(f"no {which} checkpoint under {run_dir} (expected {run_dir / sub}/step_*)")
    identity = bc_run.stored_identity(path, BCConfig)  # an older run's checkpoint: OlderArtifact
    stored = read_manifest(path)["config"]
    if cfg is not None:
        check_identity(BCConfig.from_dict(stored).identity(), cfg.identity(), error=ConfigMismatch,
                       what=f"checkpoint {path} (stored) does not match the config (requested)")
    extra = json.loads((path / "state.json").read_text()).get("extra") or {}
    paths = json.loads(extra.get("paths") or "{}")
    stored = json.loads(json.dumps(stored))
    stored["encoder"]["checkpoint"] = bc_run.find_recorded_path(stored["encoder"].get("checkpoint"),
                                                                "encoder.checkpoint", run_dir, paths)
    stored["text_features"] = bc_run.find_recorded_path(stored.get("text_features"), "text_features", run_dir, paths)
    return path, BCConfig.from_dict(stored), identity


def _load_run_policy(run_dir: str | Path, *, which: str, cfg: BCConfig | None,
                     device: str | torch.device) -> tuple[BCPolicy, BCConfig, dict[str, Any]]:
    """(policy, config, recorded identity) of a run's checkpoint."""
    path, run_cfg, identity = run_checkpoint(run_dir, which=which, cfg=cfg)
    lang_dim = next(iter(load_text_features(run_cfg.text_features).values())).shape[-1] if run_cfg.multitask else None
    policy = build_policy(run_cfg, lang_dim)
    load_checkpoint(path, policy, map_location="cpu", restore_rng=False)
    return policy.to(device).eval(), run_cfg, identity


def evaluate_run(run_dir: str | Path, *, camera_poses: dict | None = None, **options: Any) -> dict[str, Any]:
    """The keyword form of :func:`evaluate`: ``evaluate(EvalConfig(run_dir=run_dir, **options))``
    (``options``: :class:`EvalConfig`'s fields, with its defaults)."""
    return evaluate(EvalConfig(run_dir=os.fspath(run_dir), **options), camera_poses=camera_poses)


def evaluate(cfg: EvalConfig, *, camera_poses: dict | None = None) -> dict[str, Any]:
    """Evaluate a saved run's policy (``recipes/eval.py``) in one batched evaluation of its tasks, with
    what the run recorded (its demos' cloud settings, evaluation cameras, backend), from any
    directory; writes ``eval.json`` / ``eval.md`` to ``cfg.out_dir`` and returns what they hold. A run
    without the identity fields of ``cfg.expect`` is :class:`ConfigMismatch`. ``camera_poses``: moved
    evaluation cameras ``{camera: (xpos, xmat, fovy)}`` (the camera sweep)."""
    run_dir, which = Path(cfg.run_dir), cfg.which
    out_dir = Path(cfg.out_dir or run_dir / f"eval_{which}")
    # an evaluation writes only into an empty folder or one of its own (never a data set, a run, or a
    # user's eval.json): checked before the run is read, and again under the folder's lock
    own = dict(files=bc_run.EVAL_FILES, kinds=[bc_run.EVAL_KIND], what="evaluation", marker=MANIFEST_NAME,
               doing="write an evaluation into it")
    check_owned_dir(out_dir, **own)
    dev = resolve_device(cfg.device)
    policy, run_cfg, identity = _load_run_policy(run_dir, which=which, cfg=None, device=dev)
    if cfg.expect:
        bc_run.expect_check(identity, cfg.expect, f"{run_dir} ({which})")
    episodes = cfg.episodes or run_cfg.eval_episodes
    bc = dataclasses.replace(  # the run's config, as this evaluation runs it
        run_cfg, eval_episodes=episodes, eval_cameras=cfg.cameras or identity["eval_cameras"],
        eval_steps=cfg.steps or run_cfg.eval_steps, num_workers=cfg.num_workers, render_device=cfg.render_device,
        progress=cfg.progress, device=str(dev), backend=cfg.backend or identity["backend"],
        rerun_episodes=min(cfg.rerun_episodes, episodes))
    demos = identity["data"]["demos"]  # as the run recorded it, not the demo folder as it is now
    backend = Backend.parse(bc.backend, bc.tasks, bc.render_device)  # resolved once, before anything is written
    text_table = load_text_features(bc.text_features) if bc.multitask else None
    config = dataclasses.asdict(cfg)
    with owned_dir(out_dir, purpose="writing an evaluation into", **own):
        # the folder's marker first: an interrupted evaluation leaves a folder the next one may write
        write_manifest(out_dir, kind=bc_run.EVAL_KIND, format_version=1, config=config)
        t0 = time.perf_counter()
        with make_eval_pool(bc, demos, bc.tasks, backend, keep_images=cfg.rerun_episodes > 0,
                            camera_poses=camera_poses) as pool:
            res = evaluate_policy(policy, pool, bc, text_table=text_table, rerun_dir=out_dir / "rollouts",
                                  rerun_episodes=cfg.rerun_episodes, desc=f"eval {which}", episodes=bc.eval_episodes)
            physics = pool.backend
        out = {"run_dir": str(run_dir), "which": which, "backend": physics, "cameras": bc.eval_cameras or demos["cameras"],
               "train_cameras": demos["cameras"], "seconds": time.perf_counter() - t0, "tasks": res,
               "mean_success": sum(r["success_rate"] for r in res.values()) / len(res),
               "interval": "95 % Wilson score interval"}
        (out_dir / "eval.json").write_text(to_json(out, indent=2))
        lines = [f"# evaluation of {run_dir} ({which}), cameras {out['cameras']} (trained on {out['train_cameras']}), "
                 f"{physics} physics", "", "| task | success | (95 % CI) | episodes |", "|---|---|---|---|",
                 *(f"| {t} | {100 * r['success_rate']:.0f} % | {100 * r['ci95'][0]:.0f}-{100 * r['ci95'][1]:.0f} | "
                   f"{r['n']} |" for t, r in res.items()),
                 f"| **mean** | **{100 * out['mean_success']:.1f} %** | | |"]
        (out_dir / "eval.md").write_text("\n".join(lines) + "\n")
        write_manifest(out_dir, kind=bc_run.EVAL_KIND, format_version=1, config=config,
                       counts={"tasks": len(res), "episodes": sum(r["n"] for r in res.values())},
                       files=["eval.json", "eval.md"])
    out["table"] = "\n".join(lines)
    return out
