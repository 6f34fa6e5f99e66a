"""T trained encoders of one architecture in one module: every task's encoder steps at once.

``StackedEncoder`` holds T encoders' parameters and buffers as ``(T, ...)`` tensors and runs them
with ``vmap`` over ``functional_call``: slice t is encoder t on task t's rows only, so it gets
exactly the gradient (and BatchNorm statistics) it would get alone; Adam steps each as alone.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence

import torch
from torch import nn
from torch.func import functional_call, vmap

from clar_rl.models import Attention


def _replace(module: nn.Module, name: str, value: torch.Tensor) -> None:
    """Swap the parameter or buffer ``name`` (dotted) of ``module`` for ``value``."""
    owner, _, leaf = name.rpartition(".")
    m = module.get_submodule(owner) if owner else module
    (m._parameters if leaf in m._parameters else m._buffers)[leaf] = value


class _Prepared(nn.Module):
    """``forward`` = the wrapped encoder's ``forward_prepared`` (what ``functional_call`` calls)."""

    def __init__(self, m: nn.Module) -> None:
        super().__init__()
        self.m = m

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        return self.m.forward_prepared(*inputs)


class StackedEncoder(nn.Module):
    """T encoders of one architecture, ``encoders`` (``[enc] * T``: T copies of one init):
    ``forward(*prepared (T, B, ...)) -> (T, B, D)``, with independent drop-path per task."""

    def __init__(self, encoders: Sequence[nn.Module]) -> None:
        super().__init__()
        encoders = list(encoders)
        if not encoders:
            raise ValueError("StackedEncoder needs at least one encoder")
        first = encoders[0]
        if not hasattr(first, "forward_prepared"):
            raise TypeError(f"StackedEncoder stacks PointEncoders (prepare + forward_prepared), got {type(first).__name__}")
        names = [n for n, _ in first.named_parameters()], [n for n, _ in first.named_buffers()]
        for e in encoders[1:]:
            if type(e) is not type(first) or ([n for n, _ in e.named_parameters()], [n for n, _ in e.named_buffers()]) != names:
                raise ValueError("StackedEncoder needs encoders of one architecture (same class, parameters and buffers)")
        self.num_tasks = len(encoders)
        self.out_dim = int(first.out_dim)
        self.in_key = first.in_key
        net = copy.deepcopy(first)
        for m in net.modules():
            if isinstance(m, Attention):
                m.fused = False  # plain matmuls: vmap batches them on every device
        for name, p in first.named_parameters():
            stacked = torch.stack([dict(e.named_parameters())[name].detach() for e in encoders]).clone()
            _replace(net, name, nn.Parameter(stacked, requires_grad=p.requires_grad))
        for name, _ in first.named_buffers():
            _replace(net, name, torch.stack([dict(e.named_buffers())[name] for e in encoders]).clone())
        self.net = _Prepared(net)
        # the weight-free steps (prepare, group_index) run on a copy with meta parameters
        template = copy.deepcopy(first)
        for name, p in first.named_parameters():
            _replace(template, name, nn.Parameter(torch.empty(p.shape, device="meta"), requires_grad=False))
        object.__setattr__(self, "_template", template)  # not a submodule: no state, never trained
        self._compiled_run = None  # compile_forward's; a function of (self, inputs): a deep copy runs its own weights

    def compile_forward(self, **compile_kwargs) -> StackedEncoder:
        """``torch.compile`` the training call (:meth:`forward`, all T tasks at once); the evaluation's
        :meth:`forward_rows`, whose row count changes every step, stays eager."""
        self._compiled_run = torch.compile(StackedEncoder._run, **compile_kwargs)
        return self

    def grouping_key(self):
        return self._template.grouping_key()

    def group_index(self, points: torch.Tensor):
        return self._template.group_index(points)

    def prepare(self, points: torch.Tensor, index: dict[str, torch.Tensor] | None = None) -> tuple[torch.Tensor, ...]:
        """``points (*L, N, 3)`` (e.g. (T, B)) -> the prepared inputs with the same leading dims."""
        lead = points.shape[:-2]
        flat_index = None if index is None else {k: v.reshape(-1, *v.shape[len(lead):]) for k, v in index.items()}
        out = self._template.prepare(points.reshape(-1, *points.shape[-2:]), flat_index)
        return tuple(x.reshape(*lead, *x.shape[1:]) for x in out)

    def _run(self, inputs: Sequence[torch.Tensor], tasks: torch.Tensor | None = None) -> torch.Tensor:
        params = dict(self.net.named_parameters())
        buffers = dict(self.net.named_buffers())
        if tasks is not None:  # a subset of the encoders (eval mode: copies, no buffer is written)
            params = {k: v[tasks] for k, v in params.items()}
            buffers = {k: v[tasks] for k, v in buffers.items()}

        def one(p, b, *x):
            return functional_call(self.net, (p, b), x)

        return vmap(one, randomness="different")(params, buffers, *inputs)

    def forward(self, *prepared: torch.Tensor) -> torch.Tensor:
        """Prepared inputs ``(T, B, ...)`` (slice t = task t's rows) -> ``(T, B, D)``."""
        for x in prepared:
            if x.shape[0] != self.num_tasks:
                raise ValueError(f"expected inputs of shape (T={self.num_tasks}, B, ...), got {tuple(x.shape)}")
        return (self._compiled_run or StackedEncoder._run)(self, prepared)

    def forward_rows(self, points: torch.Tensor, task_id: torch.Tensor,
                     index: dict[str, torch.Tensor] | None = None) -> torch.Tensor:
        """Rows of mixed tasks: ``points (E, N, 3)``, ``task_id (E,)`` in [0, T) -> ``(E, D)``, row i
        encoded by encoder ``task_id[i]`` (rows grouped by task and padded: eval mode only)."""
        if self.training:
            raise RuntimeError("StackedEncoder.forward_rows runs in eval mode (rows grouped and padded per task); "
                               "train with forward((T, B, ...) inputs)")
        prepared = self.prepare(points, index)
        E = points.shape[0]
        tid = task_id.reshape(-1).to(points.device).long()
        if tid.shape[0] != E:
            raise ValueError(f"need one task_id per row: {E} rows, {tid.shape[0]} task ids")
        if E and (int(tid.min()) < 0 or int(tid.max()) >= self.num_tasks):
            raise ValueError(f"task_id must lie in [0, {self.num_tasks}), got values in [{int(tid.min())}, {int(tid.max())}]")
        T = self.num_tasks
        counts = torch.bincount(tid, minlength=T)
        present = (counts > 0).nonzero().flatten()
        M = int(counts.max()) if E else 0
        order = torch.argsort(tid, stable=True)
        tid_sorted = tid[order]
        starts = torch.cumsum(counts, 0) - counts
        rank = torch.arange(E, device=tid.device) - starts[tid_sorted]
        # (T, M) row table; each task's padding repeats its first row
        table = order[starts.clamp(max=max(E - 1, 0))].unsqueeze(1).expand(T, M).clone()
        table[tid_sorted, rank] = order
        out = self._run([x[table[present]] for x in prepared], None if present.numel() == T else present)  # (P, M, D)
        slot = (counts > 0).cumsum(0) - 1  # each present task's row of out
        feature = out.new_empty(E, out.shape[-1])
        feature[order] = out[slot[tid_sorted], rank]
        return feature

    def extra_repr(self) -> str:
        return f"num_tasks={self.num_tasks}, out_dim={self.out_dim}"
