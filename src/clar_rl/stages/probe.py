"""A linear probe of frozen point-cloud features: how linearly a cloud's feature tells where the hand,
the task's object and its goal are, and how the object is turned.

Per task: every demo frame's cloud -> a frozen encoder's feature ``(M, D)``; the targets come from
the frame's MetaWorld ``state`` (:data:`PROBE_TARGETS`). Episodes, never frames, are split into
train / validation / test (consecutive frames are nearly the same cloud). A closed-form ridge
regression is fitted on the train episodes for every alpha of a grid, the alpha with the lowest
validation error kept and the test error reported; likewise for a random-init encoder of the
checkpoint's architecture and for the train episodes' mean.

Errors: for a position the RMS of the 3-D error, metres ("overall": ``sqrt`` of the positions' mean
MSE); for the orientation the RMS of the rotation angle ``2 acos(|<q_hat / |q_hat|, q>|)``, degrees,
the quaternion regressed as 4 numbers after its sign is aligned with the train episodes' mean.
"""

from __future__ import annotations

import copy
import csv
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn

from clar_rl.core import check_bool, check_int, keys
from clar_rl.data.demos import check_tasks, load_demo_task
from clar_rl.models import CLAREncoder
from clar_rl.policies import STATE_DIM, CLARFeature, build_encoder, check_readout
from clar_rl.stages.bc import cached_features
from clar_rl.storage.manifest import atomic_file, atomic_write_text
from clar_rl.training import resolve_device

__all__ = ["PROBE_TARGETS", "POSITION_TARGETS", "DEFAULT_ALPHAS", "RidgeFit", "ProbeConfig", "probe_targets",
           "episode_split", "fit_ridge", "position_rmse", "rotation_rms_deg", "linear_probe", "probe_encoders",
           "probe_task", "pooled_rmse", "run_probe", "probe_table"]

#: target name -> the columns of MetaWorld's 39-D ``state`` that hold it (positions: world-frame xyz,
#: metres; ``object_rot``: the first object's quaternion (w, x, y, z))
PROBE_TARGETS: dict[str, slice] = {"hand": slice(0, 3), "object": slice(4, 7), "goal": slice(36, 39),
                                   "object_rot": slice(7, 11)}
#: the targets scored as positions (cm in the table); the others are orientations (degrees)
POSITION_TARGETS = ("hand", "object", "goal")
#: ridge strengths tried (per-row penalty: mean squared error + alpha ||W||^2 on standardised features)
DEFAULT_ALPHAS: tuple[float, ...] = (1e-8, 1e-7, 1e-6, 1e-5, 1e-4, 1e-3, 1e-2, 1e-1, 1.0, 10.0)
#: the encoders a probe compares; "mean" is the feature-free baseline
ENCODER_ROWS = ("checkpoint", "random")


def probe_targets(state: torch.Tensor) -> dict[str, torch.Tensor]:
    """``state (..., 39)`` MetaWorld observation -> ``{"hand", "object", "goal": (..., 3)}`` world-frame
    metres and ``{"object_rot": (..., 4)}`` quaternion (float64; left out unless every row is a unit
    quaternion: some tasks' state holds zeros there)."""
    if state.shape[-1] != STATE_DIM:
        raise ValueError(f"probe targets are read from MetaWorld's {STATE_DIM}-D {keys.STATE!r}; got shape {tuple(state.shape)}")
    out = {name: state[..., cols].double() for name, cols in PROBE_TARGETS.items()}
    q = out["object_rot"]
    if q.numel() == 0 or not bool(((q.norm(dim=-1) - 1).abs() < 1e-3).all()):
        del out["object_rot"]  # MetaWorld gives zeros where the task's object has no orientation (handle-pull)
    return out


