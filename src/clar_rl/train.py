"""Generic, model-agnostic training-loop pieces used by the CLAR recipes.

- :func:`build_optimizer` / :func:`cosine_with_warmup`: AdamW without weight decay on biases,
  norms, positional embeddings, tokens and the contrastive ``logit_scale``; linear warm-up then
  cosine decay, stepped once per optimizer step (Point-MAE's recipe, per step instead of per epoch).
- :class:`ResumableSampler`: epoch-seeded permutations sharded by DDP rank with state
  ``(epoch, position)``, so a resumed run draws exactly the batches the uninterrupted run would.
- :func:`autocast_context`: bf16 autocast on CUDA, a no-op on CPU unless asked for.
- :class:`LossHistory`: per-step losses in a CSV (truncated on resume) and a PNG of the curves.
- :func:`init_distributed` and friends: torchrun env vars, nccl on CUDA else gloo.
- :class:`Trainer`: the loop (progress bar on rank 0, periodic + final checkpoints, resume, graceful
  SIGINT/SIGTERM, optional ``torch.compile``).

The model contract is the one of ``clar_rl.models.CLARPretrainer``: ``model(batch)`` returns a
TensorDict (or dict) with a scalar ``loss`` and any other scalar entries worth logging.
Determinism: on CPU, a run resumed from a checkpoint reproduces the uninterrupted run's losses
bit for bit (same seed, same thread count), because the model, optimizer, scheduler, sampler and
every global RNG are restored exactly.
"""

from __future__ import annotations

import contextlib
import csv
import json
import logging
import math
import os
import random
import signal
import threading
import time
import warnings
from dataclasses import dataclass, field
from datetime import timedelta
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

import numpy as np
import torch
import torch.distributed as dist
from tensordict import TensorDictBase
from torch import nn

from clar_rl.checkpoint import (
    CHECKPOINTS_SUBDIR,
    capture_rng_state,
    latest_checkpoint,
    load_checkpoint,
    save_checkpoint,
    unwrap_model,
)
from clar_rl.store import ArtifactMismatch, check_identity, differences

log = logging.getLogger(__name__)

__all__ = [
    "NO_DECAY_PATTERNS",
    "split_weight_decay_params",
    "build_optimizer",
    "cosine_warmup_factor",
    "cosine_with_warmup",
    "ResumableSampler",
    "fetch_batch",
    "to_device",
    "autocast_context",
    "resolve_device",
    "seed_everything",
    "LossHistory",
    "DistInfo",
    "init_distributed",
    "cleanup_distributed",
    "is_distributed",
    "get_rank",
    "get_world_size",
    "is_main_process",
    "barrier",
    "all_reduce_mean",
    "all_gather_objects",
    "broadcast_object",
    "TrainResult",
    "Trainer",
    "write_summary",
    "ConfigMismatchError",
    "config_differences",
    "check_resume_config",
]

# ----------------------------------------------------------------------------------------------
# Optimizer and schedule
# ----------------------------------------------------------------------------------------------

#: A parameter whose dotted name has a component containing one of these is not weight-decayed.
#: Positional embeddings include the weights of Point-MAE's pos-embedding MLP (a module called
#: ``pos_embed``): decaying them pulls the centre encoding towards zero, which only hurts.
NO_DECAY_PATTERNS: tuple[str, ...] = (
    "pos_embed",
    "pos_emb",
    "positional_embedding",
    "cls_pos",
    "cls_token",
    "mask_token",
    "logit_scale",
)

_NORM_TYPES: tuple[type, ...] = (
    nn.modules.batchnorm._NormBase,
    nn.LayerNorm,
    nn.GroupNorm,
    nn.LocalResponseNorm,
    nn.RMSNorm,
)


def split_weight_decay_params(
    model: nn.Module, no_decay_patterns: Sequence[str] = NO_DECAY_PATTERNS
) -> tuple[list[tuple[str, nn.Parameter]], list[tuple[str, nn.Parameter]]]:
    """(decay, no_decay) lists of ``(name, parameter)`` over the trainable parameters.

    No decay: parameters of normalisation modules, biases, anything with fewer than 2 dimensions
    (norm gains, scalars such as ``logit_scale``), and names matching ``no_decay_patterns``.
    Frozen parameters (``requires_grad=False``, e.g. a frozen teacher) are left out entirely."""
    norm_params = {
        id(p) for m in model.modules() if isinstance(m, _NORM_TYPES) for p in m.parameters(recurse=False)
    }
    decay: list[tuple[str, nn.Parameter]] = []
    no_decay: list[tuple[str, nn.Parameter]] = []
    for name, p in model.named_parameters():
        if not p.requires_grad:
            continue
        parts = name.split(".")
        skip = (
            id(p) in norm_params
            or parts[-1] == "bias"
            or p.ndim < 2
            or any(pat in part for part in parts for pat in no_decay_patterns)
        )
        (no_decay if skip else decay).append((name, p))
    return decay, no_decay


def build_optimizer(
    model: nn.Module,
    lr: float,
    weight_decay: float,
    betas: Sequence[float] = (0.9, 0.999),
    *,
    eps: float = 1e-8,
    no_decay_patterns: Sequence[str] = NO_DECAY_PATTERNS,
    fused: bool | None = None,
) -> torch.optim.AdamW:
    """AdamW with two param groups, ``"decay"`` (``weight_decay``) and ``"no_decay"`` (0), see
    :func:`split_weight_decay_params`. Groups carry ``group_name`` and ``param_names`` so a
    checkpoint says which tensor each optimizer slot belongs to."""
    decay, no_decay = split_weight_decay_params(model, no_decay_patterns)
    groups = []
    for group_name, items, wd in (("decay", decay, weight_decay), ("no_decay", no_decay, 0.0)):
        if items:
            groups.append(
                {
                    "params": [p for _, p in items],
                    "param_names": [n for n, _ in items],
                    "weight_decay": wd,
                    "group_name": group_name,
                }
            )
    if not groups:
        raise ValueError("model has no trainable parameters")
    return torch.optim.AdamW(groups, lr=lr, betas=tuple(betas), eps=eps, fused=fused)


