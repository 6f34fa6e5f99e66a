"""The behaviour-cloning head (Lift3D's: BatchNorm1d on [visual feature, robot state], MLP
256-256-256 ReLU, last layer scaled by 0.01), as T independent heads in stacked tensors that train
in one batched matmul per layer."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn


class StackedHead(nn.Module):
    """T heads ``x (T, B, in_dim) -> (T, B, out_dim)``: BatchNorm1d, Linear+ReLU x len(hidden), Linear;
    per head exactly ``nn.BatchNorm1d`` and ``nn.Linear`` (their init, statistics per head), the last
    layer's initial weights scaled by ``last_scale`` (near-zero initial actions)."""

    bn_momentum, bn_eps, last_scale = 0.1, 1e-5, 0.01  # nn.BatchNorm1d's; Lift3D's last-layer scale

    def __init__(self, num_heads: int, in_dim: int, hidden: Sequence[int] = (256, 256, 256), out_dim: int = 4) -> None:
        super().__init__()
        if num_heads < 1 or in_dim < 1:
            raise ValueError(f"num_heads and in_dim must be >= 1, got {num_heads}, {in_dim}")
        T = int(num_heads)
        self.num_heads, self.in_dim, self.out_dim = T, int(in_dim), int(out_dim)
        self.hidden = tuple(int(h) for h in hidden)
        self.bn_weight = nn.Parameter(torch.ones(T, in_dim))
        self.bn_bias = nn.Parameter(torch.zeros(T, in_dim))
        self.register_buffer("running_mean", torch.zeros(T, in_dim))
        self.register_buffer("running_var", torch.ones(T, in_dim))
        self.register_buffer("num_batches_tracked", torch.zeros((), dtype=torch.long))
        dims = [in_dim, *self.hidden, out_dim]
        self.weights, self.biases = nn.ParameterList(), nn.ParameterList()
        for i, (a, b) in enumerate(zip(dims[:-1], dims[1:])):
            bound = 1.0 / math.sqrt(a)  # nn.Linear's default init (kaiming_uniform a=sqrt(5))
            w = torch.empty(T, a, b).uniform_(-bound, bound)
            bias = torch.empty(T, 1, b).uniform_(-bound, bound)
            if i == len(dims) - 2:
                w.mul_(self.last_scale)
                bias.mul_(self.last_scale)
            self.weights.append(nn.Parameter(w))
            self.biases.append(nn.Parameter(bias))

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        """BatchNorm1d per head on ``x`` (T, B, in_dim)."""
        if self.training:
            mean = x.mean(1)
            var = x.var(1, unbiased=False)
            with torch.no_grad():
                n, m = x.shape[1], self.bn_momentum
                self.running_mean.mul_(1 - m).add_(mean.detach(), alpha=m)
                self.running_var.mul_(1 - m).add_(var.detach() * (n / max(n - 1, 1)), alpha=m)
                self.num_batches_tracked += 1
        else:
            mean, var = self.running_mean, self.running_var
        x = (x - mean.unsqueeze(1)) * torch.rsqrt(var.unsqueeze(1) + self.bn_eps)
        return x * self.bn_weight.unsqueeze(1) + self.bn_bias.unsqueeze(1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.ndim != 3 or x.shape[0] != self.num_heads or x.shape[2] != self.in_dim:
            raise ValueError(f"expected (T={self.num_heads}, B, {self.in_dim}), got {tuple(x.shape)}")
        if self.training and x.shape[1] < 2:
            raise ValueError("BatchNorm in training mode needs a batch of at least 2 per head")
        h = self.normalize(x)
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            h = torch.baddbmm(b, h, w)
            if i < last:
                h = torch.relu(h)
        return h

    def extra_repr(self) -> str:
        return f"num_heads={self.num_heads}, in_dim={self.in_dim}, hidden={self.hidden}, out_dim={self.out_dim}"