def episode_split(episode: torch.Tensor, num_val: int, num_test: int) -> dict[str, torch.Tensor]:
    """``{"train", "val", "test"}`` -> int64 frame indices (ascending), split by the episode ids
    ``episode (M,)``: of the distinct ids ascending, the last ``num_test`` test, the ``num_val`` before
    them validation, the rest (at least one) train."""
    episode = torch.as_tensor(episode)
    if episode.dim() != 1 or episode.numel() == 0:
        raise ValueError(f"episode must be a non-empty (M,) tensor of per-frame episode ids, got shape {tuple(episode.shape)}")
    for name, v in (("num_val", num_val), ("num_test", num_test)):
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ValueError(f"{name} must be an integer >= 1 (episodes), got {v!r}")
    ids = torch.unique(episode)  # sorted
    if ids.numel() < num_val + num_test + 1:
        raise ValueError(f"the probe needs at least num_val + num_test + 1 = {num_val + num_test + 1} episodes "
                         f"(>= 1 for training); got {ids.numel()}: lower num_val / num_test or collect more episodes")
    n_train = ids.numel() - num_val - num_test
    parts = {"train": ids[:n_train], "val": ids[n_train:n_train + num_val], "test": ids[n_train + num_val:]}
    return {k: torch.nonzero(torch.isin(episode, v)).squeeze(1) for k, v in parts.items()}


@dataclass
class RidgeFit:
    """``predict(x) = x @ weight + bias``; weight (D, k), bias (k,), float64."""

    weight: torch.Tensor
    bias: torch.Tensor
    alpha: float

    def predict(self, x: torch.Tensor) -> torch.Tensor:
        return x.double() @ self.weight + self.bias


def _check_alphas(alphas: Sequence[float]) -> list[float]:
    alphas = [float(a) for a in alphas]
    if not alphas or not all(math.isfinite(a) and a > 0 for a in alphas):
        raise ValueError(f"alphas must be a non-empty list of positive ridge strengths, got {alphas}")
    return alphas


def fit_ridge(x: torch.Tensor, y: torch.Tensor, alphas: float | Sequence[float]) -> RidgeFit | list[RidgeFit]:
    """Ridge regression with an unpenalised bias, in closed form (float64): minimises
    ``mean_i ||x_i W + b - y_i||^2 + alpha ||W||_F^2`` for ``x (n, D)``, ``y (n, k)`` (one
    eigendecomposition serves every alpha; a sequence of alphas returns one fit per alpha)."""
    single = not isinstance(alphas, Sequence)
    grid = _check_alphas([alphas] if single else alphas)
    x, y = x.double(), y.double()
    if x.dim() != 2 or y.dim() != 2 or x.shape[0] != y.shape[0] or x.shape[0] == 0:
        raise ValueError(f"fit_ridge needs x (n, D) and y (n, k) with the same n >= 1; got {tuple(x.shape)} and {tuple(y.shape)}")
    xm, ym = x.mean(0), y.mean(0)
    xc, yc = x - xm, y - ym
    n = x.shape[0]
    evals, evecs = torch.linalg.eigh(xc.T @ xc / n)
    proj = evecs.T @ (xc.T @ yc / n)  # (D, k)
    fits = []
    for a in grid:
        w = evecs @ (proj / (evals.clamp_min(0) + a)[:, None])
        fits.append(RidgeFit(w, ym - xm @ w, a))
    return fits[0] if single else fits


def position_rmse(pred: torch.Tensor, target: torch.Tensor) -> float:
    """RMS of the 3-D position error: ``sqrt(mean_i ||pred_i - target_i||^2)`` for ``(n, 3)``."""
    return float(((pred.double() - target.double()) ** 2).sum(-1).mean().sqrt())


def rotation_rms_deg(pred: torch.Tensor, target: torch.Tensor) -> float:
    """RMS, in degrees, of the angle of the rotation between ``pred (n, 4)`` (any non-zero length:
    normalised here) and unit quaternions ``target (n, 4)``: ``2 acos(|<pred / |pred|, target>|)``."""
    pred = pred.double() / pred.double().norm(dim=-1, keepdim=True).clamp_min(1e-12)
    cos = (pred * target.double()).sum(-1).abs().clamp(max=1.0)
    return float(torch.rad2deg(2 * torch.acos(cos)).pow(2).mean().sqrt())


def _error(name: str, pred: torch.Tensor, target: torch.Tensor) -> float:
    return position_rmse(pred, target) if name in POSITION_TARGETS else rotation_rms_deg(pred, target)


def _align_quaternions(q: torch.Tensor, reference: torch.Tensor) -> torch.Tensor:
    """``q (n, 4)`` with each row's sign chosen so that it agrees with ``reference (4,)``."""
    sign = torch.where((q @ reference) < 0, -1.0, 1.0).to(q)
    return q * sign[:, None]


