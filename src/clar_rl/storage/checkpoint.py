"""Sharded, checksummed, atomically written training checkpoints.

Layout of one checkpoint root (the trainer uses ``<run_dir>/checkpoints``)::

    checkpoints/
      latest                          text file: "step_000200" (written last, atomically)
      step_000100/
        model-00001-of-00003.safetensors ...     model state dict, split by tensors
        optimizer-00001-of-00002.safetensors ... optimizer state tensors (exp_avg, ...)
        state-00001-of-00001.safetensors         tensors of the RNG / scheduler / extra state
        index.json                     tensor name -> shard file, per group; oversize tensors
        state.json                     step + the non-tensor skeletons (optimizer param groups,
                                       scheduler, RNG, sampler, extra) with tensor placeholders
        manifest.json                  clar_rl.storage.manifest: config, seed, counts, sha256 of every file
      step_000200/ ...

- Shards are capped (``max_shard_bytes``, 15 MB by default: checkpoints travel through channels
  with per-file limits); a tensor bigger than the cap gets a shard of its own (``index.json["oversize"]``).
- safetensors (not pickle): loading never executes code, and :func:`load_encoder_weights` reads
  just the ``encoder.*`` tensors.
- A step directory is written atomically (:func:`clar_rl.storage.store.atomic_dir`, the manifest
  last), then the ``latest`` pointer (:func:`~clar_rl.storage.manifest.atomic_file`): a kill at any
  point leaves the previous checkpoint and pointer intact.
- Every file is checksummed in the manifest and verified on load (a mismatch names the file).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping

import numpy as np
import torch

from clar_rl.core.rng import capture_rng_state, restore_rng_state
from clar_rl.storage.manifest import (MANIFEST_NAME, atomic_file, atomic_write_text, checksums_digest, read_manifest,
                                     sha256_file, write_manifest)
from clar_rl.storage.store import CorruptArtifact, atomic_dir, checksum_problems, confined, remove_stale_tmp

CHECKPOINT_FORMAT_VERSION = 1
CHECKPOINT_KIND = "clar_rl.checkpoint"
INDEX_NAME = "index.json"
STATE_NAME = "state.json"
LATEST_NAME = "latest"
CHECKPOINTS_SUBDIR = "checkpoints"
STEP_PREFIX = "step_"
#: every path a checkpoint root holds (``clar_rl.storage.store.check_owned_dir`` patterns; it ignores temps)
CHECKPOINT_FILES = (LATEST_NAME, f"{STEP_PREFIX}*/*.safetensors", f"{STEP_PREFIX}*/{INDEX_NAME}",
                    f"{STEP_PREFIX}*/{STATE_NAME}", f"{STEP_PREFIX}*/{MANIFEST_NAME}")
_SAFETENSORS_META = {"format": "pt"}
_WARNED_OVERSIZE: set[tuple[str, str]] = set()


class CheckpointError(RuntimeError):
    """A checkpoint is missing, incomplete, corrupted or does not match the objects it is loaded into."""


@dataclass
class LoadedCheckpoint:
    """What :func:`load_checkpoint` restored, plus the parts the caller restores itself."""

    path: Path
    step: int
    config: Any
    extra: Any
    rng_state: Any
    manifest: dict[str, Any] = field(repr=False)


# JSON skeletons with tensor placeholders (optimizer / scheduler / RNG / extra state)
def _encode(obj: Any, tensors: dict[str, torch.Tensor], path: str) -> Any:
    """A nested state object as JSON, its tensors moved into ``tensors`` under their path. Tuples,
    non-string keys and numpy arrays are tagged so that :func:`_decode` gives back the original types
    (``optimizer.load_state_dict`` keys its state by int, ``random.setstate`` insists on tuples)."""
    if isinstance(obj, torch.Tensor):
        tensors[path] = obj
        return {"__tensor__": path}
    if isinstance(obj, np.ndarray):
        return {"__ndarray__": obj.tolist(), "dtype": str(obj.dtype), "shape": list(obj.shape)}
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Mapping):
        plain = all(isinstance(k, str) and not k.startswith("__") for k in obj)
        if plain:
            return {k: _encode(v, tensors, f"{path}/{k}") for k, v in obj.items()}
        return {"__dict__": [[_encode(k, {}, path), _encode(v, tensors, f"{path}/{k}")] for k, v in obj.items()]}
    if isinstance(obj, tuple):
        return {"__tuple__": [_encode(v, tensors, f"{path}/{i}") for i, v in enumerate(obj)]}
    if isinstance(obj, list):
        return [_encode(v, tensors, f"{path}/{i}") for i, v in enumerate(obj)]
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    if isinstance(obj, (torch.dtype, torch.device)):
        return {"__torch__": str(obj)}
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"cannot store {type(obj).__name__} at {path!r} in a checkpoint (not tensor/JSON data)")


def _decode(obj: Any, tensors: Mapping[str, torch.Tensor]) -> Any:
    if isinstance(obj, list):
        return [_decode(v, tensors) for v in obj]
    if not isinstance(obj, dict):
        return obj
    if "__tensor__" in obj:
        return tensors[obj["__tensor__"]]
    if "__ndarray__" in obj:
        return np.asarray(obj["__ndarray__"], dtype=obj["dtype"]).reshape(obj["shape"])
    if "__tuple__" in obj:
        return tuple(_decode(v, tensors) for v in obj["__tuple__"])
    if "__dict__" in obj:
        return {_decode(k, tensors): _decode(v, tensors) for k, v in obj["__dict__"]}
    if "__torch__" in obj:
        s = obj["__torch__"]
        return getattr(torch, s.removeprefix("torch.")) if s.startswith("torch.") else torch.device(s)
    return {k: _decode(v, tensors) for k, v in obj.items()}


# Sharding
def _header_entry_bound(name: str, t: torch.Tensor) -> int:
    """Upper bound of this tensor's entry in a safetensors JSON header (compact JSON, widest dtype
    tag, 16-digit offsets), so a planned shard provably fits its byte budget."""
    entry = {name: {"dtype": "BF16", "shape": list(t.shape), "data_offsets": [10**15, 10**15]}}
    return len(json.dumps(entry, separators=(",", ":"))) + 1


_HEADER_BASE = 8 + len(json.dumps({"__metadata__": _SAFETENSORS_META}, separators=(",", ":"))) + 8


def plan_shards(tensors: Mapping[str, torch.Tensor], max_shard_bytes: int) -> list[list[str]]:
    """Greedy split of ``tensors`` (in order) into shards whose safetensors file, header included, is
    at most ``max_shard_bytes``; a tensor that alone exceeds it gets a shard of its own."""
    if max_shard_bytes <= _HEADER_BASE:
        raise ValueError(f"max_shard_bytes={max_shard_bytes} is too small for a safetensors header")
    shards: list[list[str]] = []
    size = max_shard_bytes + 1  # no shard open yet
    for name, t in tensors.items():
        cost = t.numel() * t.element_size() + _header_entry_bound(name, t)
        if size + cost > max_shard_bytes:  # the next shard (an oversize tensor's, which nothing joins)
            shards.append([])
            size = _HEADER_BASE
        shards[-1].append(name)
        size += cost
    return shards


def _write_shard(path: Path, tensors: dict[str, torch.Tensor]) -> None:
    """One safetensors file, synced (a function of its own: tests make it fail mid-save)."""
    from safetensors.torch import save_file

    with atomic_file(path) as part:
        save_file(tensors, str(part), metadata=dict(_SAFETENSORS_META))


def _write_group(directory: Path, group: str, tensors: Mapping[str, torch.Tensor], max_shard_bytes: int,
                 seen_storage: dict[int, str], files: list[str], oversize: list[dict[str, Any]]) -> dict[str, Any]:
    """Write one named group of tensors as shards (appended to ``files``, the oversize ones noted in
    ``oversize``); returns its index entry.
    Tied tensors (same storage, shape and strides) are written once and recorded as aliases
    (safetensors refuses shared memory); partial overlaps are cloned."""
    unique: dict[str, torch.Tensor] = {}
    aliases: dict[str, str] = {}
    ident: dict[tuple, str] = {}  # storage, offset, shape, strides, dtype -> the first name
    for name, t in tensors.items():
        if not isinstance(t, torch.Tensor):
            raise TypeError(f"{group} entry {name!r} is a {type(t).__name__}, not a tensor")
        t = t.detach()
        key = (t.device, t.untyped_storage().data_ptr(), t.storage_offset(), tuple(t.shape), t.stride(), t.dtype)
        if t.numel() > 0 and ident.setdefault(key, name) != name:
            aliases[name] = ident[key]
        else:
            unique[name] = t
    plan = plan_shards(unique, max_shard_bytes)
    weight_map: dict[str, str] = {}
    for i, names in enumerate(plan):
        fname = f"{group}-{i + 1:05d}-of-{len(plan):05d}.safetensors"
        shard: dict[str, torch.Tensor] = {}
        for name in names:
            t = unique[name].to("cpu").contiguous()
            ptr = t.untyped_storage().data_ptr()
            if t.numel() > 0 and ptr in seen_storage and seen_storage[ptr] != name:
                t = t.clone()
            elif t.numel() > 0:
                seen_storage[ptr] = name
            shard[name] = t
            weight_map[name] = fname
        _write_shard(directory / fname, shard)
        files.append(fname)
        nbytes = (directory / fname).stat().st_size
        if nbytes > max_shard_bytes:  # a tensor alone (plan_shards)
            oversize.append({"tensor": names[0], "file": fname, "bytes": nbytes})
            if (group, names[0]) not in _WARNED_OVERSIZE:  # once per tensor per process, not every checkpoint
                _WARNED_OVERSIZE.add((group, names[0]))
                warnings.warn(f"tensor {names[0]!r} ({nbytes} bytes) exceeds max_shard_bytes={max_shard_bytes}: "
                              f"written alone to {fname}", stacklevel=3)
    return {"weight_map": weight_map, "aliases": aliases}


def _read_group(directory: Path, entry: Mapping[str, Any], map_location: Any, names: Iterable[str] | None = None) -> dict[str, torch.Tensor]:
    """Read a group's tensors (all, or only ``names``), touching only the shards that hold them."""
    from safetensors import safe_open

    weight_map: Mapping[str, str] = entry["weight_map"]
    aliases: Mapping[str, str] = entry.get("aliases", {})
    wanted = list(weight_map) + list(aliases) if names is None else list(names)
    by_file: dict[str, list[str]] = {}
    for name in wanted:
        src = aliases.get(name, name)
        by_file.setdefault(weight_map[src], []).append(src)
    device = str(map_location) if map_location is not None else "cpu"
    out: dict[str, torch.Tensor] = {}
    for fname, srcs in by_file.items():
        with safe_open(str(_inside(directory, fname)), framework="pt", device=device) as f:
            for src in dict.fromkeys(srcs):
                out[src] = f.get_tensor(src)
    return {name: out[aliases.get(name, name)] for name in wanted}