def cosine_warmup_factor(step: int, warmup_steps: int, total_steps: int, min_lr_ratio: float = 0.0) -> float:
    """LR multiplier used for optimizer step ``step`` (0-based):

    - ``step < warmup_steps``: ``(step + 1) / warmup_steps`` (never 0, so the first step learns);
    - ``warmup_steps <= step <= total_steps``:
      ``min_lr_ratio + (1 - min_lr_ratio) * 0.5 * (1 + cos(pi * (step - warmup_steps) / max(1, total_steps - warmup_steps)))``;
    - afterwards: ``min_lr_ratio``.
    """
    if step < warmup_steps:
        return (step + 1) / warmup_steps
    progress = min(1.0, (step - warmup_steps) / max(1, total_steps - warmup_steps))
    return min_lr_ratio + (1.0 - min_lr_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))


def cosine_with_warmup(
    optimizer: torch.optim.Optimizer, warmup_steps: int, total_steps: int, min_lr_ratio: float = 0.0
) -> torch.optim.lr_scheduler.LambdaLR:
    """``LambdaLR`` over :func:`cosine_warmup_factor`. The lambda is a plain closure on purpose:
    ``LambdaLR.state_dict`` does not store plain functions, so a resumed run keeps the schedule
    of its own config (only ``last_epoch`` comes from the checkpoint)."""
    if warmup_steps < 0 or total_steps < 1:
        raise ValueError(f"need warmup_steps >= 0 and total_steps >= 1, got {warmup_steps}, {total_steps}")

    def factor(step: int) -> float:
        return cosine_warmup_factor(step, warmup_steps, total_steps, min_lr_ratio)

    return torch.optim.lr_scheduler.LambdaLR(optimizer, factor)


# ----------------------------------------------------------------------------------------------
# Sampling
# ----------------------------------------------------------------------------------------------


class ResumableSampler:
    """Infinite stream of index batches: one seeded permutation per epoch, sharded by rank.

    Epoch ``e`` uses ``randperm(num_samples)`` from a generator seeded by ``(seed, e)`` (identical
    on every rank, independent of the global RNG); it is cut to a multiple of ``world_size`` and
    rank ``r`` takes ``perm[r::world_size]`` (as ``DistributedSampler`` does). Batches are
    consecutive slices of the rank's shard; the incomplete tail of an epoch is dropped, so every
    step sees ``batch_size`` samples. With this layout, ``world_size`` ranks with batch ``b`` see
    together exactly the samples of one process with batch ``world_size * b``.

    State: ``(epoch, position)`` with position = samples of the shard already consumed.
    """

    def __init__(
        self,
        num_samples: int,
        batch_size: int,
        *,
        seed: int = 0,
        rank: int = 0,
        world_size: int = 1,
        shuffle: bool = True,
    ):
        if not 0 <= rank < world_size:
            raise ValueError(f"rank {rank} outside world_size {world_size}")
        self.num_samples = int(num_samples)
        self.batch_size = int(batch_size)
        self.seed = int(seed)
        self.rank = rank
        self.world_size = world_size
        self.shuffle = shuffle
        self.per_rank = self.num_samples // world_size
        if self.per_rank < self.batch_size:
            raise ValueError(
                f"{num_samples} samples over {world_size} ranks give {self.per_rank} per rank, fewer than batch_size {batch_size}"
            )
        self.epoch = 0
        self.position = 0
        self._shard: torch.Tensor | None = None
        self._shard_epoch = -1

    @property
    def batches_per_epoch(self) -> int:
        return self.per_rank // self.batch_size

    def _epoch_shard(self, epoch: int) -> torch.Tensor:
        if self._shard_epoch != epoch:
            if self.shuffle:
                # SeedSequence mixes (seed, epoch) so that (seed=0, epoch=1) and (seed=1, epoch=0) differ.
                mixed = int(np.random.SeedSequence([self.seed, epoch]).generate_state(1, np.uint64)[0] >> 1)
                perm = torch.randperm(self.num_samples, generator=torch.Generator().manual_seed(mixed))
            else:
                perm = torch.arange(self.num_samples)
            self._shard = perm[: self.per_rank * self.world_size][self.rank :: self.world_size].clone()
            self._shard_epoch = epoch
        assert self._shard is not None
        return self._shard

    def next_batch(self) -> torch.Tensor:
        """Indices ``(batch_size,)`` int64 of the next batch of this rank."""
        if self.position + self.batch_size > self.per_rank:
            self.epoch += 1
            self.position = 0
        idx = self._epoch_shard(self.epoch)[self.position : self.position + self.batch_size]
        self.position += self.batch_size
        return idx

    def __iter__(self):
        while True:
            yield self.next_batch()

    def state_dict(self) -> dict[str, int]:
        return {
            "epoch": self.epoch,
            "position": self.position,
            "seed": self.seed,
            "num_samples": self.num_samples,
            "batch_size": self.batch_size,
            "world_size": self.world_size,
        }

    def load_state_dict(self, state: Mapping[str, int]) -> None:
        if int(state["num_samples"]) != self.num_samples:
            raise ValueError(f"sampler state is for {state['num_samples']} samples, the data has {self.num_samples}")
        if int(state.get("seed", self.seed)) != self.seed:
            warnings.warn(f"sampler seed changed from {state['seed']} to {self.seed}: the sample order will differ", stacklevel=2)
        self.epoch = int(state["epoch"])
        position = int(state["position"])
        old_ws = int(state.get("world_size", self.world_size))
        if old_ws != self.world_size:
            # Same global progress through the epoch, but the shards differ: not bit-exact.
            position = position * old_ws // self.world_size
            warnings.warn(f"resuming with world_size {self.world_size} instead of {old_ws}: sample order is not identical", stacklevel=2)
        self.position = min(position, self.per_rank)


