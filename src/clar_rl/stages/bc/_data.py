"""The training rows of a behaviour-cloning run: demos -> per-task train / val rows.

A frozen encoder's features are cached beside the demos, checksummed (``<demos>/<task>/features/``,
a :class:`clar_rl.storage.store.FeatureCache`); a trained CLAR encoder's FPS + KNN grouping too
(``<demos>/<task>/patches/``, :func:`clar_rl.policies.cached_group_index`); multitask runs add each
episode's instruction feature. With ``augment`` on, neither cache is used: every batch is
augmented, grouped and encoded on the fly.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict

from clar_rl.core import keys
from clar_rl.data.demos import FEATURE_CACHE_KIND, DemoSetMismatch, load_demo_task
from clar_rl.envs import task_instructions
from clar_rl.policies import cached_group_index
from clar_rl.stages.bc._config import BCConfig
from clar_rl.stages.bc._run import find_recorded_path
from clar_rl.storage.store import CorruptArtifact, FeatureCache


def load_text_features(path: str | Path) -> dict[str, torch.Tensor]:
    """text -> (L,) feature from a precomputed text-teacher file (``{"texts", "features"}``)."""
    path = Path(find_recorded_path(str(path), "text_features"))
    if not path.exists():
        raise FileNotFoundError(f"no text features at {path} (the precomputed text teacher file)")
    d = torch.load(path, map_location="cpu", weights_only=True)
    return {t: f.float() for t, f in zip(d["texts"], d["features"])}


def instruction_features(task: str, n: int, table: dict[str, torch.Tensor]) -> torch.Tensor:
    """(n, L): episode i gets instruction ``i % k`` of the task's k instructions
    (:func:`clar_rl.envs.task_instructions`)."""
    texts = task_instructions(task)
    missing = [t for t in texts if t not in table]
    if missing:
        raise KeyError(f"text features lack {missing[:2]} (task {task!r}); re-export the text teacher file")
    feats = torch.stack([table[t] for t in texts])
    return feats[torch.arange(n) % len(texts)]


def encoder_digest(encoder: torch.nn.Module) -> str:
    """sha256 of an encoder's state dict (names, values): what its features depend on."""
    h = hashlib.sha256()
    for name, t in sorted(encoder.state_dict().items()):
        h.update(name.encode())
        h.update(t.detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


@torch.no_grad()
def compute_features(encoder: torch.nn.Module, points: torch.Tensor, device: torch.device, batch: int = 256,
                     progress: bool = False, desc: str = "features") -> torch.Tensor:
    """(M, N, 3|6) clouds -> (M, D) features on the CPU, ``batch`` clouds per encoder call."""
    from tqdm import tqdm

    encoder.eval()
    return torch.cat([encoder(points[i:i + batch, :, :3].to(device).float()).float().cpu()
                      for i in tqdm(range(0, points.shape[0], batch), desc=desc, unit="batch", disable=not progress,
                                    leave=False)])


def cached_features(encoder: torch.nn.Module, points: torch.Tensor, cache_dir: Path, key_extra: dict[str, Any],
                    device: torch.device, batch: int = 256, progress: bool = False) -> torch.Tensor:
    """``(M, D)`` features of a frozen encoder for ``points (M, N, 3|6)``, computed once per encoder
    (weights; class, cloud normalisation and a CLAR encoder's whole config) and ``key_extra`` and kept
    in ``cache_dir``; a missing or damaged entry is recomputed."""
    rows = points.shape[0]
    config = getattr(getattr(encoder, "encoder", None), "config", None)
    settings = {"class": type(encoder).__name__, "normalize": getattr(encoder, "normalize", None),
                **({"config": config.to_dict()} if hasattr(config, "to_dict") else {})}

    def check(td) -> None:
        f = td.get("feature", None)
        if f is None or f.dim() != 2 or f.shape[0] != rows:
            raise CorruptArtifact(f"holds {None if f is None else tuple(f.shape)} features, ({rows}, D) expected")

    def compute(folder: Path) -> dict[str, int]:
        f = compute_features(encoder, points, device, batch, progress, desc=f"features {cache_dir.parent.name}")
        TensorDict({"feature": f.contiguous()}, batch_size=[rows]).memmap_(folder)
        return {"rows": rows, "dim": f.shape[1]}

    cache = FeatureCache(cache_dir, kind=FEATURE_CACHE_KIND)
    identity = {"encoder": encoder_digest(encoder), "encoder_settings": settings, **key_extra}
    return cache.get(identity, compute, check=check).get("feature")


@dataclass
class TaskData:
    """Flattened samples of one task: train / val rows of (points|feature, robot_state, action; cached
    grouping indices). Train rows of clouds are on the training device (read every step)."""

    task: str
    train: TensorDict
    val: TensorDict


def frame_mask(success: torch.Tensor, stride: int = 1, after_success: int | None = None) -> torch.Tensor | None:
    """(E, T) bool: the demo frames a run trains and validates on, from the demos' ``success (E, T)``:
    every ``stride``-th frame, up to each episode's first success + ``after_success`` frames (an
    episode that never succeeds keeps every frame); ``None`` when that is every frame."""
    if stride == 1 and after_success is None:
        return None
    E, T = success.shape[:2]
    t = torch.arange(T)
    keep = (t % stride == 0).expand(E, T).clone()
    if after_success is not None:
        s = success.reshape(E, T).bool()
        first = torch.where(s.any(dim=1), s.float().argmax(dim=1), torch.full((E,), T - 1))
        keep &= t[None, :] <= first[:, None] + after_success
    return keep


def prepare_data(cfg: BCConfig, encoder: torch.nn.Module, device: torch.device) -> tuple[list[TaskData], dict[str, Any]]:
    """Train / val rows of every task (demos verified on load; the frames of :func:`frame_mask`) and
    the demo set's identity."""
    identity = None
    out = []
    text_table = load_text_features(cfg.text_features) if cfg.multitask else None  # found from any directory
    n_ep = cfg.num_train + cfg.num_val
    for task in cfg.tasks:
        loaded = load_demo_task(cfg.demos, task, num_episodes=n_ep)
        demos, ident = loaded.data, loaded.identity
        identity = identity or ident
        E, T = demos.batch_size
        pts = demos.get(keys.POINT_CLOUD, None)
        if pts is None and cfg.encoder.reads_clouds:
            raise DemoSetMismatch(f"demo set {cfg.demos} was collected with clouds=false and holds no point clouds, "
                                  f"but encoder.kind={cfg.encoder.kind} reads them: collect a set with clouds (drop "
                                  "clouds=false) into another out_dir, or train encoder.kind=state on this one")
        keep = frame_mask(demos.get(keys.SUCCESS), cfg.frame_stride, cfg.frames_after_success)

        def frames(x: torch.Tensor) -> torch.Tensor:  # (E, T, ...) -> the kept frames (M, ...)
            return x.reshape(E * T, *x.shape[2:]) if keep is None else x[keep]

        def scatter(v: torch.Tensor) -> torch.Tensor:  # (M, ...) -> (E, T, ...), zeros where not kept
            if keep is None:
                return v.reshape(E, T, *v.shape[1:])
            out = v.new_zeros((E, T, *v.shape[1:]))
            out[keep] = v
            return out

        rows: dict[str, torch.Tensor] = {keys.ROBOT_STATE: demos.get(keys.ROBOT_STATE).float(),
                                         "action": demos.get("action").float()}
        extra = {"task": task, "episodes": n_ep, "identity": ident, "data": loaded.digest}
        if cfg.encoder.normalize != "none":  # part of the cache key only when it changes the clouds
            extra["normalize"] = cfg.encoder.normalize
        if cfg.encoder.readout != "head":
            extra["readout"] = cfg.encoder.readout
        if keep is not None:  # part of the cache key only when frames are dropped
            extra["frames"] = {"stride": cfg.frame_stride, "after_success": cfg.frames_after_success}
        if cfg.encoder.is_frozen and getattr(encoder, "in_key", keys.POINT_CLOUD) != keys.POINT_CLOUD:  # the state: no weights, nothing to cache
            rows[keys.FEATURE] = encoder(demos.get(encoder.in_key).float())
        elif cfg.encoder.is_frozen and not cfg.augment.enabled:
            feat = cached_features(encoder, frames(pts), Path(cfg.demos) / task / "features", extra, device,
                                   cfg.feature_batch, cfg.progress)
            rows[keys.FEATURE] = scatter(feat)
        else:  # a trained encoder, or a frozen one on augmented clouds: the clouds, encoded per batch
            rows[keys.POINT_CLOUD] = pts[..., :3].float()
            if not cfg.augment.enabled:  # augmented clouds are grouped on the fly (the cache holds the stored ones')
                index = cached_group_index(encoder, frames(pts), Path(cfg.demos) / task / "patches", extra, device,
                                           cfg.feature_batch, cfg.progress)
                for k, v in (index or {}).items():  # weight-free FPS + KNN of every frame, once
                    rows[k] = scatter(v)
        if text_table is not None:
            rows[keys.TEXT_FEATURE] = instruction_features(task, E, text_table).unsqueeze(1).expand(E, T, -1).clone()
        td = TensorDict(rows, batch_size=[E, T])
        if keep is None:
            train, val = td[: cfg.num_train].reshape(-1), td[cfg.num_train:].reshape(-1)
        else:
            train, val = td[: cfg.num_train][keep[: cfg.num_train]], td[cfg.num_train:][keep[cfg.num_train:]]
        per_batch = keys.FEATURE not in rows  # the train rows are read every step: kept on the device
        out.append(TaskData(task, train.to(device) if per_batch else train, val))
    return out, identity