# Paths
def _step_dirname(step: int) -> str:
    return f"{STEP_PREFIX}{step:06d}"


def _step_of(path: Path) -> int | None:
    if path.name.startswith(STEP_PREFIX):
        with contextlib.suppress(ValueError):
            return int(path.name[len(STEP_PREFIX):])
    return None


def _is_complete(path: Path) -> bool:
    return (path / MANIFEST_NAME).is_file() and (path / INDEX_NAME).is_file() and (path / STATE_NAME).is_file()


def _is_usable(path: Path) -> bool:
    """Complete, with a readable checkpoint manifest."""
    try:
        return _is_complete(path) and read_manifest(path).get("kind") == CHECKPOINT_KIND
    except (OSError, ValueError):
        return False


def _inside(path: Path, fname: str) -> Path:
    """``path / fname`` for a file name a checkpoint records, refused when it leads outside ``path``."""
    try:
        return confined(path, fname, what="the recorded file")
    except CorruptArtifact as err:
        raise CheckpointError(f"corrupted checkpoint {path}: {err}") from None


def list_checkpoints(root: str | os.PathLike) -> list[Path]:
    """Complete checkpoints under ``root`` (a checkpoint root or a run dir), oldest step first."""
    found: list[Path] = []
    for r in (Path(root), Path(root) / CHECKPOINTS_SUBDIR):
        if r.is_dir():
            found += [p for p in r.iterdir() if p.is_dir() and not p.is_symlink() and _step_of(p) is not None
                      and _is_usable(p)]
    return sorted(found, key=lambda p: (_step_of(p), p.stat().st_mtime_ns))