def fetch_batch(data: Any, idx: torch.Tensor) -> Any:
    """``data.get_batch(idx)`` when the data set defines it (e.g. samples joined with cached
    teacher features); ``data[idx]`` for a TensorDict (memory-mapped ones read just those rows) or a
    tensor; dict of those -> dict; a map-style dataset -> its items stacked (TensorDicts) or
    default-collated."""
    if hasattr(data, "get_batch"):
        return data.get_batch(idx)
    if isinstance(data, torch.Tensor) or hasattr(data, "batch_size"):
        return data[idx]
    if isinstance(data, Mapping):
        return {k: fetch_batch(v, idx) for k, v in data.items()}
    items = data.__getitems__(idx.tolist()) if hasattr(data, "__getitems__") else [data[i] for i in idx.tolist()]
    if items and hasattr(items[0], "batch_size"):
        return torch.stack(items)
    return torch.utils.data.default_collate(items)


def _num_samples(data: Any) -> int:
    if isinstance(data, Mapping) and not hasattr(data, "batch_size"):
        return len(next(iter(data.values())))
    return len(data)


def to_device(batch: Any, device: torch.device | str, non_blocking: bool = True) -> Any:
    """Move a TensorDict / tensor / (nested) dict / list of tensors to ``device``."""
    if isinstance(batch, torch.Tensor) or hasattr(batch, "batch_size"):
        return batch.to(device, non_blocking=non_blocking)
    if isinstance(batch, Mapping):
        return {k: to_device(v, device, non_blocking) for k, v in batch.items()}
    if isinstance(batch, (list, tuple)):
        return type(batch)(to_device(v, device, non_blocking) for v in batch)
    return batch


# ----------------------------------------------------------------------------------------------
# Devices, precision, seeds
# ----------------------------------------------------------------------------------------------


def resolve_device(device: str | torch.device | None = "auto", local_rank: int = 0) -> torch.device:
    """``"auto"``/None -> ``cuda:<local_rank>`` when CUDA is available, else ``cpu``; a bare
    ``"cuda"`` gets the local rank's device index."""
    if device is None or str(device) == "auto":
        return torch.device("cuda", local_rank) if torch.cuda.is_available() else torch.device("cpu")
    dev = torch.device(device)
    if dev.type == "cuda" and dev.index is None:
        dev = torch.device("cuda", local_rank)
    return dev


def autocast_context(device: str | torch.device, enabled: bool | None = None, dtype: torch.dtype = torch.bfloat16):
    """bf16 autocast on CUDA (default on; ``enabled=False`` turns it off); on CPU a no-op unless
    ``enabled=True`` (CPU bf16 autocast is slow and changes numerics, so never implicit)."""
    dev = torch.device(device)
    on = (dev.type == "cuda") if enabled is None else bool(enabled)
    if not on:
        return contextlib.nullcontext()
    return torch.autocast(device_type=dev.type, dtype=dtype)


