"""Resuming a training run: the run's config against the one its checkpoint was trained with
(:func:`check_resume_config`, on the one identity check :func:`clar_rl.storage.store.check_identity`).
"""

from __future__ import annotations

import os
from typing import Any, Iterable, Mapping

from clar_rl.storage.store import ArtifactMismatch, OlderArtifact, absent_fields, check_identity, differences

__all__ = ["ConfigMismatchError", "config_differences", "check_resume_config"]


class ConfigMismatchError(ArtifactMismatch):
    """A resumed run's config differs from the config its checkpoint was trained with."""


def config_differences(saved: Mapping[str, Any], current: Mapping[str, Any], *, ignore: Iterable[str] = ()) -> list[tuple[str, Any, Any]]:
    """``[(dotted field, saved value, current value)]`` for every leaf that differs (a field only
    one side has shows ``"<absent>"`` on the other), skipping fields equal to or under ``ignore``
    (:func:`clar_rl.storage.store.differences`)."""
    return [(d.field, d.stored, d.requested) for d in differences(saved, current, ignore=ignore)]


def check_resume_config(
    saved: Mapping[str, Any] | None,
    current: Mapping[str, Any],
    *,
    allow: Iterable[str] = (),
    ignore: Iterable[str] = (),
    never_allow: Iterable[str] = (),
    checkpoint: str | os.PathLike | None = None,
    allow_option: str = "resume_allow_changes",
    redo: str = "a fresh run in a new run_dir",
) -> list[tuple[str, Any, Any]]:
    """Refuse to resume when ``current`` differs from ``saved`` (the checkpoint's config).

    Raises :class:`ConfigMismatchError` naming every differing field with both values, unless the
    field is equal to or under an entry of ``allow`` (an explicit, recorded choice: e.g. a longer
    ``optim.total_steps``). Fields under ``never_allow`` (e.g. ``model``: the weights would not
    fit) are refused even when allowed. A saved config that lacks a field of ``current`` (not
    ignored) was written by an older clar_rl: :class:`~clar_rl.storage.store.OlderArtifact` (``redo``:
    how to re-create it). Returns the allowed differences. The one identity check:
    :func:`clar_rl.storage.store.check_identity`."""
    where = f" {checkpoint}" if checkpoint else ""
    if saved is None:
        raise ConfigMismatchError(f"cannot resume from checkpoint{where}: it records no run config to compare with")
    missing = absent_fields(saved, current, ignore=ignore)
    if missing:
        raise OlderArtifact(checkpoint or "the checkpoint", f"its run config lacks {', '.join(missing)}", redo)
    preset = [d for d in differences(saved, current, ignore=ignore) if d.field == "model.preset"]
    hints = [f"The checkpoint was trained with model preset {preset[0].stored!r}: resume with model={preset[0].stored}."] if preset else []
    accepted = check_identity(
        saved, current, ignore=ignore, allow=allow, never=never_allow, hints=hints, error=ConfigMismatchError,
        what=f"cannot resume from checkpoint{where}: this run's config (requested) differs from the one it was "
             "trained with (stored)",
        fix="Resume with the checkpoint's values (the same overrides as the first run), use a new run_dir, or "
            f"accept the change on purpose with {allow_option}=[{{fields}}].",
    )
    return [(d.field, d.stored, d.requested) for d in accepted]