def latest_checkpoint(run_dir: str | os.PathLike) -> Path | None:
    """The checkpoint named by the ``latest`` pointer under ``run_dir`` or ``run_dir/checkpoints``;
    if the pointer is missing, names an incomplete or damaged directory (an unreadable manifest),
    or names anything but a step directory beside it (``../x`` is never followed), the highest
    complete step directory (with a warning). ``None`` when there is no checkpoint at all."""
    run_dir = Path(run_dir)
    for r in (run_dir, run_dir / CHECKPOINTS_SUBDIR):
        pointer = r / LATEST_NAME
        if pointer.is_file():
            name = pointer.read_text().strip()
            target = r / name
            if "/" in name or os.sep in name or _step_of(target) is None or target.is_symlink():
                warnings.warn(f"{pointer} names {name!r}, not a step directory of {r}; using the newest complete step",
                              stacklevel=2)
            elif _is_usable(target):
                return target
            else:
                warnings.warn(f"{pointer} names {target.name}, which is missing, incomplete or damaged; using the newest "
                              "complete step", stacklevel=2)
    found = list_checkpoints(run_dir)
    return found[-1] if found else None


def _resolve(path: str | os.PathLike) -> Path:
    path = Path(path)
    if _is_complete(path):
        return path
    if path.is_dir():
        if (latest := latest_checkpoint(path)) is not None:
            return latest
        if (path / MANIFEST_NAME).exists() or _step_of(path) is not None:
            raise CheckpointError(f"{path} is an incomplete checkpoint (missing {MANIFEST_NAME}/{INDEX_NAME}/{STATE_NAME})")
        raise CheckpointError(f"no checkpoint found in {path} (looked for {LATEST_NAME} and {STEP_PREFIX}* directories)")
    raise CheckpointError(f"checkpoint path {path} does not exist")


