"""The weight-free per-frame work of a trained encoder (CLAR's FPS + KNN patch grouping, which
depends on the cloud only, never on the weights), computed once per demo frame and cached beside
the demos."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict
from torch import nn
from tqdm import tqdm

from clar_rl.storage.store import FeatureCache

#: the manifest kind of a grouping cache entry (beside a demo set: ``<demos>/<task>/patches/``)
GROUPING_CACHE_KIND = "clar_rl.bc.grouping"


def cached_group_index(encoder: nn.Module, points: torch.Tensor, cache_dir: Path, key_extra: dict[str, Any],
                       device: torch.device, batch: int = 1024, progress: bool = False) -> dict[str, torch.Tensor] | None:
    """``encoder.group_index`` of ``points (M, N, 3|6)`` (``None``: the encoder has nothing to cache),
    ``batch`` clouds per call, kept on the CPU in the smallest integer dtype that holds N, cached under
    ``cache_dir`` by (grouping settings, ``key_extra``) in a checksummed ``FeatureCache``."""
    spec = encoder.grouping_key()
    if spec is None:
        return None
    rows = points.shape[0]

    def check(td) -> None:
        if td.batch_size != torch.Size([rows]) or not list(td.keys()):
            raise ValueError(f"holds {tuple(td.batch_size)} rows, ({rows},) expected")

    @torch.no_grad()
    def compute(folder: Path) -> dict[str, int]:
        dtype = torch.int16 if points.shape[-2] <= torch.iinfo(torch.int16).max else torch.int32
        parts: dict[str, list[torch.Tensor]] = {}
        for i in tqdm(range(0, rows, batch), desc=f"grouping {Path(cache_dir).parent.name}", unit="batch",
                      disable=not progress, leave=False):
            for k, v in encoder.group_index(points[i:i + batch, :, :3].to(device).float()).items():
                parts.setdefault(k, []).append(v.to("cpu", dtype))
        TensorDict({k: torch.cat(v) for k, v in parts.items()}, batch_size=[rows]).memmap_(folder)
        return {"rows": rows}

    cache = FeatureCache(cache_dir, kind=GROUPING_CACHE_KIND)
    td = cache.get({"grouping": spec, **key_extra}, compute, check=check)
    return {k: td.get(k) for k in td.keys()}
