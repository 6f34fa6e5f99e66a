"""The model-agnostic training loop: :class:`Trainer`, its settings (:class:`TrainSteps`,
:class:`Checkpointing`, :class:`Runtime`, :class:`Callbacks`) and :func:`write_summary`.

``model(batch)`` returns a TensorDict (or dict) with a scalar ``loss`` and any other scalars worth
logging. On CPU a resumed run reproduces the uninterrupted run's losses bit for bit (same seed and
thread count): model, optimizer, scheduler, sampler and every global RNG are restored. A travel
checkpoint (:mod:`clar_rl.storage.checkpoint_travel`: bf16 weights, no optimizer state) restarts the
optimizer's moments, so its resume is not bit-identical by design.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import signal
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import torch
import torch.distributed as dist
from tensordict import TensorDictBase
from torch import nn

from clar_rl.core import check_int
from clar_rl.core.rng import capture_rng_state, seed_everything
from clar_rl.storage.checkpoint import (
    CHECKPOINTS_SUBDIR, latest_checkpoint, load_checkpoint, save_checkpoint, unwrap_model,
)
from clar_rl.storage.checkpoint_travel import travel_record
from clar_rl.storage.manifest import atomic_write_text, to_json
from clar_rl.training._distributed import (
    DistInfo, _collective_device, all_gather_objects, all_reduce_mean, barrier, get_rank, get_world_size,
    is_distributed, resolve_device,
)
from clar_rl.training._log import LossHistory
from clar_rl.training._resume import RunClock, resume_point
from clar_rl.training._sampling import ResumableSampler, _num_samples, fetch_batch, to_device

#: ``torch.compile`` modes a run may name (``compile=<mode>``; ``True`` is ``"default"``)
COMPILE_MODES = ("default", "reduce-overhead", "max-autotune", "max-autotune-no-cudagraphs")

log = logging.getLogger(__name__)


def autocast_context(device: str | torch.device, enabled: bool | None = None):
    """bf16 autocast on CUDA (default on; ``enabled=False`` turns it off); on CPU a no-op unless
    ``enabled=True`` (CPU bf16 autocast is slow and changes numerics, so never implicit)."""
    dev = torch.device(device)
    if not ((dev.type == "cuda") if enabled is None else enabled):
        return contextlib.nullcontext()
    return torch.autocast(device_type=dev.type, dtype=torch.bfloat16)


@dataclass
class TrainResult:
    step: int
    total_steps: int
    interrupted: bool
    signal: int | None
    last: dict[str, float]
    checkpoint: Path | None
    run_dir: Path
    wall_time_s: float
    resumed_from: int | None


class NonFiniteLoss(FloatingPointError):
    """Training produced a non-finite loss (the message names where); the last checkpoint is kept."""


@dataclass(frozen=True)
class TrainSteps:
    """``total_steps`` optimizer steps (the schedule's length) of ``batch_size`` samples per rank.
    ``stop_at_step``: end this run there (checkpointed; None: ``total_steps``). ``seed``: the
    sampler's; a fresh run seeds rank r's global RNG with ``seed + r``. ``grad_clip``: max global grad
    norm (None/0: none, no ``grad_norm`` column). ``rewarmup_steps``: after a resume from a travel
    checkpoint the LR is scaled by ``(k + 1) / rewarmup_steps`` on the k-th step (0: no ramp; saved
    in every checkpoint, so a resume inside it continues it)."""

    total_steps: int
    batch_size: int
    stop_at_step: int | None = None
    seed: int = 0
    grad_clip: float | None = None
    rewarmup_steps: int = 100

    def __post_init__(self) -> None:
        if self.stop_at_step is not None and not 1 <= self.stop_at_step <= self.total_steps:
            raise ValueError(f"stop_at_step must be in [1, total_steps={self.total_steps}], got {self.stop_at_step}")
        check_int("rewarmup_steps", self.rewarmup_steps, low=0)


@dataclass(frozen=True)
class Checkpointing:
    """``run_dir/checkpoints/`` every ``every`` steps (0: only at the end or on a signal);
    ``keep_last``, ``max_shard_bytes``, ``exclude`` (state prefixes not saved): :func:`save_checkpoint`'s;
    ``config`` and ``manifest_extra`` (e.g. the encoder's own config) go into every manifest;
    ``plot``: redraw ``loss_curves.png`` at every checkpoint (always at the end)."""

    every: int = 1000
    keep_last: int | None = 3
    max_shard_bytes: int = 15_000_000
    exclude: tuple[str, ...] = ()
    config: Any = None
    manifest_extra: Mapping[str, Any] | None = None
    plot: bool = True


@dataclass(frozen=True)
class Runtime:
    """``device`` (``"auto"``: cuda if available); ``bf16`` autocast (None: on for CUDA, off on CPU);
    ``compile``: ``torch.compile`` the forward (True, or one of :data:`COMPILE_MODES`; static shapes);
    ``dist``: from :func:`init_distributed` (None: the current process group, if any);
    ``find_unused_parameters``: DDP's; ``log_every``: steps between flushes of the losses, where ranks
    also agree on a pending stop signal; ``progress``: a progress bar on rank 0."""

    device: str | torch.device | None = "auto"
    bf16: bool | None = None
    compile: bool | str = False  # noqa: A003 - mirrors the config field
    dist: DistInfo | None = None
    find_unused_parameters: bool = False
    log_every: int = 10
    progress: bool = True

    def __post_init__(self) -> None:
        if not (isinstance(self.compile, bool) or self.compile in COMPILE_MODES):
            raise ValueError(f"compile must be True, False or one of {list(COMPILE_MODES)}; got {self.compile!r}")


@dataclass(frozen=True)
class Callbacks:
    """``prepare_batch``: ``batch -> batch`` on the device (None: :func:`to_device`); ``hooks``:
    ``hook(trainer, step, batch, output)`` after every step, on rank 0 only; ``after_optimizer_step``:
    called (no arguments) right after every ``optimizer.step()`` on every rank, e.g.
    ``CLARPretrainer.clamp_parameters_`` to keep the logit scale in range."""

    prepare_batch: Callable[[Any], Any] | None = None
    hooks: Sequence[Callable[["Trainer", int, Any, Any], None]] = ()
    after_optimizer_step: Callable[[], Any] | None = None


class _PlainOutput(nn.Module):
    """Returns the wrapped model's TensorDict output as a plain ``dict``: DDP with
    ``find_unused_parameters=True`` finds no tensor in a TensorDict output and fails at step 1
    ("Expected to mark a variable ready only once")."""

    def __init__(self, model: nn.Module):
        super().__init__()
        self.model = model

    def forward(self, *args: Any, **kwargs: Any) -> Any:
        out = self.model(*args, **kwargs)
        return dict(out.items()) if isinstance(out, TensorDictBase) else out


class Trainer:
    """Step-based training loop over an indexable data set (:func:`fetch_batch`); every 0-dim entry of
    the model's output is logged, the scheduler (or None) stepped once per optimizer step. ``run_dir``
    gets ``losses.csv``, ``loss_curves.png`` and ``checkpoints/``. On SIGINT/SIGTERM the step is
    finished, checkpointed and :meth:`fit` returns ``interrupted`` (a second signal stops at once)."""

    loss_key = "loss"

    def __init__(self, model: nn.Module, optimizer: torch.optim.Optimizer, scheduler: Any, data: Any,
                 run_dir: str | os.PathLike, steps: TrainSteps, checkpoints: Checkpointing = Checkpointing(),
                 runtime: Runtime = Runtime(), callbacks: Callbacks = Callbacks()):
        info = runtime.dist or DistInfo(get_rank(), int(os.environ.get("LOCAL_RANK", "0")), get_world_size(),
                                        dist.get_backend() if is_distributed() else None, resolve_device(runtime.device))
        self.dist, self.steps, self.checkpoints, self.runtime, self.callbacks = info, steps, checkpoints, runtime, callbacks
        self.device = resolve_device(runtime.device, info.local_rank)
        self.model = unwrap_model(model).to(self.device)
        self.optimizer, self.scheduler, self.data, self.run_dir = optimizer, scheduler, data, Path(run_dir)
        self.total_steps = steps.total_steps
        self.stop_at_step = steps.stop_at_step or steps.total_steps
        self.log_every = max(1, runtime.log_every)
        self.prepare_batch = callbacks.prepare_batch or (lambda b: to_device(b, self.device))
        #: (first step, length) of the LR ramp after a travel resume; None: no ramp
        self.rewarmup: tuple[int, int] | None = None
        self.sampler = ResumableSampler(_num_samples(data), steps.batch_size, seed=steps.seed, rank=info.rank,
                                        world_size=info.world_size)
        self.history = LossHistory(self.run_dir / "losses.csv")
        self.clock = RunClock()
        self.step = 0
        self._log_keys: list[str] | None = None
        self._pending: list[tuple[int, torch.Tensor, float]] = []
        self._last_row: dict[str, float] = {}
        self._stop_signal: int | None = None
        self._last_saved_step: int | None = None
        self._start_step = 0

        self.ddp_model: nn.Module = self.model if not info.distributed else nn.parallel.DistributedDataParallel(
            _PlainOutput(self.model), device_ids=[self.device.index] if self.device.type == "cuda" else None,
            find_unused_parameters=runtime.find_unused_parameters)
        c = runtime.compile
        self.forward_model: Callable[[Any], Any] = (
            torch.compile(self.ddp_model, mode=None if c is True else c, dynamic=False) if c else self.ddp_model)

    def save(self) -> Path | None:
        """Checkpoint the current step (collective: every rank's RNG state is gathered; rank 0 writes)."""
        self._flush()
        rng = {"per_rank": all_gather_objects(capture_rng_state()), "sampler": self.sampler.state_dict(),
               "world_size": self.dist.world_size}
        path, c = None, self.checkpoints
        extra: dict[str, Any] = {"elapsed_s": self.clock.total(), "total_steps": self.total_steps}
        if self.rewarmup is not None:  # only after a travel resume: a plain run's extra is as it always was
            extra["rewarmup"] = {"start": self.rewarmup[0], "steps": self.rewarmup[1]}
        if self.dist.is_main:
            path = save_checkpoint(
                self.run_dir / CHECKPOINTS_SUBDIR, model=self.model, optimizer=self.optimizer, scheduler=self.scheduler,
                step=self.step, rng_state=rng, config=c.config, extra=extra, max_shard_bytes=c.max_shard_bytes,
                keep_last=c.keep_last, exclude_prefixes=c.exclude, seed=self.steps.seed,
                manifest_extra=dict(c.manifest_extra or {}),
            )
            if c.plot:
                self.plot()
        self._last_saved_step = self.step
        return path

    def restore(self, path: str | os.PathLike | None = None) -> int:
        """Load ``path`` (default: the run dir's latest checkpoint) into model, optimizer, scheduler,
        sampler and this rank's RNG; truncate the loss CSV to the restored step. From a travel
        checkpoint the optimizer starts empty at the schedule's LR, which is ramped back over
        ``rewarmup_steps`` steps (logged as a warning)."""
        target = path or latest_checkpoint(self.run_dir)
        if target is None:
            raise FileNotFoundError(f"no checkpoint in {self.run_dir}")
        travel = travel_record(target)
        info = load_checkpoint(target, self.model, None if travel is not None else self.optimizer, self.scheduler,
                               map_location="cpu", sampler=self.sampler, restore_rng=True, rank=self.dist.rank)
        self.step = self._last_saved_step = info.step
        extra = info.extra if isinstance(info.extra, Mapping) else {}
        self.clock.before = float(extra.get("elapsed_s", self.clock.before))
        ramp = extra.get("rewarmup")
        self.rewarmup = (int(ramp["start"]), int(ramp["steps"])) if isinstance(ramp, Mapping) else None
        if travel is not None:  # empty optimizer state, the restored schedule's LR, a new LR ramp
            self.optimizer.state.clear()
            last_lr = getattr(self.scheduler, "get_last_lr", None)
            for group, lr in zip(self.optimizer.param_groups, last_lr() if last_lr is not None else ()):
                group["lr"] = lr
            n = self.steps.rewarmup_steps
            self.rewarmup = (self.step, n) if n > 0 else None
            if self.dist.is_main:
                ramp = (f"the LR is re-warmed linearly over {n} steps (steps {self.step + 1}-{self.step + n}, "
                        "optim.rewarmup_steps)") if n else "no LR re-warm-up (rewarmup_steps=0)"
                log.warning("resuming from travel checkpoint %s (weights stored in %s): the optimizer state was "
                            "dropped, AdamW restarts from zero moments; %s", info.path, travel.get("dtype", "?"), ramp)
        if self.dist.is_main:
            self.history.truncate(self.step)
        return self.step

    def _scalars(self, out: Any) -> torch.Tensor:
        if self._log_keys is None:
            # Every 0-dim entry is logged, counters included (CLAR reports e.g. local_num_valid).
            keys = [k for k, v in out.items() if isinstance(k, str) and isinstance(v, torch.Tensor) and v.numel() == 1]
            if self.loss_key not in keys:
                raise KeyError(f"model output has no scalar {self.loss_key!r} (got {list(out.keys())})")
            self._log_keys = [self.loss_key] + sorted(k for k in keys if k != self.loss_key)
        # .to(device): a model may return some scalars on the CPU (counters, constants).
        vals = [out[k].detach().reshape(()).to(self.device, torch.float32, non_blocking=True) for k in self._log_keys]
        return torch.stack(vals)

    def _flush(self) -> None:
        """The buffered per-step scalars to the CSV (rank 0), averaged over ranks in one collective
        (buffered: no ``.item()`` sync per step on GPU)."""
        if not self._pending or self._log_keys is None:
            return
        steps, vals, lrs = zip(*self._pending)
        self._pending = []
        vals = all_reduce_mean(torch.stack(vals))
        cols = list(self._log_keys) + (["grad_norm"] if self.steps.grad_clip else [])
        rows = [{"step": s, **dict(zip(cols, r)), "lr": lr} for s, r, lr in zip(steps, vals.cpu().tolist(), lrs)]
        if self.dist.is_main:
            self.history.extend(rows)
            self._log_progress(rows[-1])
        self._last_row = rows[-1]
        bad = [r["step"] for r in rows if not math.isfinite(r[self.loss_key])]
        if bad:
            raise NonFiniteLoss(f"non-finite {self.loss_key} at step(s) {bad[:5]}; last good checkpoint is kept")

    def _log_progress(self, row: Mapping[str, Any]) -> None:
        """One log line per flush (the recipe puts it on the console and into ``pretrain.log``)."""
        step, done = int(row["step"]), int(row["step"]) - self._start_step
        per_step = (time.perf_counter() - self.clock.start) / done if done > 0 else float("nan")
        eta = per_step * (self.total_steps - step)
        eta_s = time.strftime("%H:%M:%S", time.gmtime(eta)) if math.isfinite(eta) and eta < 86400 * 30 else "?"
        others = "  ".join(f"{k} {row[k]:.4g}" for k in (self._log_keys or [])[1:] if k.startswith("loss_") and k in row)
        log.info("step %d/%d  %s %.4g  %s  lr %.3g  %.3g s/step  ETA %s",
                 step, self.total_steps, self.loss_key, row[self.loss_key], others, row["lr"], per_step, eta_s)

    def plot(self) -> Path | None:
        return (self.history.plot(self.run_dir / "loss_curves.png", title=str(self.run_dir.name))
                if self.dist.is_main else None)

    def _install_signals(self) -> dict[int, Any]:
        if threading.current_thread() is not threading.main_thread():
            return {}

        def handler(signum, frame):  # noqa: ARG001
            if self._stop_signal is not None:  # second signal: stop now, without a checkpoint
                raise KeyboardInterrupt
            self._stop_signal = signum

        return {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}

    def _stop_agreed(self) -> bool:
        if not self.dist.distributed:
            return self._stop_signal is not None
        flag = torch.tensor([1.0 if self._stop_signal is not None else 0.0], device=_collective_device())
        dist.all_reduce(flag, op=dist.ReduceOp.MAX)
        return bool(flag.item() > 0)

    def train_step(self, batch: Any) -> Any:
        """One optimizer step; returns the model output."""
        with autocast_context(self.device, self.runtime.bf16):
            out = self.forward_model(batch)
        loss = out[self.loss_key]
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = None
        if self.steps.grad_clip:
            grad_norm = torch.nn.utils.clip_grad_norm_([p for g in self.optimizer.param_groups for p in g["params"]],
                                                       self.steps.grad_clip)
        scheduled = [g["lr"] for g in self.optimizer.param_groups]
        k = None if self.rewarmup is None else self.step - self.rewarmup[0]
        if k is not None and 0 <= k < self.rewarmup[1]:
            # LR * (k + 1) / ramp length for this step only: the groups keep the schedule's LR (checkpoints store it)
            for g in self.optimizer.param_groups:
                g["lr"] = g["lr"] * ((k + 1) / self.rewarmup[1])
        lr = float(self.optimizer.param_groups[0]["lr"])
        try:
            self.optimizer.step()
        finally:
            for g, v in zip(self.optimizer.param_groups, scheduled):
                g["lr"] = v
        if self.callbacks.after_optimizer_step is not None:
            self.callbacks.after_optimizer_step()
        if self.scheduler is not None:
            self.scheduler.step()
        self.step += 1
        vals = self._scalars(out)
        if grad_norm is not None:
            vals = torch.cat([vals, grad_norm.detach().float().reshape(1).to(vals.device)])
        self._pending.append((self.step, vals, lr))
        return out

    def fit(self, resume: bool = False) -> TrainResult:
        """Train until ``stop_at_step`` (default ``total_steps``) or a signal. ``resume``: continue from the
        run dir's latest checkpoint, if any; without it a run dir holding checkpoints is refused."""
        self.clock = RunClock()
        checkpoint = resume_point(self.run_dir, latest_checkpoint(self.run_dir), resume)
        resumed_from = self.restore(checkpoint) if checkpoint is not None else None
        if checkpoint is None:
            if self.dist.is_main:
                self.run_dir.mkdir(parents=True, exist_ok=True)
                self.history.reset()
            seed_everything(self.steps.seed + self.dist.rank)
        barrier()
        # A stream (clar_rl.data.StreamData) renders new episodes after a resume, not those seen.
        resume_at = getattr(self.data, "resume_at", None)
        if callable(resume_at):
            first = resume_at(self.step)
            if first and self.dist.is_main:
                log.info("stream resumed at step %d: training episodes from %d on", self.step, first)

        from tqdm.auto import tqdm

        self._start_step = self.step
        if self.dist.is_main:
            if resumed_from is not None:
                log.info("resumed %s at step %d of %d", self.run_dir, self.step, self.total_steps)
            else:
                log.info("training %s: %d steps, batch %d per rank x %d rank(s), device %s",
                         self.run_dir, self.total_steps, self.steps.batch_size, self.dist.world_size, self.device)
        pbar = tqdm(total=self.total_steps, initial=self.step, disable=not (self.runtime.progress and self.dist.is_main),
                    dynamic_ncols=True, desc="train")
        old_handlers = self._install_signals()
        self.ddp_model.train()
        interrupted = False
        try:
            while self.step < self.stop_at_step:
                batch = self.prepare_batch(fetch_batch(self.data, self.sampler.next_batch()))
                out = self.train_step(batch)
                step = self.step
                if self.dist.is_main:
                    for hook in self.callbacks.hooks:
                        hook(self, step, batch, out)
                boundary = step % self.log_every == 0 or step in (self.total_steps, self.stop_at_step)
                ckpt_due = self.checkpoints.every > 0 and step % self.checkpoints.every == 0
                if boundary or ckpt_due or not self.dist.distributed and self._stop_signal is not None:
                    self._flush()
                    if self._last_row:
                        pbar.set_postfix({k: f"{v:.4g}" for k, v in self._last_row.items() if k in (self.loss_key, "lr")})
                pbar.update(1)
                if ckpt_due:
                    self.save()
                # Ranks agree on a stop only where they all are (log/checkpoint boundaries), so
                # every rank leaves the loop after the same step and the checkpoint is collective.
                if (boundary or ckpt_due or not self.dist.distributed) and self._stop_agreed():
                    interrupted = True
                    break
            if self._last_saved_step != self.step:
                self.save()
            else:
                self._flush()
            if not self.checkpoints.plot:  # otherwise the final checkpoint drew it
                self.plot()
            barrier()
        finally:
            pbar.close()
            for sig, h in old_handlers.items():
                signal.signal(sig, h)
        return TrainResult(step=self.step, total_steps=self.total_steps, interrupted=interrupted,
                           signal=self._stop_signal if interrupted else None, last=dict(self._last_row),
                           checkpoint=latest_checkpoint(self.run_dir) if self.dist.is_main else None,
                           run_dir=self.run_dir, wall_time_s=self.clock.total(), resumed_from=resumed_from)


def write_summary(run_dir: str | os.PathLike, result: TrainResult, *, tail: int = 50, extra: Mapping[str, Any] | None = None) -> Path:
    """``summary.json``: final logged values, their mean over the last ``tail`` logged steps, step counts,
    interruption, checkpoint and wall time (non-finite values as null: strict JSON)."""
    run_dir = Path(run_dir)
    rows = LossHistory(run_dir / "losses.csv").read()
    last_rows = rows[-tail:]
    keys = [k for k in (rows[-1] if rows else {}) if k != "step"]
    summary = {"final": dict(result.last) or (dict(rows[-1]) if rows else {}),
               "tail_mean": {k: float(np.mean([r[k] for r in last_rows if k in r])) for k in keys},
               "tail_steps": len(last_rows), "step": result.step, "total_steps": result.total_steps,
               "completed": result.step >= result.total_steps, "interrupted": result.interrupted,
               "signal": result.signal, "resumed_from": result.resumed_from,
               "checkpoint": str(result.checkpoint) if result.checkpoint else None, "wall_time_s": result.wall_time_s,
               **(dict(extra) if extra else {})}
    return atomic_write_text(run_dir / "summary.json", to_json(summary, indent=2))
