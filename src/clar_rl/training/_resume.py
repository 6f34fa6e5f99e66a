"""Resuming a training run (the :class:`~clar_rl.training.Trainer` and behaviour cloning alike): fresh
start or continue (:func:`resume_point`), the config against its checkpoint's
(:func:`check_resume_config`), the wall clock over all its parts (:class:`RunClock`).
"""

from __future__ import annotations

import contextlib
import os
import time
from pathlib import Path
from typing import Any, Iterable, Iterator, Mapping

from clar_rl.storage.store import ArtifactMismatch, OlderArtifact, absent_fields, check_identity, differences


def resume_point(run_dir: str | os.PathLike, checkpoint: Path | None, resume: bool) -> Path | None:
    """The checkpoint a run continues from (``checkpoint``, the latest of ``run_dir``, when
    ``resume``), or None: a fresh start. A fresh start over a checkpoint is refused, never
    overwritten (``FileExistsError`` naming it)."""
    if checkpoint is not None and not resume:
        raise FileExistsError(f"{run_dir} already holds checkpoints ({checkpoint.name}): pass resume=true to continue "
                              "that run, or choose another run_dir")
    return checkpoint if resume else None


class RunClock:
    """Wall-clock seconds of a run over all its parts: :meth:`total` is the seconds since the clock
    was made plus ``before`` (what the checkpoint a resume continues from recorded); :meth:`section`
    adds a block's seconds to ``seconds[name]`` (a resume sets the carried ones)."""

    def __init__(self) -> None:
        self.start = time.perf_counter()
        self.before = 0.0
        self.seconds: dict[str, float] = {}

    def total(self) -> float:
        return self.before + time.perf_counter() - self.start

    @contextlib.contextmanager
    def section(self, name: str) -> Iterator[None]:
        t = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[name] = self.seconds.get(name, 0.0) + time.perf_counter() - t


class ConfigMismatchError(ArtifactMismatch):
    """A resumed run's config differs from the config its checkpoint was trained with."""


def check_resume_config(saved: Mapping[str, Any] | None, current: Mapping[str, Any], *, allow: Iterable[str] = (),
                        ignore: Iterable[str] = (), never_allow: Iterable[str] = (),
                        checkpoint: str | os.PathLike | None = None,
                        redo: str = "a fresh run in a new run_dir") -> list[tuple[str, Any, Any]]:
    """Refuse to resume when ``current`` differs from ``saved`` (the checkpoint's config):
    :class:`ConfigMismatchError` naming every differing field with both values, unless it is equal
    to or under an entry of ``allow`` and of none of ``never_allow``. A saved config lacking a field
    of ``current`` is :class:`~clar_rl.storage.store.OlderArtifact` (``redo``: how to re-create it).
    Returns the allowed differences (:func:`clar_rl.storage.store.check_identity`)."""
    where = f" {checkpoint}" if checkpoint else ""
    if saved is None:
        raise ConfigMismatchError(f"cannot resume from checkpoint{where}: it records no run config to compare with")
    if missing := absent_fields(saved, current, ignore=ignore):
        raise OlderArtifact(checkpoint or "the checkpoint", f"its run config lacks {', '.join(missing)}", redo)
    preset = [d for d in differences(saved, current, ignore=ignore) if d.field == "model.preset"]
    hints = [f"The checkpoint was trained with model preset {preset[0].stored!r}: resume with model={preset[0].stored}."] if preset else []
    accepted = check_identity(
        saved, current, ignore=ignore, allow=allow, never=never_allow, hints=hints, error=ConfigMismatchError,
        what=f"cannot resume from checkpoint{where}: this run's config (requested) differs from the one it was "
             "trained with (stored)",
        fix="Resume with the checkpoint's values (the same overrides as the first run), use a new run_dir, or "
            "accept the change on purpose with resume_allow_changes=[{fields}].",
    )
    return [(d.field, d.stored, d.requested) for d in accepted]