def _check_rows(features: torch.Tensor, targets: Mapping[str, torch.Tensor], episode: torch.Tensor) -> None:
    if features.dim() != 2:
        raise ValueError(f"features must be (M, D), got shape {tuple(features.shape)}")
    m = features.shape[0]
    for name, t in targets.items():
        k = 3 if name in POSITION_TARGETS else 4
        if name not in PROBE_TARGETS:
            raise ValueError(f"unknown probe target {name!r}; known: {list(PROBE_TARGETS)}")
        if t.dim() != 2 or t.shape != (m, k):
            raise ValueError(f"target {name!r} has shape {tuple(t.shape)}; (M, {k}) with M = {m} (one row per feature row) expected")
    if episode.shape != (m,):
        raise ValueError(f"episode has shape {tuple(episode.shape)}; ({m},) expected (one episode id per feature row)")
    if not bool(torch.isfinite(features).all()):
        raise ValueError("features hold non-finite values (NaN or inf): the encoder's output cannot be probed")


def linear_probe(features: torch.Tensor | None, targets: Mapping[str, torch.Tensor], episode: torch.Tensor, *,
                 num_val: int, num_test: int, alphas: Sequence[float] = DEFAULT_ALPHAS) -> dict[str, Any]:
    """Fit a ridge probe of ``features (M, D)`` (standardised on the train episodes) -> each target
    (name of :data:`PROBE_TARGETS` -> ``(M, 3)`` positions or ``(M, 4)`` unit quaternions), one alpha
    per target chosen on the validation episodes, and score it on the test episodes;
    ``features=None`` scores the train mean instead.

    Returns ``{"test": {target: error, "overall": rmse of the positions}, "mse": {target: error^2},
    "alpha": {target: a}, "val": {target: error}, "frames": {split: count}, "episodes": {split:
    count}}`` (metres; degrees for an orientation).
    """
    episode = torch.as_tensor(episode)
    _check_rows(features if features is not None else torch.zeros(episode.shape[0], 0), targets, episode)
    split = episode_split(episode, num_val, num_test)
    out: dict[str, Any] = {"test": {}, "mse": {}, "alpha": {}, "val": {},
                           "frames": {k: int(v.numel()) for k, v in split.items()},
                           "episodes": {k: int(torch.unique(episode[v]).numel()) for k, v in split.items()}}
    tr, va, te = split["train"], split["val"], split["test"]
    if features is not None:
        x = features.double()
        mu, sd = x[tr].mean(0), x[tr].std(0, unbiased=False)
        x = (x - mu) / torch.where(sd > 1e-12, sd, torch.ones_like(sd))  # constant features stay 0
    for name, y in targets.items():
        y = y.double()
        if name not in POSITION_TARGETS:  # a quaternion: every row's sign agrees with the train mean's
            y = _align_quaternions(y, _align_quaternions(y[tr], y[tr][0]).mean(0))
        if features is None:
            mean = y[tr].mean(0)
            pred_te = mean.expand(te.numel(), -1)
            out["alpha"][name], out["val"][name] = None, _error(name, mean.expand(va.numel(), -1), y[va])
        else:
            fits = fit_ridge(x[tr], y[tr], list(alphas))
            val = [_error(name, f.predict(x[va]), y[va]) for f in fits]
            best = min(range(len(fits)), key=lambda i: (val[i], -fits[i].alpha))  # ties: the stronger penalty
            pred_te = fits[best].predict(x[te])
            out["alpha"][name], out["val"][name] = fits[best].alpha, val[best]
        out["test"][name] = _error(name, pred_te, y[te])
        out["mse"][name] = out["test"][name] ** 2
    positions = [out["mse"][t] for t in targets if t in POSITION_TARGETS]
    if positions:
        out["test"]["overall"] = math.sqrt(sum(positions) / len(positions))
    return out