def seed_everything(seed: int) -> None:
    """Seed torch (CPU and CUDA), numpy's global RNG and Python's ``random``."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


# ----------------------------------------------------------------------------------------------
# Loss history
# ----------------------------------------------------------------------------------------------


class LossHistory:
    """Per-step scalar log in ``path`` (CSV with a ``step`` column first).

    Rows are appended and flushed at every :meth:`extend`, so a crash loses at most the rows not yet
    handed over. Columns are fixed by the first rows; a new key later rewrites the file with the
    extended header (rare: the model's outputs do not change during a run). Floats are written with
    ``repr`` so values read back are bit-identical to what was logged."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self._fields: list[str] | None = None
        if self.path.exists():
            with open(self.path, newline="") as f:
                header = next(csv.reader(f), None)
            self._fields = header or None

    @property
    def fields(self) -> list[str]:
        return list(self._fields or [])

    def read(self) -> list[dict[str, float]]:
        """All rows as ``{column: float}`` (``step`` as int; empty cells omitted)."""
        if not self.path.exists():
            return []
        rows = []
        with open(self.path, newline="") as f:
            for row in csv.DictReader(f):
                out: dict[str, float] = {}
                for k, v in row.items():
                    if v not in (None, ""):
                        out[k] = int(v) if k == "step" else float(v)
                rows.append(out)
        return rows

    def _write_all(self, fields: list[str], rows: list[Mapping[str, Any]]) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_name(self.path.name + ".tmp")
        with open(tmp, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(fields)
            for r in rows:
                w.writerow([_fmt(r.get(k)) for k in fields])
        os.replace(tmp, self.path)
        self._fields = fields

    def extend(self, rows: Iterable[Mapping[str, Any]]) -> None:
        rows = list(rows)
        if not rows:
            return
        keys = list(dict.fromkeys(k for r in rows for k in r if k != "step"))
        if self._fields is None:
            self._write_all(["step", *keys], [])
        elif any(k not in self._fields for k in keys):
            self._write_all(self.fields + [k for k in keys if k not in self._fields], self.read())
        assert self._fields is not None
        with open(self.path, "a", newline="") as f:
            w = csv.writer(f)
            for r in rows:
                w.writerow([_fmt(r.get(k)) for k in self._fields])
            f.flush()

    def append(self, step: int, values: Mapping[str, Any]) -> None:
        self.extend([{"step": int(step), **values}])

    def truncate(self, max_step: int) -> int:
        """Drop rows with ``step > max_step`` (rows a crashed run logged after its last
        checkpoint). Returns the number of rows kept."""
        if not self.path.exists():
            return 0
        rows = [r for r in self.read() if r["step"] <= max_step]
        self._write_all(self.fields or ["step"], rows)
        return len(rows)

    def reset(self) -> None:
        if self.path.exists():
            self.path.unlink()
        self._fields = None

    def plot(self, png_path: str | os.PathLike, smoothing: float = 0.9, title: str | None = None) -> Path | None:
        """One panel per column (raw values faint, exponential moving average solid); written with
        matplotlib's Agg canvas directly, so no GUI backend or global pyplot state is touched."""
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        rows = self.read()
        cols = [c for c in self.fields if c != "step"]
        if not rows or not cols:
            return None
        ncols = min(3, len(cols))
        nrows = math.ceil(len(cols) / ncols)
        # A fixed layout: constrained/tight layout costs several extra draws, i.e. seconds per plot
        # on a busy CPU, and the plot is redrawn at every checkpoint.
        fig = Figure(figsize=(4.5 * ncols, 3.0 * nrows))
        fig.subplots_adjust(left=0.08, right=0.98, bottom=0.25 / nrows, top=1 - 0.3 / nrows, wspace=0.3, hspace=0.55)
        FigureCanvasAgg(fig)
        for i, col in enumerate(cols):
            ax = fig.add_subplot(nrows, ncols, i + 1)
            pts = [(r["step"], r[col]) for r in rows if col in r and math.isfinite(r[col])]
            if not pts:
                ax.set_title(col)
                continue
            xs, ys = zip(*pts)
            ema, smooth = ys[0], []
            for y in ys:
                ema = smoothing * ema + (1 - smoothing) * y
                smooth.append(ema)
            ax.plot(xs, ys, lw=0.7, alpha=0.35, color="C0")
            ax.plot(xs, smooth, lw=1.5, color="C0")
            ax.set_title(col)
            ax.set_xlabel("step")
            ax.grid(alpha=0.3)
        if title:
            fig.suptitle(title)
        out = Path(png_path)
        tmp = out.with_name(out.name + ".tmp")
        fig.savefig(tmp, dpi=100, format="png")
        os.replace(tmp, out)
        return out


def _fmt(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return repr(v)
    return str(v)


# ----------------------------------------------------------------------------------------------
# Distributed
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class DistInfo:
    rank: int = 0
    local_rank: int = 0
    world_size: int = 1
    backend: str | None = None
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1


def init_distributed(
    backend: str | None = None, device: str | torch.device | None = "auto", timeout_s: float = 1800.0
) -> DistInfo:
    """Join the process group described by torchrun's env vars (``RANK``, ``WORLD_SIZE``,
    ``LOCAL_RANK``, ``MASTER_ADDR``, ``MASTER_PORT``). Without them (or ``WORLD_SIZE=1``) it is a
    no-op returning rank 0 of 1. Backend: nccl when the device is CUDA, else gloo. The CUDA
    device of the local rank is made current, which nccl collectives rely on."""
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    dev = resolve_device(device, local_rank)
    if dev.type == "cuda":
        torch.cuda.set_device(dev)
    if dist.is_available() and dist.is_initialized():
        return DistInfo(dist.get_rank(), local_rank, dist.get_world_size(), dist.get_backend(), dev)
    if world_size <= 1:
        return DistInfo(0, local_rank, 1, None, dev)
    backend = backend or ("nccl" if dev.type == "cuda" else "gloo")
    dist.init_process_group(
        backend=backend, init_method="env://", rank=rank, world_size=world_size, timeout=timedelta(seconds=timeout_s)
    )
    return DistInfo(rank, local_rank, world_size, backend, dev)


def cleanup_distributed() -> None:
    if is_distributed():
        dist.destroy_process_group()


def is_distributed() -> bool:
    return dist.is_available() and dist.is_initialized()


def get_rank() -> int:
    return dist.get_rank() if is_distributed() else 0


def get_world_size() -> int:
    return dist.get_world_size() if is_distributed() else 1


def is_main_process() -> bool:
    return get_rank() == 0


def barrier() -> None:
    if is_distributed():
        dist.barrier()


def _collective_device() -> torch.device:
    if is_distributed() and dist.get_backend() == "nccl":
        return torch.device("cuda", torch.cuda.current_device())
    return torch.device("cpu")


def all_reduce_mean(values: Mapping[str, float | torch.Tensor] | torch.Tensor) -> Any:
    """Mean over ranks of a tensor or of a dict of scalars (returned as floats). Identity when not
    distributed. One collective for the whole dict."""
    if isinstance(values, torch.Tensor):
        if not is_distributed():
            return values
        t = values.detach().to(_collective_device(), torch.float32).clone()
        dist.all_reduce(t)
        return (t / get_world_size()).to(values.device)
    keys = list(values)
    t = torch.tensor([float(values[k]) for k in keys], dtype=torch.float64)
    if is_distributed():
        t = t.to(_collective_device())
        dist.all_reduce(t)
        t = t / get_world_size()
    return dict(zip(keys, t.cpu().tolist()))


def all_gather_objects(obj: Any) -> list[Any]:
    """Every rank's ``obj`` (picklable), in rank order; ``[obj]`` when not distributed."""
    if not is_distributed():
        return [obj]
    out: list[Any] = [None] * get_world_size()
    dist.all_gather_object(out, obj)
    return out


def broadcast_object(obj: Any, src: int = 0) -> Any:
    """Rank ``src``'s ``obj`` on every rank (e.g. a run dir with a timestamp in its name)."""
    if not is_distributed():
        return obj
    box = [obj]
    dist.broadcast_object_list(box, src=src)
    return box[0]


# ----------------------------------------------------------------------------------------------
# Trainer
# ----------------------------------------------------------------------------------------------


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


Hook = Callable[["Trainer", int, Any, Any], None]


class _PlainOutput(nn.Module):
    """Returns the wrapped model's TensorDict output as a plain ``dict`` of its entries.

    DDP with ``find_unused_parameters=True`` walks the forward's output for tensors to trace the
    graph from (``torch.nn.parallel.distributed._find_tensors``: tensors, lists, tuples, dicts,
    dataclasses). A ``TensorDict`` is none of those, so DDP found no output tensor, marked every
    parameter unused (ready) before the backward, and the backward's gradient hooks then marked
    them ready a second time: "Expected to mark a variable ready only once" at step 1. Holding
    the model as a child keeps the parameter order, so DDP's buckets and broadcasts are unchanged."""

    def __init__(self, model: nn.Module):
        super().__init__()
        self.model = model

    def forward(self, *args: Any, **kwargs: Any) -> Any:
        out = self.model(*args, **kwargs)
        if isinstance(out, TensorDictBase):
            return dict(out.items())
        return out


class Trainer:
    """Step-based training loop over an indexable data set.

    Args:
        model: ``model(batch)`` -> TensorDict/dict with a scalar ``loss_key`` entry; every other
            0-dim floating entry is logged as well.
        optimizer, scheduler: the scheduler is stepped once per optimizer step.
        data: TensorDict (memory-mapped is fine), tensor, dict of tensors or map-style dataset;
            batches are ``fetch_batch(data, sampler.next_batch())``.
        run_dir: gets ``losses.csv``, ``loss_curves.png`` and ``checkpoints/``.
        total_steps: optimizer steps of the whole run (resumes count from the checkpoint's step).
        batch_size: per rank.
        stop_at_step: end this run after this step (checkpointed; ``resume`` continues it) while
            the learning-rate schedule still spans ``total_steps``: a fixed budget cut from a
            longer schedule, e.g. to match another run stopped there. ``None``: ``total_steps``.
        seed: sampler seed and (fresh runs) the global RNG seed of rank ``r`` is ``seed + r``.
        device: where the model and batches live (``"auto"``: cuda if available).
        bf16: autocast in bf16 (None: on for CUDA, off on CPU).
        compile: wrap the forward in ``torch.compile``.
        grad_clip: max global grad norm (None/0: no clipping, no ``grad_norm`` column).
        checkpoint_every: steps between checkpoints (0: only at the end / on a signal).
        keep_last, max_shard_bytes, checkpoint_exclude: passed to :func:`save_checkpoint`.
        log_every: steps between flushes of the buffered losses to the CSV and progress bar. In a
            multi-process run this is also where ranks agree on a pending stop signal, so it
            bounds how many steps a SIGTERM takes to be honoured.
        prepare_batch: ``batch -> batch`` on the device (default: :func:`to_device`).
        plot_at_checkpoints: redraw ``loss_curves.png`` at every checkpoint (always at the end).
        hooks: ``hook(trainer, step, batch, output)`` after every step, on rank 0 only.
        after_optimizer_step: called (no arguments) right after every ``optimizer.step()`` on every
            rank, e.g. ``CLARPretrainer.clamp_parameters_`` to keep the logit scale in range.
        dist_info: from :func:`init_distributed` (default: current process group, if any).
        find_unused_parameters: passed to DDP (needed when an ablation leaves modules unused).
        handle_signals: on SIGINT/SIGTERM, finish the step, checkpoint, return ``interrupted``.
        config: recorded in every checkpoint's manifest.
        manifest_extra: more top-level entries of every checkpoint's manifest (e.g. the encoder's
            own config, so an agent can rebuild it without the recipe's config).
    """

    def __init__(
        self,
        model: nn.Module,
        optimizer: torch.optim.Optimizer,
        scheduler: Any,
        data: Any,
        *,
        run_dir: str | os.PathLike,
        total_steps: int,
        batch_size: int,
        stop_at_step: int | None = None,
        seed: int = 0,
        device: str | torch.device | None = "auto",
        bf16: bool | None = None,
        compile: bool = False,  # noqa: A002 - mirrors the config field
        grad_clip: float | None = None,
        checkpoint_every: int = 1000,
        keep_last: int | None = 3,
        max_shard_bytes: int = 15_000_000,
        checkpoint_exclude: Sequence[str] = (),
        log_every: int = 10,
        progress: bool = True,
        plot_at_checkpoints: bool = True,
        prepare_batch: Callable[[Any], Any] | None = None,
        hooks: Sequence[Hook] = (),
        after_optimizer_step: Callable[[], Any] | None = None,
        dist_info: DistInfo | None = None,
        find_unused_parameters: bool = False,
        handle_signals: bool = True,
        config: Any = None,
        loss_key: str = "loss",
        stop_on_nonfinite: bool = True,
        sampler: ResumableSampler | None = None,
        manifest_extra: Mapping[str, Any] | None = None,
    ):
        if dist_info is None:
            dist_info = DistInfo(get_rank(), int(os.environ.get("LOCAL_RANK", "0")), get_world_size(),
                                 dist.get_backend() if is_distributed() else None, resolve_device(device))
        self.dist = dist_info
        self.device = resolve_device(device, dist_info.local_rank)
        self.model = unwrap_model(model).to(self.device)
        self.optimizer = optimizer
        self.scheduler = scheduler
        self.data = data
        self.run_dir = Path(run_dir)
        self.checkpoint_root = self.run_dir / CHECKPOINTS_SUBDIR
        self.total_steps = int(total_steps)
        if stop_at_step is not None and not 1 <= int(stop_at_step) <= self.total_steps:
            raise ValueError(f"stop_at_step must be in [1, total_steps={self.total_steps}], got {stop_at_step}")
        self.stop_at_step = self.total_steps if stop_at_step is None else int(stop_at_step)
        self.batch_size = int(batch_size)
        self.seed = int(seed)
        self.bf16 = bf16
        self.grad_clip = grad_clip or None
        self.checkpoint_every = int(checkpoint_every or 0)
        self.keep_last = keep_last
        self.max_shard_bytes = int(max_shard_bytes)
        self.checkpoint_exclude = tuple(checkpoint_exclude)
        self.log_every = max(1, int(log_every))
        self.progress = progress
        self.plot_at_checkpoints = plot_at_checkpoints
        self.prepare_batch = prepare_batch or (lambda b: to_device(b, self.device))
        self.hooks = list(hooks)
        self.after_optimizer_step = after_optimizer_step
        self.handle_signals = handle_signals
        self.config = config
        self.loss_key = loss_key
        self.stop_on_nonfinite = stop_on_nonfinite
        self.manifest_extra = dict(manifest_extra or {})
        self.sampler = sampler or ResumableSampler(
            _num_samples(data), self.batch_size, seed=self.seed, rank=dist_info.rank, world_size=dist_info.world_size
        )
        self.history = LossHistory(self.run_dir / "losses.csv")
        self.step = 0
        self._log_keys: list[str] | None = None
        self._pending: list[tuple[int, torch.Tensor, float]] = []
        self._last_row: dict[str, float] = {}
        self._stop_signal: int | None = None
        self._last_saved_step: int | None = None
        self._elapsed_before = 0.0

        module: nn.Module = self.model
        if dist_info.distributed:
            module = nn.parallel.DistributedDataParallel(
                _PlainOutput(module),
                device_ids=[self.device.index] if self.device.type == "cuda" else None,
                find_unused_parameters=find_unused_parameters,
            )
        self.ddp_model = module
        self.forward_model: Callable[[Any], Any] = torch.compile(module) if compile else module

    # -- checkpoints -------------------------------------------------------------------------

    def save(self) -> Path | None:
        """Checkpoint the current step (collective in a multi-process run: every rank's RNG state
        is gathered; rank 0 writes)."""
        self._flush()
        rng = {
            "per_rank": all_gather_objects(capture_rng_state()),
            "sampler": self.sampler.state_dict(),
            "world_size": self.dist.world_size,
        }
        path = None
        if self.dist.is_main:
            path = save_checkpoint(
                self.checkpoint_root,
                model=self.model,
                optimizer=self.optimizer,
                scheduler=self.scheduler,
                step=self.step,
                rng_state=rng,
                config=self.config,
                extra={"elapsed_s": self._elapsed(), "total_steps": self.total_steps},
                max_shard_bytes=self.max_shard_bytes,
                keep_last=self.keep_last,
                exclude_prefixes=self.checkpoint_exclude,
                seed=self.seed,
                manifest_extra=self.manifest_extra,
            )
            if self.plot_at_checkpoints:
                self.plot()
        self._last_saved_step = self.step
        return path

    def restore(self, path: str | os.PathLike | None = None) -> int:
        """Load ``path`` (default: the latest checkpoint of the run dir) into model, optimizer,
        scheduler, sampler and this rank's RNG; truncate the loss CSV to the restored step."""
        target = path or latest_checkpoint(self.run_dir)
        if target is None:
            raise FileNotFoundError(f"no checkpoint in {self.run_dir}")
        info = load_checkpoint(
            target,
            self.model,
            self.optimizer,
            self.scheduler,
            map_location="cpu",
            sampler=self.sampler,
            restore_rng=True,
            rank=self.dist.rank,
        )
        self.step = info.step
        self._last_saved_step = info.step
        if isinstance(info.extra, Mapping):
            self._elapsed_before = float(info.extra.get("elapsed_s", 0.0))
        if self.dist.is_main:
            self.history.truncate(self.step)
        return self.step

    # -- logging -----------------------------------------------------------------------------

    def _scalars(self, out: Any) -> tuple[torch.Tensor, list[str]]:
        if self._log_keys is None:
            # Every 0-dim entry is logged, counters included (CLAR reports e.g. local_num_valid).
            keys = [k for k, v in out.items() if isinstance(k, str) and isinstance(v, torch.Tensor) and v.numel() == 1]
            if self.loss_key not in keys:
                raise KeyError(f"model output has no scalar {self.loss_key!r} (got {list(out.keys())})")
            self._log_keys = [self.loss_key] + sorted(k for k in keys if k != self.loss_key)
        # .to(device): a model may return some scalars on the CPU (counters, constants).
        vals = [out[k].detach().reshape(()).to(self.device, torch.float32, non_blocking=True) for k in self._log_keys]
        return torch.stack(vals), self._log_keys

    def _flush(self) -> None:
        """Hand the buffered per-step scalars to the CSV (rank 0), averaged over ranks with a
        single collective. Buffering keeps ``.item()`` syncs off the hot path on GPU."""
        if not self._pending or self._log_keys is None:
            return
        steps = [s for s, _, _ in self._pending]
        lrs = [lr for _, _, lr in self._pending]
        vals = torch.stack([v for _, v, _ in self._pending])
        self._pending = []
        vals = all_reduce_mean(vals)
        cols = list(self._log_keys) + (["grad_norm"] if self.grad_clip else [])
        rows = [{"step": s, **dict(zip(cols, r)), "lr": lr} for s, r, lr in zip(steps, vals.cpu().tolist(), lrs)]
        if self.dist.is_main:
            self.history.extend(rows)
            self._log_progress(rows[-1])
        self._last_row = rows[-1]
        if self.stop_on_nonfinite:
            bad = [r["step"] for r in rows if not math.isfinite(r[self.loss_key])]
            if bad:
                raise FloatingPointError(f"non-finite {self.loss_key} at step(s) {bad[:5]}; last good checkpoint is kept")

    def _log_progress(self, row: Mapping[str, Any]) -> None:
        """One line per flush (every ``log_every`` steps) to the ``clar_rl.train`` logger: the
        recipe's Hydra job logging puts it on the console and into ``<run_dir>/pretrain.log``."""
        step = int(row["step"])
        done = step - getattr(self, "_start_step", 0)
        spent = time.monotonic() - self._t0 if hasattr(self, "_t0") else 0.0
        per_step = spent / done if done > 0 else float("nan")
        eta = per_step * (self.total_steps - step)
        eta_s = time.strftime("%H:%M:%S", time.gmtime(eta)) if math.isfinite(eta) and eta < 86400 * 30 else "?"
        others = "  ".join(f"{k} {row[k]:.4g}" for k in (self._log_keys or [])[1:] if k.startswith("loss_") and k in row)
        log.info("step %d/%d  %s %.4g  %s  lr %.3g  %.3g s/step  ETA %s",
                 step, self.total_steps, self.loss_key, row[self.loss_key], others, row["lr"], per_step, eta_s)

    def plot(self) -> Path | None:
        if not self.dist.is_main:
            return None
        return self.history.plot(self.run_dir / "loss_curves.png", title=str(self.run_dir.name))

    def _elapsed(self) -> float:
        return self._elapsed_before + (time.monotonic() - self._t0 if hasattr(self, "_t0") else 0.0)

    # -- signals -----------------------------------------------------------------------------

    def _install_signals(self) -> dict[int, Any]:
        if not self.handle_signals or threading.current_thread() is not threading.main_thread():
            return {}

        def handler(signum, frame):  # noqa: ARG001
            if self._stop_signal is not None:  # second signal: stop now, without a checkpoint
                raise KeyboardInterrupt
            self._stop_signal = signum

        old = {}
        for sig in (signal.SIGINT, signal.SIGTERM):
            old[sig] = signal.signal(sig, handler)
        return old

    def _stop_agreed(self) -> bool:
        if not self.dist.distributed:
            return self._stop_signal is not None
        flag = torch.tensor([1.0 if self._stop_signal is not None else 0.0], device=_collective_device())
        dist.all_reduce(flag, op=dist.ReduceOp.MAX)
        return bool(flag.item() > 0)

    # -- loop --------------------------------------------------------------------------------

    def train_step(self, batch: Any) -> Any:
        """One optimizer step; returns the model output. Split out so subclasses can change it
        (gradient accumulation, extra losses) without rewriting the loop."""
        with autocast_context(self.device, self.bf16):
            out = self.forward_model(batch)
        loss = out[self.loss_key]
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = None
        if self.grad_clip:
            grad_norm = torch.nn.utils.clip_grad_norm_(
                [p for g in self.optimizer.param_groups for p in g["params"]], self.grad_clip
            )
        lr = float(self.optimizer.param_groups[0]["lr"])
        self.optimizer.step()
        if self.after_optimizer_step is not None:
            self.after_optimizer_step()
        if self.scheduler is not None:
            self.scheduler.step()
        self.step += 1
        vals, _ = self._scalars(out)
        if grad_norm is not None:
            vals = torch.cat([vals, grad_norm.detach().float().reshape(1).to(vals.device)])
        self._pending.append((self.step, vals, lr))
        return out

    def fit(self, resume: bool = False) -> TrainResult:
        """Train until ``stop_at_step`` (default ``total_steps``) or a signal. ``resume``: continue from the latest
        checkpoint of the run dir (a fresh start if there is none). Without ``resume`` a run dir
        that already holds checkpoints is refused rather than silently overwritten."""
        self._t0 = time.monotonic()
        resumed_from = None
        existing = latest_checkpoint(self.run_dir)
        if resume and existing is not None:
            resumed_from = self.restore(existing)
        elif existing is not None:
            raise FileExistsError(f"{self.run_dir} already holds checkpoints ({existing.name}); resume or use another run_dir")
        else:
            if self.dist.is_main:
                self.run_dir.mkdir(parents=True, exist_ok=True)
                self.history.reset()
            seed_everything(self.seed + self.dist.rank)
        barrier()

        from tqdm.auto import tqdm

        self._start_step = self.step
        if self.dist.is_main:
            if resumed_from is not None:
                log.info("resumed %s at step %d of %d", self.run_dir, self.step, self.total_steps)
            else:
                log.info("training %s: %d steps, batch %d per rank x %d rank(s), device %s",
                         self.run_dir, self.total_steps, self.batch_size, self.dist.world_size, self.device)
        pbar = tqdm(total=self.total_steps, initial=self.step, disable=not (self.progress and self.dist.is_main),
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
                    for hook in self.hooks:
                        hook(self, step, batch, out)
                boundary = step % self.log_every == 0 or step in (self.total_steps, self.stop_at_step)
                ckpt_due = self.checkpoint_every > 0 and step % self.checkpoint_every == 0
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
            if not self.plot_at_checkpoints:  # otherwise the final checkpoint drew it
                self.plot()
            barrier()
        finally:
            pbar.close()
            for sig, h in old_handlers.items():
                signal.signal(sig, h)
        ckpt = latest_checkpoint(self.run_dir) if self.dist.is_main else None
        return TrainResult(
            step=self.step,
            total_steps=self.total_steps,
            interrupted=interrupted,
            signal=self._stop_signal if interrupted else None,
            last=dict(self._last_row),
            checkpoint=ckpt,
            run_dir=self.run_dir,
            wall_time_s=self._elapsed(),
            resumed_from=resumed_from,
        )


# ----------------------------------------------------------------------------------------------
# Resume: the run's config against the checkpoint's
# ----------------------------------------------------------------------------------------------


class ConfigMismatchError(ArtifactMismatch):
    """A resumed run's config differs from the config its checkpoint was trained with."""


def config_differences(saved: Mapping[str, Any], current: Mapping[str, Any], *, ignore: Iterable[str] = ()) -> list[tuple[str, Any, Any]]:
    """``[(dotted field, saved value, current value)]`` for every leaf that differs (a field only
    one side has shows ``"<absent>"`` on the other), skipping fields equal to or under ``ignore``
    (:func:`clar_rl.store.differences`)."""
    return [(d.field, d.stored, d.requested) for d in differences(saved, current, ignore=ignore)]


def check_resume_config(
    saved: Mapping[str, Any] | None,
    current: Mapping[str, Any],
    *,
    allow: Iterable[str] = (),
    ignore: Iterable[str] = (),
    never_allow: Iterable[str] = (),
    checkpoint: str | os.PathLike | None = None,
    allow_option: str = "resume_allow_changes",
) -> list[tuple[str, Any, Any]]:
    """Refuse to resume when ``current`` differs from ``saved`` (the checkpoint's config).

    Raises :class:`ConfigMismatchError` naming every differing field with both values, unless the
    field is equal to or under an entry of ``allow`` (an explicit, recorded choice: e.g. a longer
    ``optim.total_steps``). Fields under ``never_allow`` (e.g. ``model``: the weights would not
    fit) are refused even when allowed. Returns the allowed differences. The one identity check:
    :func:`clar_rl.store.check_identity`."""
    where = f" {checkpoint}" if checkpoint else ""
    if saved is None:
        raise ConfigMismatchError(f"cannot resume from checkpoint{where}: it records no run config to compare with")
    preset = [d for d in differences(saved, current, ignore=ignore) if d.field == "model.preset"]
    hints = [f"The checkpoint was trained with model preset {preset[0].stored!r}: resume with model={preset[0].stored}."] if preset else []
    accepted = check_identity(
        saved, current, ignore=ignore, allow=allow, never=never_allow, hints=hints, error=ConfigMismatchError,
        what=f"cannot resume from checkpoint{where}: this run's config differs from the one it was trained with",
        line="  {field}: checkpoint has {stored!r}, this run has {requested!r}", head=":\n", join="\n", tail="\n",
        fix="Resume with the checkpoint's values (the same overrides as the first run), use a new run_dir, or "
            f"accept the change on purpose with {allow_option}=[{{fields}}].",
        never_fix="Fields under {never} cannot be changed on resume (the checkpoint's weights would not fit).",
    )
    return [(d.field, d.stored, d.requested) for d in accepted]


def write_summary(run_dir: str | os.PathLike, result: TrainResult, *, tail: int = 50, extra: Mapping[str, Any] | None = None) -> Path:
    """``summary.json``: final logged values, their mean over the last ``tail`` logged steps (less
    noisy for comparing ablations), step counts, interruption, checkpoint and wall time.
    Non-finite values (e.g. ``local_valid_fraction`` with L_local off) are written as null, so the
    file stays strict JSON."""
    run_dir = Path(run_dir)
    rows = LossHistory(run_dir / "losses.csv").read()
    last_rows = rows[-tail:]
    final = dict(result.last) or (dict(rows[-1]) if rows else {})
    keys = [k for k in (rows[-1] if rows else {}) if k != "step"]
    tail_mean = {k: float(np.mean([r[k] for r in last_rows if k in r])) for k in keys}
    summary = {
        "final": final,
        "tail_mean": tail_mean,
        "tail_steps": len(last_rows),
        "step": result.step,
        "total_steps": result.total_steps,
        "completed": result.step >= result.total_steps,
        "interrupted": result.interrupted,
        "signal": result.signal,
        "resumed_from": result.resumed_from,
        "checkpoint": str(result.checkpoint) if result.checkpoint else None,
        "wall_time_s": result.wall_time_s,
        **(dict(extra) if extra else {}),
    }
    path = run_dir / "summary.json"
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(_finite_or_none(summary), indent=2, default=str, allow_nan=False))
    os.replace(tmp, path)
    return path


def _finite_or_none(obj: Any) -> Any:
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, Mapping):
        return {k: _finite_or_none(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite_or_none(v) for v in obj]
    return obj
