"""A behaviour-cloning run directory: what a run is, who owns the folder, when it may be resumed.

A run's **identity** is what its checkpoints only make sense with (compared on resume and by
``recipes/eval.py expect=...``)::

    BCConfig.identity()        tasks, demo counts, encoder, head, optimiser, evaluation settings, seed
    encoder.checkpoint_sha256  (kind clar) the frozen encoder's checkpoint by content (the step its
                               path resolved to)
    eval_cameras               the cameras the evaluations render (resolved)
    backend                    the evaluation physics (resolved: cpu | warp)
    data.demos                 the demo set's identity (its manifest)
    data.episodes.<task>       sha256 of the content of the episodes the run trains on

It is recorded in every checkpoint (``extra.run_identity``) and in ``run.json`` (the run's marker:
the only kind of folder ``recipes/bc.py`` ever empties; a folder holding only ``checkpoints/`` with a
BC checkpoint, e.g. a carried travel checkpoint, is a run too). A checkpoint lacking a field this code
records is neither resumed nor evaluated (:class:`~clar_rl.storage.store.OlderArtifact`).
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import clar_rl
from clar_rl.data.demos import DEMO_KIND, MissingDemos, demo_digest, load_demo_task, read_identity
from clar_rl.stages.bc._config import BCConfig
from clar_rl.storage.checkpoint import (
    CHECKPOINT_FILES, CHECKPOINT_KIND, CheckpointError, checkpoint_digest, latest_checkpoint,
)
from clar_rl.storage.manifest import MANIFEST_NAME, read_manifest, write_manifest
from clar_rl.storage.store import (
    ArtifactMismatch, OlderArtifact, absent_fields, check_identity, check_owned_dir, clear_owned_dir, differences, flatten,
)

RUN_KIND = "clar_rl.bc.run"
RUN_RECORD = "run.json"
RUN_FORMAT_VERSION = 1
#: what ``recipes/eval.py`` writes into its ``out_dir`` (``manifest.json``, of :data:`EVAL_KIND`, first)
EVAL_KIND = "clar_rl.bc.eval"
EVAL_FILES = ("manifest.json", "eval.json", "eval.md", "rollouts/*.rrd")
#: every path a run writes (``check_owned_dir`` patterns), the evaluations (eval_<which>/) and camera
#: sweeps (camera_sweep_<which>_<camera>/) added to it and Hydra's log included
RUN_FILES = ("run.json", "config.json", "history.csv", "results.json", "results.csv", "results.md", "success.png",
             *(f"{sub}/{f}" for sub in ("checkpoints", "best", "selected") for f in CHECKPOINT_FILES), "eval_rollouts/*.rrd",
             *(f"eval_*/{f}" for f in EVAL_FILES), *(f"camera_sweep_*/camera_sweep.{x}" for x in ("csv", "md", "png")),
             "camera_sweep_*/points/*.json", *(f"camera_sweep_*/points/*/{f}" for f in EVAL_FILES), ".hydra_run/*")
#: manifest kinds found inside a run (its checkpoints, its evaluations)
RUN_MANIFEST_KINDS = (CHECKPOINT_KIND, EVAL_KIND)
#: the identity field of the frozen encoder's content
ENCODER_DIGEST = "encoder.checkpoint_sha256"
#: identity fields a resume can never change (the weights would not fit): those marked ``never``
NEVER_CHANGED = (*BCConfig.never_changed(), ENCODER_DIGEST)


class ConfigMismatch(ArtifactMismatch, CheckpointError):
    """A checkpoint was written with a config (or data) that differs from the one asked for."""


class NothingToResume(FileNotFoundError):
    """``resume=true`` for a run directory that holds no checkpoint."""


def _is_run_marker(run_dir: Path) -> bool:
    """``run_dir`` holds a run: its ``run.json``, or only ``checkpoints/`` with a behaviour-cloning
    checkpoint (a travel checkpoint copied there on a fresh machine to resume the run)."""
    if (run_dir / RUN_RECORD).exists():
        try:
            return read_manifest(run_dir, RUN_RECORD).get("kind") == RUN_KIND
        except (OSError, ValueError):
            return False
    last = latest_checkpoint(run_dir / "checkpoints")
    try:
        return last is not None and "run_identity" in (json.loads((last / "state.json").read_text()).get("extra") or {})
    except (OSError, ValueError, AttributeError):
        return False


def check_run_dir(run_dir: str | os.PathLike, demos: str | os.PathLike) -> Path | None:
    """Before a run writes ``run_dir``: its latest checkpoint (``None``: a fresh run may start).
    :class:`~clar_rl.storage.store.ForeignFolder` when it is or contains a data set (``demos``
    included) or holds, at any depth, files a run does not write (:data:`RUN_FILES`)."""
    run_dir = Path(run_dir)
    check_owned_dir(run_dir, files=RUN_FILES, kinds=RUN_MANIFEST_KINDS, what="behaviour-cloning run", keep=[demos],
                    marker=_is_run_marker, doing="write a behaviour-cloning run into it")
    return latest_checkpoint(run_dir / "checkpoints")


def clear_run_dir(run_dir: str | os.PathLike, demos: str | os.PathLike, *, dry_run: bool = False) -> None:
    """Empty a run directory (holding the run's lock), only if it passes :func:`check_run_dir`;
    ``dry_run``: only check."""
    run_dir = Path(run_dir)
    if not run_dir.exists():
        return
    check_run_dir(run_dir, demos)
    if not dry_run:
        clear_owned_dir(run_dir, files=RUN_FILES, kinds=RUN_MANIFEST_KINDS, what="behaviour-cloning run",
                        marker=_is_run_marker, keep=[demos], spare=[".hydra_run"])


def data_identity(demos: str | os.PathLike, tasks: Sequence[str], episodes: int) -> dict[str, Any]:
    """``{"demos": set identity, "episodes": {task: digest}}`` from the demo manifests; :class:`MissingDemos`
    (with the command that collects them) before anything is written."""
    root = Path(demos)
    for t in tasks:
        try:
            enough = read_manifest(root / t)["counts"]["kept"] >= episodes and (root / MANIFEST_NAME).exists()
        except (OSError, ValueError, KeyError, TypeError):
            enough = False
        if not enough:
            load_demo_task(root, t, num_episodes=episodes)  # raises MissingDemos naming the command
    if read_manifest(root).get("kind") != DEMO_KIND:
        raise MissingDemos(f"{root} is not a demo set")
    return {"demos": read_identity(root), "episodes": {t: demo_digest(root, t, episodes) for t in tasks}}


def run_identity(cfg: Any, data: dict[str, Any], backend: str, inputs: dict[str, str] | None = None) -> dict[str, Any]:
    """The run identity of ``cfg`` on ``data`` and ``backend``; ``inputs``: :func:`check_inputs` of ``cfg``."""
    clar = cfg.encoder.kind == "clar"
    digest = {ENCODER_DIGEST: checkpoint_digest((inputs or check_inputs(cfg))["encoder.checkpoint"])} if clar else {}
    return {**cfg.identity(), **digest, "eval_cameras": list(cfg.eval_cameras or data["demos"]["cameras"]),
            "backend": backend, "data": data}


def check_inputs(cfg: Any) -> dict[str, str]:
    """The files ``cfg`` reads besides its demos, found (:func:`find_recorded_path`) and checked before
    anything is written: ``{"encoder.checkpoint": the step dir it resolves to}`` (kind clar),
    ``{"text_features": path}`` (multitask); ``FileNotFoundError`` naming the field."""
    out = {}
    if cfg.encoder.kind == "clar":
        found = Path(find_recorded_path(cfg.encoder.checkpoint, "encoder.checkpoint"))
        try:  # a file, a step dir, or the latest step of a run (checkpoint_digest refuses anything else)
            step = found if found.is_file() else latest_checkpoint(found) or found
            checkpoint_digest(step)
            out["encoder.checkpoint"] = str(step)
        except (CheckpointError, OSError) as err:
            raise FileNotFoundError(f"encoder.checkpoint={cfg.encoder.checkpoint}: no pre-training checkpoint there "
                                    f"({err}). Give a recipes/pretrain.py step dir, checkpoint root or run dir, e.g. "
                                    "encoder.checkpoint=assets/checkpoints/clar_small_metaworld35/step_001002") from None
    if cfg.multitask:
        found = find_recorded_path(cfg.text_features, "text_features")
        if not Path(found).is_file():
            raise FileNotFoundError(f"text_features={cfg.text_features}: no such file (multitask=true reads the "
                                    "instructions' text features; export them with recipes/export_text_features.py)")
        out["text_features"] = str(found)
    return out


def stored_identity(checkpoint: Path, cfg_type: Any) -> dict[str, Any]:
    """The run identity a checkpoint records (``extra.run_identity``); :class:`OlderArtifact` where its
    config (of ``cfg_type``) or identity lacks a field this code writes."""
    stored = dict(read_manifest(checkpoint).get("config") or {})
    extra = json.loads((checkpoint / "state.json").read_text()).get("extra") or {}
    try:
        cfg = cfg_type.from_dict(stored)
    except (TypeError, ValueError) as err:
        raise ConfigMismatch(f"checkpoint {checkpoint} carries no readable BC config ({err})") from err
    identity = json.loads(extra.get("run_identity") or "{}")
    want = [*cfg.identity(), "eval_cameras", "backend", "data", *([ENCODER_DIGEST] if cfg.encoder.kind == "clar" else [])]
    lacks = [f"config.{n}" for n in absent_fields(stored, cfg.to_dict())]
    lacks += [f"identity {k}" for k in want if k not in identity]
    lacks += [f"identity data.{k}" for k in ("demos", "episodes") if "data" in identity and k not in identity["data"]]
    if lacks:
        raise OlderArtifact(checkpoint, f"it records no {', '.join(lacks)}",
                            "a fresh run: python recipes/bc.py run_dir=<a new dir> (the same settings)")
    return identity


def check_resume(stored: dict[str, Any], requested: dict[str, Any], *, checkpoint: Path,
                 allow: Iterable[str] = ()) -> list[Any]:
    """Refuse to resume ``checkpoint`` under a differing identity (:class:`ConfigMismatch` naming
    every field and ``resume_allow_changes``); returns the accepted differences."""
    hints, diffs = [], [d.field for d in differences(stored, requested)]
    if any(f.startswith("data.episodes.") for f in diffs):
        hints.append("data.episodes.<task> is a digest of the episodes' content: the demos differ from the ones the "
                     "run trained on (recollected with other settings, or replaced).")
    if ENCODER_DIGEST in diffs:
        hints.append("encoder.checkpoint_sha256 is the frozen encoder's content: the checkpoint at encoder.checkpoint "
                     "holds other weights than the run trained on (replaced, or a run whose latest moved on).")
    return check_identity(
        stored, requested, what=f"cannot resume from checkpoint {checkpoint}: this run (requested) differs from the "
        "one it continues (stored)", allow=allow, never=NEVER_CHANGED, hints=hints,
        fix="Resume with the run's own settings, use another run_dir, or accept the change on purpose with "
            "resume_allow_changes=[{fields}].",
        error=ConfigMismatch,
    )


def expect_check(identity: dict[str, Any], expect: dict[str, Any], where: str) -> None:
    """``recipes/eval.py expect=...``: the run must have these identity fields (dotted names)."""
    have, want = flatten(identity), flatten(expect)
    unknown = sorted(k for k in want if not any(h == k or h.startswith(k + ".") for h in have))
    if unknown:
        raise ValueError(f"unknown expect fields {unknown}; valid: {sorted(have)}")
    check_identity(identity, expect, what=f"run {where} does not match expect (stored: the run's, requested: expect)",
                   fields=list(want), error=ConfigMismatch)


PATH_FIELDS = ("encoder.checkpoint", "text_features")


def recorded_paths(cfg_dict: dict[str, Any], run_dir: Path) -> dict[str, dict[str, str]]:
    """``{field: {"absolute", "from_run"}}`` of the config's paths, as found now."""
    flat = flatten(cfg_dict)
    out = {}
    for f in PATH_FIELDS:
        v = flat.get(f)
        found = find_recorded_path(v, f) if isinstance(v, str) and v else None
        if found and Path(found).exists():
            a = os.path.abspath(found)
            out[f] = {"absolute": a, "from_run": os.path.relpath(a, os.path.abspath(run_dir))}
    return out


def find_recorded_path(value: str | None, field: str, run_dir: Path | None = None,
                       paths: dict[str, Any] | None = None) -> str | None:
    """Where ``value`` (a path of the run's config) is now: as given (absolute, or relative to
    the current directory), else relative to the run directory as recorded, else the recorded
    absolute path, else relative to the package's checkout (the shipped ``assets/``); else
    ``value`` as it is (for the caller's error)."""
    if not value or Path(value).exists():
        return value
    rec = (paths or {}).get(field, {})
    candidates = [Path(run_dir) / rec["from_run"] if rec.get("from_run") and run_dir is not None else None,
                  Path(rec["absolute"]) if rec.get("absolute") else None,
                  None if Path(value).is_absolute() else Path(clar_rl.__file__).resolve().parents[2] / value]
    return next((str(c) for c in candidates if c is not None and c.exists()), value)


def write_run_record(run_dir: Path, identity: dict[str, Any], config: dict[str, Any],
                     accepted: Sequence[Any] = (), *, fresh: bool = False) -> None:
    """``run.json``: the run's marker, identity, config and paths; ``changes``: what resumes were allowed
    to change, from and to."""
    changes = []
    if (run_dir / RUN_RECORD).exists() and not fresh:
        try:
            changes = read_manifest(run_dir, RUN_RECORD).get("changes", [])
        except (OSError, ValueError):
            pass
    changes += [{"field": d.field, "from": d.stored, "to": d.requested} for d in accepted]
    write_manifest(run_dir, kind=RUN_KIND, format_version=RUN_FORMAT_VERSION, config=config, seed=config.get("seed"),
                   name=RUN_RECORD, extra={"identity": identity, "paths": recorded_paths(config, run_dir),
                                           "changes": changes})