def probe_encoders(checkpoint: str, seed: int = 0, readout: str = "head") -> dict[str, nn.Module]:
    """``{"checkpoint": the frozen CLAR encoder of checkpoint, "random": the same architecture
    (the checkpoint's recorded encoder config) randomly initialised from ``seed``}``, both
    ``(B, N, 3) -> (B, F)`` through the same ``readout`` (:class:`~clar_rl.policies.CLARFeature`)."""
    trained = build_encoder("clar", checkpoint=checkpoint, readout=readout)
    with torch.random.fork_rng(devices=[]):  # the caller's RNG stream is not consumed
        torch.manual_seed(seed)
        random = CLARFeature(CLAREncoder(copy.deepcopy(trained.encoder.config)), readout=readout)
    return {"checkpoint": trained, "random": random}


@dataclass
class ProbeConfig:
    """What to probe (see ``recipes/config/probe.yaml``)."""

    tasks: list[str]
    demos: str = "data/demos"
    checkpoint: str = "assets/checkpoints/clar_small_metaworld35/step_001002"
    random_seed: int = 0
    readout: str = "head"        # what the features are (clar_rl.policies.CLAR_READOUTS)
    episodes: int | None = None  # the first this many episodes per task; None: all stored
    num_val: int = 5
    num_test: int = 5
    frame_stride: int = 1        # every k-th frame of an episode (consecutive frames are near copies)
    alphas: list[float] = field(default_factory=lambda: list(DEFAULT_ALPHAS))
    device: str = "auto"
    feature_batch: int = 256
    out_dir: str = "outputs/probe"
    progress: bool = True

    def __post_init__(self) -> None:
        self.tasks = check_tasks(self.tasks)
        self.num_val = check_int("num_val", self.num_val, low=1)
        self.num_test = check_int("num_test", self.num_test, low=1)
        self.episodes = check_int("episodes", self.episodes, low=self.num_val + self.num_test + 1,
                                  none="all stored episodes")
        for name, low in (("frame_stride", 1), ("feature_batch", 1), ("random_seed", 0)):
            setattr(self, name, check_int(name, getattr(self, name), low=low))
        self.alphas = _check_alphas(self.alphas)
        check_readout(self.readout)
        self.progress = check_bool("progress", self.progress)
        if not self.checkpoint or not Path(self.checkpoint).exists():
            raise FileNotFoundError(f"checkpoint: no CLAR checkpoint at {self.checkpoint!r} (a recipes/pretrain.py step dir or run dir)")


def probe_task(cfg: ProbeConfig, task: str, encoders: Mapping[str, nn.Module], device: torch.device) -> dict[str, Any]:
    """The probe of one task: ``{"checkpoint": linear_probe(...), "random": ..., "mean": ...}``, the
    features cached beside the demos (:func:`clar_rl.stages.bc.cached_features`)."""
    loaded = load_demo_task(cfg.demos, task, num_episodes=cfg.episodes)
    demos = loaded.data[:, :: cfg.frame_stride]
    E, T = demos.batch_size
    flat = demos.reshape(-1)
    targets = probe_targets(flat.get(keys.STATE))
    episode = flat.get("episode")
    extra = {"task": task, "episodes": E, "identity": loaded.identity, "data": loaded.digest}
    if cfg.frame_stride != 1:
        extra["frame_stride"] = cfg.frame_stride
    if cfg.readout != "head":  # part of the cache key only when it is not the default
        extra["readout"] = cfg.readout
    out = {"mean": linear_probe(None, targets, episode, num_val=cfg.num_val, num_test=cfg.num_test)}
    for name, enc in encoders.items():
        feat = cached_features(enc, flat.get(keys.POINT_CLOUD), Path(cfg.demos) / task / "features", extra, device,
                               cfg.feature_batch, cfg.progress)
        out[name] = linear_probe(feat, targets, episode, num_val=cfg.num_val, num_test=cfg.num_test, alphas=cfg.alphas)
    return out


def pooled_rmse(results: Mapping[str, Mapping[str, Any]], row: str, target: str) -> float:
    """RMS error over the test frames of every task together (of the tasks that have the target;
    NaN when none has it)."""
    have = [r[row] for r in results.values() if target == "overall" or target in r[row]["mse"]]
    if not have:
        return float("nan")
    n = [r["frames"]["test"] for r in have]
    if target == "overall":
        mse = [sum(r["mse"][t] for t in POSITION_TARGETS) / len(POSITION_TARGETS) for r in have]
    else:
        mse = [r["mse"][target] for r in have]
    return math.sqrt(sum(a * b for a, b in zip(n, mse)) / sum(n))


