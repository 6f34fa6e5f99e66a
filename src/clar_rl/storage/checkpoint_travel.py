"""Travel checkpoints: a small copy of a checkpoint that a run can resume from.

A full checkpoint of ``model=base`` (~360 MB) does not fit through the file channels between GPU
sessions (8 files of <= 16 MiB). A *travel* checkpoint keeps what a resume cannot rebuild:

- the trained weights in ``dtype`` (bf16 by default; the rounding, at most 2^-8 relative, is below
  one AdamW step of lr 1e-3 on weights of ~0.02), and so the same tensors of every state dict of the
  model in ``extra`` (a behaviour-cloning run's ``selected_state`` and ``train_state``);
- every other model tensor (buffers, integer counters) unchanged;
- the scheduler, the RNG / sampler state and the rest of ``extra`` (history, identity, timings), exactly;
- no optimizer state (AdamW's moments are 2/3 of a full checkpoint).

It is written by :func:`clar_rl.storage.checkpoint.save_checkpoint` (same format), its manifest
adding ``"travel": {dtype, source_step, optimizer: "dropped", cast, kept, cast_extra,
source_code_version, source_sha256}``. :meth:`clar_rl.training.Trainer.restore` resumes from it: weights
cast back, AdamW from zero moments, the learning rate re-warmed over ``optim.rewarmup_steps``; so does a
behaviour-cloning run (:mod:`clar_rl.stages.bc`: Adam from zero moments, recorded in its results).
"Trained" tensors are those of the source optimizer's ``param_names`` (without them: every floating
tensor); an ``extra`` state dict is one whose keys are all model tensor names.

    python -m clar_rl.storage.checkpoint_travel RUN_OR_CKPT DST [--dtype bfloat16] [--max-shard-mb 15]

writes ``DST/step_XXXXXX/`` and ``DST/latest`` (copy them to ``<run_dir>/checkpoints/`` to resume).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import warnings
from pathlib import Path
from types import SimpleNamespace
from typing import Any, Mapping, Sequence

import torch

from clar_rl.storage.checkpoint import (_RESERVED_MANIFEST_KEYS, CHECKPOINT_FILES, CHECKPOINT_KIND, LATEST_NAME,
                                       STATE_NAME, CheckpointError, _decode, _read_group, _read_meta, _resolve,
                                       _step_dirname, checkpoint_digest, list_checkpoints, save_checkpoint)
from clar_rl.storage.manifest import read_manifest
from clar_rl.storage.store import ForeignFolder, owned_dir

#: The manifest entry that marks a travel checkpoint.
TRAVEL_KEY = "travel"
#: dtypes a travel checkpoint may store its trained weights in (by name, as ``--dtype`` takes them).
TRAVEL_DTYPES = {"bfloat16": torch.bfloat16, "float16": torch.float16, "float32": torch.float32}


def travel_record(path: str | os.PathLike) -> dict[str, Any] | None:
    """The ``"travel"`` manifest entry of the checkpoint at ``path`` (as ``load_checkpoint`` takes),
    or ``None`` for a full one."""
    record = read_manifest(_resolve(path)).get(TRAVEL_KEY)
    return dict(record) if isinstance(record, Mapping) else None


def _dtype(dtype: torch.dtype | str) -> torch.dtype:
    if isinstance(dtype, str) and dtype in TRAVEL_DTYPES:
        return TRAVEL_DTYPES[dtype]
    if isinstance(dtype, torch.dtype) and dtype in TRAVEL_DTYPES.values():
        return dtype
    raise ValueError(f"dtype must be one of {', '.join(TRAVEL_DTYPES)} (a name or the torch dtype); got {dtype!r}")


def _trained_names(skeleton: Mapping[str, Any], source_travel: Mapping[str, Any] | None, names: Sequence[str]) -> set[str]:
    """Model tensors the source optimizer trains (cast); the rest keep their dtype."""
    if source_travel is not None:  # a travel checkpoint again: keep what it kept
        return set(names) - set(source_travel.get("kept", []))
    opt = skeleton.get("optimizer") or {}
    listed = {n for g in opt.get("param_groups", []) if isinstance(g, Mapping) for n in g.get("param_names", []) or []}
    trained = listed & set(names)
    return trained if trained else set(names)  # an optimizer without param_names: cast every floating tensor


def _cast(state: Mapping[str, torch.Tensor], trained: set[str],
          dtype: torch.dtype) -> tuple[dict[str, torch.Tensor], set[str]]:
    """(``state`` with its floating ``trained`` tensors in ``dtype``, the names cast). Tied names share
    one tensor object (_read_group): each object is cast once, so they stay tied."""
    cast = {n for n, t in state.items() if n in trained and t.is_floating_point()}
    cache: dict[int, torch.Tensor] = {}
    return {n: cache.setdefault(id(t), t.to(dtype)) if n in cast else t for n, t in state.items()}, cast


def _is_model_state(value: Any, model: Mapping[str, torch.Tensor]) -> bool:
    """Whether an ``extra`` entry is a state dict of the model (tensors under model tensor names)."""
    return (isinstance(value, Mapping) and bool(value) and all(isinstance(v, torch.Tensor) for v in value.values())
            and set(value) <= set(model))


def export_travel_checkpoint(src: str | os.PathLike, dst_root: str | os.PathLike, *,
                             dtype: torch.dtype | str = torch.bfloat16, max_shard_bytes: int = 15_000_000) -> Path:
    """Write the travel form of the checkpoint at ``src`` into the checkpoint root ``dst_root``.

    Args:
        src: a ``step_*`` dir, checkpoint root or run dir; every file's sha256 is verified first.
        dst_root: gets ``step_XXXXXX/`` (the source's step) and ``latest``; nothing else in it is
            touched. It may not be where the source lives.
        dtype: of the trained weights (a :data:`TRAVEL_DTYPES` name or torch dtype); other tensors
            keep theirs.
        max_shard_bytes: as in :func:`save_checkpoint`.

    Returns the new step directory. Raises :class:`CheckpointError` when ``src`` is not an intact
    checkpoint or ``dst_root`` holds another checkpoint of its step (only the export of the same source
    is replaced); :class:`~clar_rl.storage.store.ForeignFolder` when ``dst_root`` holds anything else.
    """
    dtype = _dtype(dtype)
    path = _resolve(src)
    manifest, index = _read_meta(path, every=True)
    skeleton = json.loads((path / STATE_NAME).read_text())
    step = int(skeleton["step"])
    dst_root = Path(dst_root)
    existing = dst_root / _step_dirname(step)
    if existing.resolve() == path.resolve():
        raise CheckpointError(f"cannot export {path} into {dst_root}: the travel checkpoint would replace its source; "
                              "choose another destination folder")
    source = checkpoint_digest(path)
    with owned_dir(dst_root, files=CHECKPOINT_FILES, kinds=[CHECKPOINT_KIND], what="checkpoint root",
                   doing="write a travel checkpoint into it", purpose="writing a travel checkpoint into"):
        if existing.exists():
            try:
                mine = (read_manifest(existing).get(TRAVEL_KEY) or {}).get("source_sha256") == source
            except (OSError, ValueError, AttributeError):
                mine = False
            if not mine:
                raise CheckpointError(f"{existing} holds another checkpoint of step {step} (not the export of {path}): "
                                      "refusing to replace it. Export into another folder, or move it away yourself.")
        others = [p.name for p in list_checkpoints(dst_root) if p.name != existing.name]
        if others:
            warnings.warn(f"{dst_root} also holds checkpoints {others}: copy only {existing.name} and latest if the "
                          "channel is small", stacklevel=2)
        return _save_travel(path, manifest, index["groups"], skeleton, dst_root, dtype, max_shard_bytes, source)


def _save_travel(path: Path, manifest: Mapping[str, Any], groups: Mapping[str, Any], skeleton: Mapping[str, Any],
                 dst_root: Path, dtype: torch.dtype, max_shard_bytes: int, source: str) -> Path:
    state = _read_group(path, groups["model"], "cpu")
    source_travel = manifest.get(TRAVEL_KEY) if isinstance(manifest.get(TRAVEL_KEY), Mapping) else None
    trained = _trained_names(skeleton, source_travel, list(state))
    out, cast = _cast(state, trained, dtype)
    state_tensors = _read_group(path, groups["state"], "cpu") if "state" in groups else {}
    scheduler, rng = skeleton.get("scheduler"), _decode(skeleton.get("rng"), state_tensors)
    extra = _decode(skeleton.get("extra"), state_tensors)
    cast_extra = sorted(k for k, v in extra.items() if _is_model_state(v, state)) if isinstance(extra, Mapping) else []
    if cast_extra:
        extra = {k: _cast(v, trained, dtype)[0] if k in cast_extra else v for k, v in extra.items()}
    record = {"dtype": str(dtype).removeprefix("torch."), "source_step": int(skeleton["step"]), "optimizer": "dropped",
              "cast": len(cast), "kept": sorted(n for n, t in state.items() if t.is_floating_point() and n not in cast),
              "cast_extra": cast_extra, "source_code_version": manifest.get("code_version"), "source_sha256": source}
    carried = {k: v for k, v in manifest.items() if k not in _RESERVED_MANIFEST_KEYS and k != TRAVEL_KEY}
    # save_checkpoint takes objects with a state_dict(); rng None would make it store the exporter's RNG;
    # keep_last None: never prune a destination folder the caller owns
    return save_checkpoint(
        dst_root, model=SimpleNamespace(state_dict=lambda: out), step=int(skeleton["step"]),
        scheduler=None if scheduler is None else SimpleNamespace(state_dict=lambda: _decode(scheduler, state_tensors)),
        rng_state=rng if rng is not None else {}, config=manifest.get("config"), extra=extra,
        max_shard_bytes=max_shard_bytes, keep_last=None, exclude_prefixes=groups["model"].get("excluded_prefixes", []),
        seed=manifest.get("seed"), manifest_extra={**carried, TRAVEL_KEY: record})


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m clar_rl.storage.checkpoint_travel",
        description="Write the travel form of a checkpoint (pre-training or behaviour cloning): trained weights "
                    "in a small dtype, no optimizer state. Copy DST's contents to <run_dir>/checkpoints/ and "
                    "resume=true continues the run (pre-training re-warms the LR over optim.rewarmup_steps).",
    )
    parser.add_argument("src", help="checkpoint step dir, checkpoint root or run dir (its latest checkpoint)")
    parser.add_argument("dst", help="checkpoint root to write step_XXXXXX/ and latest into")
    parser.add_argument("--dtype", default="bfloat16", choices=list(TRAVEL_DTYPES), help="dtype of the trained weights")
    parser.add_argument("--max-shard-mb", type=float, default=15.0, help="cap on each shard file, in MB (10^6 bytes)")
    args = parser.parse_args(argv)
    if not args.max_shard_mb > 0:
        parser.error(f"--max-shard-mb must be > 0; got {args.max_shard_mb}")
    try:
        out = export_travel_checkpoint(args.src, args.dst, dtype=args.dtype, max_shard_bytes=int(args.max_shard_mb * 1e6))
    except (CheckpointError, ValueError, FileNotFoundError, ForeignFolder) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    files = sorted(p for p in out.iterdir() if p.is_file()) + [out.parent / LATEST_NAME]
    for p in files:
        print(f"{p.stat().st_size:>12,d}  {p}")
    total, mf = sum(p.stat().st_size for p in files), travel_record(out)
    print(f"{len(files)} files, {total / 2**20:.1f} MiB ({total:,d} bytes); weights in {mf['dtype']}, "
          f"step {mf['source_step']}, optimizer state dropped")
    return 0


if __name__ == "__main__":
    sys.exit(main())