def checkpoint_digest(path: str | os.PathLike) -> str:
    """What a checkpoint holds, by content, without reading a weight: sha256 over its manifest's
    file sha256s. ``path``: a step dir, checkpoint root or run dir, or a ``.safetensors`` file (its sha256)."""
    path = Path(path)
    if path.is_file():
        return sha256_file(path)
    return checksums_digest(read_manifest(_resolve(path)).get("checksums") or {})


def unwrap_model(model: torch.nn.Module) -> torch.nn.Module:
    """The module whose ``state_dict`` is saved: DistributedDataParallel / DataParallel and
    torch.compile wrappers stripped."""
    while True:
        if isinstance(model, (torch.nn.parallel.DistributedDataParallel, torch.nn.DataParallel)):
            model = model.module
        elif isinstance(getattr(model, "_orig_mod", None), torch.nn.Module):
            model = model._orig_mod
        else:
            return model


# Save
_RESERVED_MANIFEST_KEYS = frozenset({"kind", "format_version", "code_version", "created", "host", "seed", "counts",
                                     "config", "checksums", "step"})


def save_checkpoint(dir: str | os.PathLike, *, model: torch.nn.Module,  # noqa: A002 - the public keyword name
                    optimizer: torch.optim.Optimizer | None = None, scheduler: Any = None, step: int,
                    rng_state: Any = None, config: Any = None, extra: Any = None, max_shard_bytes: int = 15_000_000,
                    keep_last: int | None = 3, exclude_prefixes: Iterable[str] = (), seed: int | None = None,
                    manifest_extra: Mapping[str, Any] | None = None) -> Path:
    """Write ``dir/step_{step:06d}/`` atomically, point ``dir/latest`` at it, prune old ones; returns
    the new directory (re-saving a step replaces it).

    Args:
        model: its (unwrapped) ``state_dict`` goes to ``model-*.safetensors``.
        optimizer: state tensors to ``optimizer-*.safetensors``; param groups etc. to ``state.json``.
        scheduler: any object with ``state_dict()``, stored as JSON.
        rng_state: anything JSON/tensor-like (the trainer: every rank's RNG and the sampler
            position); default ``{"per_rank": [capture_rng_state()]}``.
        config: run config (dict or OmegaConf), recorded in the manifest.
        extra: anything JSON/tensor-like the caller wants back from :func:`load_checkpoint`.
        max_shard_bytes: cap on each shard file's size (header included).
        keep_last: keep this many most recently written checkpoints (``None`` or 0 keeps all).
        exclude_prefixes: model state keys to leave out (loading tolerates their absence).
        seed: recorded in the manifest (default: ``config["seed"]`` when present).
        manifest_extra: more top-level manifest entries (JSON), e.g. the ``"encoder"`` record.
    """
    reserved = sorted(set(manifest_extra or {}) & _RESERVED_MANIFEST_KEYS)
    if reserved:
        raise ValueError(f"manifest_extra may not set the manifest's own entries {reserved}")
    root, step = Path(dir), int(step)
    root.mkdir(parents=True, exist_ok=True)
    final = root / _step_dirname(step)
    remove_stale_tmp(root)  # leftovers of a save that was killed (not just interrupted by an exception)
    with atomic_dir(final, replace=True) as tmp:
        exclude = tuple(exclude_prefixes)
        model_sd = {k: v for k, v in unwrap_model(model).state_dict().items() if not k.startswith(exclude)}
        seen: dict[int, str] = {}
        files: list[str] = []
        oversize: list[dict[str, Any]] = []
        groups = {"model": _write_group(tmp, "model", model_sd, max_shard_bytes, seen, files, oversize)}
        groups["model"]["excluded_prefixes"] = list(exclude)
        opt_tensors: dict[str, torch.Tensor] = {}
        opt_skeleton = _encode(optimizer.state_dict(), opt_tensors, "optimizer") if optimizer is not None else None
        if rng_state is None:
            rng_state = {"per_rank": [capture_rng_state()]}
        state_tensors: dict[str, torch.Tensor] = {}
        skeleton = {"step": step, "optimizer": opt_skeleton,
                    "scheduler": None if scheduler is None else _encode(scheduler.state_dict(), state_tensors, "scheduler"),
                    "rng": _encode(rng_state, state_tensors, "rng"), "extra": _encode(extra, state_tensors, "extra")}
        for group, tensors in (("optimizer", opt_tensors), ("state", state_tensors)):
            if tensors:
                groups[group] = _write_group(tmp, group, tensors, max_shard_bytes, seen, files, oversize)
        atomic_write_text(tmp / STATE_NAME, json.dumps(skeleton))
        index = {"format_version": CHECKPOINT_FORMAT_VERSION, "max_shard_bytes": max_shard_bytes, "groups": groups,
                 "oversize": oversize}
        atomic_write_text(tmp / INDEX_NAME, json.dumps(index, indent=1))
        files += [STATE_NAME, INDEX_NAME]
        if seed is None and isinstance(config, Mapping) and isinstance(config.get("seed"), int):
            seed = config["seed"]
        counts = {"step": step, "model_tensors": len(model_sd), "shards": sum(f.endswith(".safetensors") for f in files),
                  "bytes": sum((tmp / f).stat().st_size for f in files)}
        write_manifest(tmp, kind=CHECKPOINT_KIND, format_version=CHECKPOINT_FORMAT_VERSION, config=config, seed=seed,
                       counts=counts, files=files, extra={**dict(manifest_extra or {}), "step": step})
    atomic_write_text(root / LATEST_NAME, final.name + "\n")
    if keep_last:
        _prune(root, keep_last, protect=final)
    return final