def _rows(results: Mapping[str, Mapping[str, Any]]) -> list[dict[str, Any]]:
    """One flat row per task and one for all tasks pooled: error (m; degrees for an orientation)
    per target and row, ratios."""
    rows = []
    names = list(results) + (["all"] if len(results) > 1 else [])
    for task in names:
        row: dict[str, Any] = {"task": task}
        for enc in (*ENCODER_ROWS, "mean"):
            for tgt in (*PROBE_TARGETS, "overall"):
                row[f"{tgt}_{enc}"] = (pooled_rmse(results, enc, tgt) if task == "all"
                                       else results[task][enc]["test"].get(tgt, float("nan")))
        for tgt in (*PROBE_TARGETS, "overall"):
            row[f"{tgt}_ratio"] = row[f"{tgt}_checkpoint"] / row[f"{tgt}_random"] if row[f"{tgt}_random"] > 0 else float("nan")
        rows.append(row)
    return rows


def _cell(target: str, value: float) -> str:
    """cm for a position, degrees for an orientation; '-' where the task has no such target."""
    if math.isnan(value):
        return "-"
    return f"{100 * value:.2f}" if target in POSITION_TARGETS else f"{value:.2f}"


def probe_table(results: Mapping[str, Mapping[str, Any]], cfg: ProbeConfig | None = None) -> str:
    """The Markdown table: RMS error per target (cm; degrees for the orientation) per encoder row, and
    checkpoint / random."""
    cols = [f"{t}: checkpoint | random | mean" for t in PROBE_TARGETS] + [f"ratio {t}" for t in (*PROBE_TARGETS, "overall")]
    n = 1 + 3 * len(PROBE_TARGETS) + len(PROBE_TARGETS) + 1
    lines = ["| task | " + " | ".join(cols) + " |", "|" + "---|" * n]
    for r in _rows(results):
        cells = [_cell(t, r[f"{t}_{e}"]) for t in PROBE_TARGETS for e in (*ENCODER_ROWS, "mean")]
        ratios = ["-" if math.isnan(r[f"{t}_ratio"]) else f"{r[f'{t}_ratio']:.2f}" for t in (*PROBE_TARGETS, "overall")]
        name = "**all tasks (pooled)**" if r["task"] == "all" else r["task"]
        lines.append(f"| {name} | " + " | ".join(cells + ratios) + " |")
    head = ["RMS error on held-out episodes: 3-D position, cm; the object's orientation (`object_rot`), degrees "
            "(ridge probe of frozen features; ratio = checkpoint / random-init, target <= 0.5; overall: the positions)."]
    if cfg is not None:
        any_r = next(iter(results.values()))["checkpoint"]
        head.append(f"checkpoint `{cfg.checkpoint}`; random init: the same architecture, seed {cfg.random_seed}; "
                    f"readout `{cfg.readout}`; "
                    f"episodes per task train/val/test {any_r['episodes']['train']}/{any_r['episodes']['val']}/"
                    f"{any_r['episodes']['test']}, frame stride {cfg.frame_stride}; alphas {cfg.alphas}.")
    return "\n".join(head) + "\n\n" + "\n".join(lines) + "\n"


def run_probe(cfg: ProbeConfig) -> dict[str, Any]:
    """Probe every task of ``cfg`` and write ``probe.md``, ``probe.csv`` (metres) and ``probe.json``
    to ``cfg.out_dir``; returns ``{"results", "table", "files"}``."""
    device = resolve_device(cfg.device)
    encoders = probe_encoders(cfg.checkpoint, cfg.random_seed, cfg.readout)
    for e in encoders.values():
        e.to(device)
    results = {t: probe_task(cfg, t, encoders, device) for t in cfg.tasks}
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    table = probe_table(results, cfg)
    rows = _rows(results)
    atomic_write_text(out / "probe.md", table)
    with atomic_file(out / "probe.csv") as tmp, open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    atomic_write_text(out / "probe.json", json.dumps({"config": asdict(cfg), "results": results}, indent=1, default=str))
    return {"results": results, "table": table, "files": {k: str(out / f"probe.{k}") for k in ("md", "csv", "json")}}
