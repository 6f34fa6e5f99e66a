"""``BCPolicy``: point cloud (+ robot state, + language) -> action, as a tensordict module::

    policy = BCPolicy(encoder, StackedHead(1, encoder.out_dim + 4))
    td = env.rollout(200, policy)          # env yields point_cloud + robot_state

Reads the encoder's input (``point_cloud (*B, N, 3|6)``, ``state (*B, 39)``, or with
``encoder=None`` a ``feature (*B, D)``), ``robot_state (*B, 4)``, with several heads ``task_id
(*B,)`` (the row's head and encoder) and, with ``lang_dim``, ``text_feature (*B, L)``; writes
``action (*B, 4)``.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from clar_rl.core import keys
from clar_rl.policies._heads import StackedHead
from clar_rl.policies._stacked import StackedEncoder

ROBOT_STATE_DIM = 4


class BCPolicy(TensorDictModuleBase):
    """Encoder + T stacked heads (+ a language projection).

    Args:
        encoder: ``(B, N, 3) -> (B, D)`` module with ``out_dim`` (and ``in_key``), a
            :class:`StackedEncoder` of one encoder per head, or ``None`` to read ``feature``.
        head: :class:`StackedHead` with ``in_dim = D + 4 (+ D with language)``.
        feature_dim: D when ``encoder`` is None.
        lang_dim: width of the text feature, projected to D by a Linear.
        frozen_encoder: run the encoder without gradients in eval mode.
    """

    def __init__(self, encoder: nn.Module | None, head: StackedHead, *, feature_dim: int | None = None,
                 lang_dim: int | None = None, frozen_encoder: bool = True) -> None:
        super().__init__()
        self.encoder = encoder
        self.feature_dim = int(encoder.out_dim if encoder is not None else feature_dim)
        self.lang_dim = lang_dim
        self.lang_proj = nn.Linear(lang_dim, self.feature_dim) if lang_dim else None
        self.head = head
        self.frozen_encoder = frozen_encoder
        expect = self.feature_dim * (2 if lang_dim else 1) + ROBOT_STATE_DIM
        if head.in_dim != expect:
            raise ValueError(f"head.in_dim must be {expect} (feature {self.feature_dim} + robot state 4"
                             f"{' + language ' + str(self.feature_dim) if lang_dim else ''}), got {head.in_dim}")
        if self.stacked and encoder.num_tasks != head.num_heads:
            raise ValueError(f"a StackedEncoder of {encoder.num_tasks} encoders needs as many heads, got {head.num_heads}")
        if frozen_encoder and encoder is not None:
            encoder.requires_grad_(False)
        self.encoder_key = getattr(encoder, "in_key", keys.POINT_CLOUD) if encoder is not None else keys.FEATURE
        self.in_keys = [self.encoder_key, keys.ROBOT_STATE, *[keys.TASK_ID] * (head.num_heads > 1),
                        *[keys.TEXT_FEATURE] * bool(lang_dim)]
        self.out_keys = ["action"]

    def train(self, mode: bool = True) -> "BCPolicy":
        super().train(mode)
        if self.frozen_encoder and self.encoder is not None:
            self.encoder.eval()
        return self

    @property
    def stacked(self) -> bool:
        """One encoder per head (:class:`StackedEncoder`)."""
        return isinstance(self.encoder, StackedEncoder)

    def encode(self, x: torch.Tensor, task_id: torch.Tensor | None = None,
               index: dict[str, torch.Tensor] | None = None) -> torch.Tensor:
        """Encoder input ``(B, ...)`` -> (B, D); a stacked encoder encodes row i with encoder
        ``task_id[i]`` (eval mode). ``index``: the clouds' cached grouping indices."""
        with torch.set_grad_enabled(torch.is_grad_enabled() and not self.frozen_encoder):
            if self.stacked:
                if task_id is None:
                    raise KeyError(f"a policy with one encoder per task needs {keys.TASK_ID!r} to encode")
                return self.encoder.forward_rows(x, task_id, index)
            if index is not None and hasattr(self.encoder, "prepare"):
                return self.encoder.forward_prepared(*self.encoder.prepare(x, index))
            return self.encoder(x)

    def encode_tasks(self, batch: TensorDictBase) -> torch.Tensor:
        """Training rows of T tasks ``batch (T, B)`` -> ``(T, B, D)`` (the cached ``feature`` if present)."""
        if keys.FEATURE in batch.keys():
            return batch.get(keys.FEATURE)
        T, B = batch.batch_size[:2]
        x = batch.get(self.encoder_key)
        index = {k: batch.get(k) for k in (keys.PATCH_CENTER_INDEX, keys.PATCH_INDEX) if k in batch.keys()} or None
        with torch.set_grad_enabled(torch.is_grad_enabled() and not self.frozen_encoder):
            if self.stacked:
                return self.encoder(*self.encoder.prepare(x, index))
            flat = None if index is None else {k: v.reshape(T * B, *v.shape[2:]) for k, v in index.items()}
            return self.encode(x.reshape(T * B, *x.shape[2:]), index=flat).reshape(T, B, -1)

    def head_inputs(self, batch: TensorDictBase) -> torch.Tensor:
        """Training rows of T tasks ``batch (T, B)`` -> the heads' input ``(T, B, in_dim)``."""
        return self.head_input(self.encode_tasks(batch), batch.get(keys.ROBOT_STATE), batch.get(keys.TEXT_FEATURE, None))

    def head_input(self, feature: torch.Tensor, robot_state: torch.Tensor, text: torch.Tensor | None = None) -> torch.Tensor:
        """[feature, robot_state(, lang_proj(text))] along the last dim."""
        parts = [feature, robot_state]
        if self.lang_proj is not None:
            if text is None:
                raise KeyError(f"this policy needs {keys.TEXT_FEATURE!r} (a language feature)")
            parts.append(self.lang_proj(text))
        return torch.cat(parts, -1)

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        dev = self.head.bn_weight.device  # inputs follow the policy (the env may render elsewhere)
        rs = td.get(keys.ROBOT_STATE)
        batch, T = rs.shape[:-1], self.head.num_heads
        if T > 1 and self.head.training:
            raise RuntimeError("a multi-head policy acts in eval mode (per-head BatchNorm statistics); call .eval()")
        tid = td.get(keys.TASK_ID).reshape(-1).to(dev).long() if T > 1 or self.stacked else None
        if self.encoder is not None:
            x = td.get(self.encoder_key)
            feature = self.encode(x.reshape(-1, *x.shape[len(batch):]).to(dev, torch.float32), tid)
        else:
            feature = td.get(keys.FEATURE).reshape(-1, self.feature_dim).to(dev, torch.float32)
        text = td.get(keys.TEXT_FEATURE, None)
        text = None if text is None else text.reshape(-1, text.shape[-1]).to(dev, torch.float32)
        x = self.head_input(feature, rs.reshape(-1, rs.shape[-1]).to(dev, torch.float32), text)
        # every head on every row, then each row's own head: exact in eval mode (row-wise ops)
        out = self.head(x.unsqueeze(0).expand(T, -1, -1))
        action = out[0] if T == 1 else out[tid, torch.arange(x.shape[0], device=dev)]
        td.set("action", action.reshape(*batch, -1).to(rs.device))
        return td
