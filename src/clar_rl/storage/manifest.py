"""The ``manifest.json`` every artifact carries (kind, format version, config, code version, seed,
counts, checksums), as strict JSON (:func:`to_json`, which every JSON record clar_rl writes goes
through); and the primitives below :mod:`clar_rl.storage.store`: the one file checksum
(:func:`sha256_file`), the one temp convention (:func:`tmp_path`) and the atomic file write
(:func:`atomic_file`, :func:`atomic_write_text`)."""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import platform
import subprocess
import time
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import clar_rl

MANIFEST_NAME = "manifest.json"
TMP_PREFIX = ".tmp-"


def tmp_path(final: str | os.PathLike) -> Path:
    """Where ``final`` is written before it is renamed into place: ``.tmp-<name>-<pid>`` beside it
    (hidden, and unique per process, so two writers never share a temp)."""
    final = Path(final)
    return final.parent / f"{TMP_PREFIX}{final.name}-{os.getpid()}"


def fsync_dir(path: str | os.PathLike) -> None:
    """Make a rename inside ``path`` durable (a no-op where the platform cannot fsync a folder)."""
    with contextlib.suppress(OSError):
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


@contextmanager
def atomic_file(final: str | os.PathLike) -> Iterator[Path]:
    """Write a file atomically: yields its temp path (:func:`tmp_path`), synced and renamed over
    ``final`` when the block ends without an exception, else removed."""
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = tmp_path(final)
    try:
        yield tmp
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, final)
        fsync_dir(final.parent)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def atomic_write_text(final: str | os.PathLike, text: str) -> Path:
    """Write ``text`` to ``final`` atomically (:func:`atomic_file`); returns ``final``."""
    with atomic_file(final) as tmp:
        tmp.write_text(text)
    return Path(final)


def strict(obj: Any) -> Any:
    """``obj`` with every non-finite float (which strict JSON cannot write) replaced by ``None``."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: strict(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [strict(v) for v in obj]
    return obj


def to_json(obj: Any, **kwargs: Any) -> str:
    """``obj`` as strict JSON text (non-finite floats as ``null``; other objects by ``str``)."""
    return json.dumps(strict(obj), allow_nan=False, default=str, **kwargs)


def code_version() -> str:
    """Package version plus the git commit of the checkout, when there is one."""
    here = Path(__file__).resolve().parent

    def git(*args: str) -> str:
        return subprocess.run(["git", *args], cwd=here, capture_output=True, text=True, timeout=5).stdout.strip()

    try:
        sha, dirty = git("rev-parse", "--short", "HEAD"), git("status", "--porcelain", "--untracked-files=no")
    except (OSError, subprocess.SubprocessError):
        sha = ""
    return clar_rl.__version__ + (f"+g{sha}" + (".dirty" if dirty else "") if sha else "")


def sha256_file(path: str | os.PathLike, chunk: int = 1 << 20) -> str:
    """sha256 (hex) of a file's bytes, read in chunks: the one file checksum."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def checksums_digest(checksums: Mapping[str, str]) -> str:
    """sha256 of an artifact's content as its manifest records it (file names and their sha256)."""
    return hashlib.sha256(json.dumps(sorted(checksums.items())).encode()).hexdigest()


def write_manifest(directory: str | os.PathLike, *, kind: str, format_version: int, config: Any = None,
                   seed: int | None = None, counts: dict[str, int] | None = None, files: list[str] | None = None,
                   extra: dict[str, Any] | None = None, name: str = MANIFEST_NAME) -> Path:
    """Write ``directory/name`` atomically (:func:`atomic_file`); ``files``: paths relative to
    ``directory`` whose sha256 is recorded."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    if config is not None and not isinstance(config, (dict, list, str, int, float, bool)):
        try:  # omegaconf DictConfig
            from omegaconf import OmegaConf

            config = OmegaConf.to_container(config, resolve=True)
        except Exception:  # noqa: BLE001 - fall back to repr for anything else
            config = repr(config)
    data = {"kind": kind, "format_version": format_version, "code_version": code_version(),
            "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "host": platform.node(), "seed": seed,
            "counts": counts or {}, "config": config,
            "checksums": {f: sha256_file(directory / f) for f in (files or [])}, **(extra or {})}
    return atomic_write_text(directory / name, to_json(data, indent=2, sort_keys=True))


def read_manifest(directory: str | os.PathLike, name: str = MANIFEST_NAME) -> dict[str, Any]:
    """The manifest ``directory/name``. Raises ``FileNotFoundError`` when there is none,
    :class:`clar_rl.storage.store.CorruptArtifact` (a ``ValueError``) when it is not a JSON object."""
    from clar_rl.storage.store import CorruptArtifact

    path = Path(directory) / name
    if not path.exists():
        raise FileNotFoundError(f"no manifest at {path}")
    try:
        data = json.loads(path.read_text())
    except (ValueError, UnicodeDecodeError) as err:
        raise CorruptArtifact(f"{path}: not a readable manifest ({err}); it was damaged after it was written. "
                              "Rewrite the artifact it describes (rerun the command that made it).", path) from None
    if not isinstance(data, dict):
        raise CorruptArtifact(f"{path}: not a manifest (a JSON {type(data).__name__}, not an object)", path)
    return data