def _prune(root: Path, keep_last: int, protect: Path) -> None:
    """Keep the ``keep_last`` most recently *written* checkpoints (not the highest steps: after a
    resume from an older checkpoint, the new ones are the ones that matter)."""
    ckpts = [p for p in root.iterdir() if p.is_dir() and _step_of(p) is not None and _is_complete(p)]
    ckpts.sort(key=lambda p: ((p / MANIFEST_NAME).stat().st_mtime_ns, _step_of(p)))
    others = [p for p in ckpts if p != protect]
    for p in others[: max(0, len(ckpts) - keep_last)]:
        shutil.rmtree(p, ignore_errors=True)


# Load
def _verify(path: Path, manifest: Mapping[str, Any], files: Iterable[str]) -> None:
    """``files`` against the sha256 ``manifest`` records (:func:`~clar_rl.storage.store.checksum_problems`)."""
    try:
        problems = checksum_problems(path, manifest, files)
    except CorruptArtifact as err:  # a recorded name leading outside the checkpoint
        problems = [str(err)]
    if problems:
        raise CheckpointError(f"corrupted checkpoint {path}: " + "; ".join(problems))


def _read_meta(path: Path, *, every: bool) -> tuple[dict[str, Any], dict[str, Any]]:
    """The manifest and the index of the checkpoint ``path``, verified: the index and (``every``)
    every file the manifest records."""
    manifest = read_manifest(path)
    if manifest.get("kind") != CHECKPOINT_KIND:
        raise CheckpointError(f"{path / MANIFEST_NAME} is a {manifest.get('kind')!r} manifest, not a checkpoint")
    if int(manifest.get("format_version", -1)) > CHECKPOINT_FORMAT_VERSION:
        raise CheckpointError(f"{path} has checkpoint format {manifest['format_version']}, newer than this code ({CHECKPOINT_FORMAT_VERSION})")
    _verify(path, manifest, [INDEX_NAME, *(manifest.get("checksums", {}) if every else ())])
    return manifest, json.loads((path / INDEX_NAME).read_text())


def load_checkpoint(dir_or_run_dir: str | os.PathLike, model: torch.nn.Module,
                    optimizer: torch.optim.Optimizer | None = None, scheduler: Any = None, map_location: Any = "cpu",
                    *, sampler: Any = None, restore_rng: bool = True, rank: int = 0) -> LoadedCheckpoint:
    """Verify and restore a checkpoint written by :func:`save_checkpoint` (``dir_or_run_dir``: a
    ``step_*`` directory, a checkpoint root, or a run dir: its ``latest``).

    Every file's sha256 is checked first (a mismatch raises :class:`CheckpointError` naming the
    file). Restores the model (strictly, but for the ``exclude_prefixes`` keys), the optimizer,
    scheduler and sampler when given and stored, and (``restore_rng``) the global RNG states of
    ``rank`` (``rank % saved_ranks``, with a warning, when it saved fewer). Tensors are read onto
    ``map_location``.
    """
    path = _resolve(dir_or_run_dir)
    manifest, index = _read_meta(path, every=True)
    skeleton = json.loads((path / STATE_NAME).read_text())
    groups = index["groups"]
    result = unwrap_model(model).load_state_dict(_read_group(path, groups["model"], map_location), strict=False)
    excluded = tuple(groups["model"].get("excluded_prefixes", []))
    missing = [k for k in result.missing_keys if not k.startswith(excluded)]
    if missing or result.unexpected_keys:
        raise CheckpointError(f"{path}: model does not match the checkpoint: missing {missing[:10]}, "
                              f"unexpected {result.unexpected_keys[:10]}")
    if optimizer is not None:
        if skeleton.get("optimizer") is None:
            raise CheckpointError(f"{path} holds no optimizer state")
        opt_tensors = _read_group(path, groups["optimizer"], map_location) if "optimizer" in groups else {}
        optimizer.load_state_dict(_decode(skeleton["optimizer"], opt_tensors))
    state_tensors = _read_group(path, groups["state"], "cpu") if "state" in groups else {}
    if scheduler is not None:
        if skeleton.get("scheduler") is None:
            raise CheckpointError(f"{path} holds no scheduler state")
        scheduler.load_state_dict(_decode(skeleton["scheduler"], state_tensors))
    rng_state = _decode(skeleton.get("rng"), state_tensors)
    if sampler is not None and isinstance(rng_state, Mapping) and rng_state.get("sampler") is not None:
        sampler.load_state_dict(rng_state["sampler"])
    if restore_rng and isinstance(rng_state, Mapping) and rng_state.get("per_rank"):
        per_rank = rng_state["per_rank"]
        if rank >= len(per_rank):
            warnings.warn(f"checkpoint has RNG states for {len(per_rank)} ranks; rank {rank} reuses rank {rank % len(per_rank)}'s", stacklevel=2)
        restore_rng_state(per_rank[rank % len(per_rank)])
    return LoadedCheckpoint(path=path, step=int(skeleton["step"]), config=manifest.get("config"),
                            extra=_decode(skeleton.get("extra"), state_tensors), rng_state=rng_state, manifest=manifest)


def load_encoder_weights(path: str | os.PathLike, encoder: torch.nn.Module, *, prefix: str = "encoder.") -> list[str]:
    """Load only the ``prefix``-ed model weights (prefix stripped) into ``encoder``, strictly.

    ``path``: a checkpoint directory, checkpoint root or run dir (its latest checkpoint). Only the
    shards holding those tensors are read (and checksummed), so downstream recipes do not pay for
    the decoder, teachers or optimizer state. Returns the encoder keys that were loaded.
    """
    ckpt = _resolve(path)
    manifest, index = _read_meta(ckpt, every=False)
    entry = index["groups"]["model"]
    aliases = entry.get("aliases", {})
    names = [k for k in list(entry["weight_map"]) + list(aliases) if k.startswith(prefix)]
    if not names:
        tops = sorted({k.split(".", 1)[0] + "." for k in entry["weight_map"]})
        raise CheckpointError(f"{ckpt} has no model tensors starting with {prefix!r} (top-level prefixes: {tops})")
    _verify(ckpt, manifest, sorted({entry["weight_map"][aliases.get(n, n)] for n in names}))
    tensors = {k[len(prefix):]: v for k, v in _read_group(ckpt, entry, "cpu", names).items()}
    result = encoder.load_state_dict(tensors, strict=False)
    if result.missing_keys or result.unexpected_keys:
        raise CheckpointError(f"encoder does not match the {prefix!r} weights of {path}: missing "
                              f"{result.missing_keys[:10]}, unexpected {result.unexpected_keys[:10]}")
    return sorted(tensors)
