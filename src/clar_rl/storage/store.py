"""The artifact store: how clar_rl writes, checks and reads what it keeps on disk (it imports only
:mod:`clar_rl.storage.manifest`).

- **atomic writes** under one temp name (:func:`atomic_dir`; a kill leaves the old artifact or
  nothing); memory-mapped data into space reserved first (:func:`write_memmap`).
- **one shard format**: ``data/`` (a tensordict memmap) and a ``manifest.json`` with the sha256 and
  size of every file (:func:`write_data_shard`), verified when read (:func:`read_memmap_dir`,
  :func:`checksum_problems`: :class:`CorruptArtifact` names the file and the command that redoes it).
- **identity**: :func:`check_identity` (:class:`ArtifactMismatch` names every differing field and the
  fix); an artifact of an older clar_rl is never read (:class:`OlderArtifact`).
- **one writer per folder** (:class:`FolderLock`), writing only into folders it owns
  (:func:`owned_dir`, :func:`check_owned_dir`); recorded names never lead outside (:func:`confined`).
- **one feature cache**: :class:`FeatureCache`, values computed once, keyed on what they depend on.
"""

from __future__ import annotations

import errno
import fcntl
import fnmatch
import hashlib
import json
import math
import os
import re
import shutil
import sys
import tempfile
import warnings
from collections.abc import Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict

from clar_rl.storage.manifest import (MANIFEST_NAME, TMP_PREFIX, fsync_dir, read_manifest, sha256_file, tmp_path,
                                     write_manifest)

LOCK_NAME = ".lock"
#: how a field that one side lacks is shown
ABSENT = "<absent>"


# errors
class ArtifactMismatch(ValueError):
    """What is stored was made with other settings than what is asked for (``differences``: the
    :class:`Difference` of every refused field)."""

    def __init__(self, message: str, differences: Sequence["Difference"] = ()):
        super().__init__(message)
        self.differences = list(differences)


class CorruptArtifact(ValueError):
    """A stored file is missing, truncated or changed since it was written (``path`` names it)."""

    def __init__(self, message: str, path: str | os.PathLike | None = None):
        super().__init__(message)
        self.path = None if path is None else Path(path)


class OlderArtifact(ValueError):
    """An artifact written by an older clar_rl (never read): ``path``, ``problem`` (what it lacks),
    ``redo`` (how to re-create it)."""

    def __init__(self, path: str | os.PathLike, problem: str, redo: str):
        super().__init__(f"{path}: written by an older clar_rl ({problem}); not read: re-create it with {redo}")
        self.path, self.problem, self.redo = Path(path), problem, redo


class FolderLocked(RuntimeError):
    """Another process is writing the folder (it holds the folder's lock)."""


class ForeignFolder(FileExistsError):
    """A folder holds things its would-be writer did not write: it is left alone."""


# atomic writes: one temp convention
def remove_stale_tmp(parent: str | os.PathLike, pattern: str = "*") -> list[Path]:
    """Remove (and return) the temps under ``parent`` of final names matching ``pattern``. Only with
    ``parent``'s :class:`FolderLock` held: a live writer's temp would be removed too."""
    removed = []
    for p in Path(parent).glob(f"{TMP_PREFIX}{pattern}"):
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p, ignore_errors=True)
        else:
            p.unlink(missing_ok=True)
        removed.append(p)
    return removed


@contextmanager
def atomic_dir(final: str | os.PathLike, *, replace: bool = False) -> Iterator[Path]:
    """Write a directory atomically: yields an empty temp directory (:func:`tmp_path`), renamed to
    ``final`` when the block ends without an exception, else removed. ``final`` must not exist unless
    ``replace``: the old one is then renamed aside just before, and deleted after."""
    final = Path(final)
    if final.exists() and not replace:
        raise FileExistsError(f"{final} already exists: refusing to replace it")
    tmp, old = tmp_path(final), tmp_path(final.parent / f"old-{final.name}")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    try:
        yield tmp
        fsync_dir(tmp)
        if replace and final.exists():
            os.rename(final, old)
        os.rename(tmp, final)  # fails (rather than replacing) if a writer made ``final`` meanwhile
        fsync_dir(final.parent)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    shutil.rmtree(old, ignore_errors=True)


def write_memmap(td: Any, folder: str | os.PathLike) -> None:
    """``td.memmap_(folder)`` (the same files), every file's blocks allocated first
    (``posix_fallocate``): a full disk is an ``OSError`` (ENOSPC) naming the file, never a SIGBUS."""
    folder = Path(folder)
    mm = td.memmap_like(folder)  # meta.json and files of the right sizes (sparse)
    for path in sorted(folder.rglob("*.memmap")):
        if not (size := os.path.getsize(path)):
            continue
        fd = os.open(path, os.O_RDWR)
        try:
            os.posix_fallocate(fd, 0, size)
        except OSError as err:
            if err.errno in (errno.ENOSPC, errno.EDQUOT):
                raise OSError(err.errno, f"no space left on the device for {path} ({size} bytes): free some space and "
                                         "run the same command again (it resumes where it stopped)") from None
            if err.errno not in (errno.EOPNOTSUPP, errno.EINVAL):  # a file system without fallocate: written as before
                raise
        finally:
            os.close(fd)
    mm.update_(td)


# one shard format, checksums
def data_files(directory: str | os.PathLike) -> list[str]:
    """Relative (posix) paths of every file under ``directory`` but its manifest and temps, sorted."""
    directory = Path(directory)
    return sorted(rel for p in directory.rglob("*") if p.is_file() and not p.name.startswith(TMP_PREFIX)
                  and (rel := p.relative_to(directory).as_posix()) != MANIFEST_NAME)


def write_data_manifest(directory: str | os.PathLike, *, extra: Mapping[str, Any] | None = None,
                        **manifest: Any) -> Path:
    """``directory``'s manifest (:func:`~clar_rl.storage.manifest.write_manifest`, ``manifest`` its
    arguments) with the sha256 (``checksums``) and size (``bytes``) of every other file in it."""
    files = data_files(directory)
    sizes = {f: os.path.getsize(Path(directory) / f) for f in files}
    return write_manifest(directory, files=files, extra={**(extra or {}), "bytes": sizes}, **manifest)


def write_data_shard(final: str | os.PathLike, td: Any, *, replace: bool = False, **manifest: Any) -> Path:
    """Write the shard ``final`` atomically (:func:`atomic_dir`): ``td`` memory-mapped into ``data/``
    (:func:`write_memmap`; nothing for ``None``), then its manifest (:func:`write_data_manifest`)."""
    with atomic_dir(final, replace=replace) as tmp:
        if td is not None:
            write_memmap(td, tmp / "data")
        write_data_manifest(tmp, **manifest)
    return Path(final)


def data_records(manifest: Mapping[str, Any]) -> dict[str, dict[str, Any]]:
    """``{file: {"sha256", "bytes"}}`` as :func:`write_data_manifest` recorded them."""
    sizes = manifest.get("bytes", {})
    return {f: {"sha256": sha, "bytes": sizes.get(f)} for f, sha in manifest.get("checksums", {}).items()}


def checksum_problems(directory: str | os.PathLike, manifest: Mapping[str, Any],
                      files: Iterable[str] | None = None) -> list[str]:
    """The one checksum check: how the files under ``directory`` (only ``files`` when given, relative
    paths) differ from the sha256 its ``manifest`` records (``<file>: missing``, ``: not in the
    manifest``, ``: sha256 mismatch``; empty: they verify), every file streamed. A name leading
    outside raises :class:`CorruptArtifact`."""
    directory, checksums = Path(directory), manifest.get("checksums", {})
    names = set(checksums) | set(data_files(directory)) if files is None else set(files)
    problems = []
    for f in sorted(names):
        path = confined(directory, f, what="the listed file")
        problem = ("not in the manifest" if f not in checksums else "missing" if not path.is_file()
                   else "sha256 mismatch" if sha256_file(path) != checksums[f] else None)
        if problem:
            problems.append(f"{f}: {problem}")
    return problems


def _corrupt(path: Path, problem: str, redo: str) -> CorruptArtifact:
    return CorruptArtifact(f"{path}: {problem}. {redo}".rstrip(), path)


def read_verified(path: str | os.PathLike, *, size: int | None = None, sha256: str | None = None,
                  redo: str = "") -> bytearray:
    """The bytes of ``path`` (read-only), after checking its size (before reading) and its sha256
    (when given); else :class:`CorruptArtifact` (the file, what is wrong, ``redo``)."""
    path = Path(path)
    try:
        st = path.stat()
    except FileNotFoundError:
        raise _corrupt(path, "the file is missing", redo) from None
    if size is not None and st.st_size != size:
        what = "truncated" if st.st_size < size else "longer than written"
        raise _corrupt(path, f"{what}: {st.st_size} bytes on disk, {size} expected", redo)
    buf = bytearray(st.st_size)
    with open(path, "rb") as f:
        n = f.readinto(buf)
    if n != st.st_size:
        raise _corrupt(path, f"read {n} of {st.st_size} bytes", redo)
    if sha256 is not None and hashlib.sha256(buf).hexdigest() != sha256:
        raise _corrupt(path, "its sha256 differs from the one recorded when it was written (changed on disk)", redo)
    return buf


def _torch_dtype(name: str) -> torch.dtype:
    dtype = getattr(torch, str(name).removeprefix("torch."), None)
    if not isinstance(dtype, torch.dtype):
        raise ValueError(f"unknown dtype {name!r}")
    return dtype


def read_memmap_dir(directory: str | os.PathLike, *, records: Mapping[str, Mapping[str, Any]] | None = None,
                    prefix: str = "", redo: str = "") -> tuple[Any, dict[str, str]]:
    """Read a ``TensorDict.memmap_`` directory into memory, every file read-only and checked first
    (``TensorDict.load_memmap`` maps read-write and grows a short file with zeros): its size against
    ``meta.json``'s shape and dtype (and ``records``), its sha256 against ``records`` when given
    (``{prefix + name: {"sha256", "bytes"}}``).

    Returns ``(tensordict, {relative path: sha256})`` of the files read; raises
    :class:`CorruptArtifact` (names the file and ``redo``).
    """
    directory, records = Path(directory), records or {}
    meta_path = directory / "meta.json"
    digests: dict[str, str] = {}

    def read(name: str, size: int | None = None) -> bytearray:
        r = records.get(prefix + name, {})
        if size is not None and r.get("bytes") not in (None, size):
            raise _corrupt(meta_path, f"entry {name.removesuffix('.memmap')!r} describes {size} bytes, {r['bytes']} "
                                      "were written", redo)
        buf = read_verified(directory / name, size=r.get("bytes") if size is None else size, sha256=r.get("sha256"),
                            redo=redo)
        digests[prefix + name] = r.get("sha256") or hashlib.sha256(buf).hexdigest()
        return buf

    raw = read("meta.json")
    try:
        meta = json.loads(bytes(raw).decode())
        batch = [int(s) for s in meta["shape"]]
    except (ValueError, KeyError, TypeError, UnicodeDecodeError) as err:
        raise _corrupt(meta_path, f"not a readable tensordict memmap description ({err})", redo) from None
    tensors = {}
    for key, leaf in meta.items():
        if not isinstance(leaf, dict) or "dtype" not in leaf:
            continue
        try:
            dtype = _torch_dtype(leaf["dtype"])
            shape = [int(s) for s in leaf["shape"]]
        except (ValueError, KeyError, TypeError) as err:
            raise _corrupt(meta_path, f"entry {key!r} is not readable ({err})", redo) from None
        expected = math.prod(shape) * torch.empty((), dtype=dtype).element_size()
        buf = read(f"{key}.memmap", expected)
        t = torch.frombuffer(buf, dtype=dtype) if expected else torch.empty(0, dtype=dtype)
        tensors[key] = t.reshape(shape)
    missing = sorted(set(records) - set(digests) - {prefix + MANIFEST_NAME})
    missing = [m for m in missing if m.startswith(prefix) and "/" not in m[len(prefix):]]
    if missing:
        raise _corrupt(directory, f"files recorded when it was written are not described by meta.json: {missing}", redo)
    try:
        td = TensorDict(tensors, batch_size=batch)
    except RuntimeError as err:
        raise _corrupt(meta_path, f"shapes do not fit the batch {batch} ({err})", redo) from None
    return td, digests


# identity: one check
@dataclass(frozen=True)
class Difference:
    """One field that differs: its dotted name and both values (:data:`ABSENT` where missing)."""

    field: str
    stored: Any
    requested: Any


def flatten(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """``{"a": {"b": 1}, "c": (2,)} -> {"a.b": 1, "c": [2]}`` (an empty nested mapping stays a leaf)."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        name = f"{prefix}{k}"
        if isinstance(v, Mapping) and v:
            out.update(flatten(v, name + "."))
        else:
            out[name] = list(v) if isinstance(v, tuple) else (dict(v) if isinstance(v, Mapping) else v)
    return out


def _under(name: str, prefixes: Iterable[str]) -> bool:
    return any(name == p or name.startswith(p + ".") for p in prefixes)


def differences(stored: Mapping[str, Any], requested: Mapping[str, Any], *, fields: Iterable[str] | None = None,
                ignore: Iterable[str] = ()) -> list[Difference]:
    """Every leaf (dotted names) that differs between ``stored`` and ``requested``: only under
    ``fields`` when given (dotted names or prefixes), none under ``ignore``."""
    a, b = flatten(stored), flatten(requested)
    fields, ignore = None if fields is None else tuple(fields), tuple(ignore)
    names = [n for n in sorted(set(a) | set(b)) if (fields is None or _under(n, fields)) and not _under(n, ignore)]
    return [Difference(n, a.get(n, ABSENT), b.get(n, ABSENT)) for n in names if a.get(n, ABSENT) != b.get(n, ABSENT)]


def absent_fields(stored: Mapping[str, Any], requested: Mapping[str, Any], *, ignore: Iterable[str] = ()) -> list[str]:
    """The fields of ``requested`` that ``stored`` lacks entirely (dotted names, the shallowest absent
    one: ``data.stream``, not its leaves): neither the field, nor a value above it (a ``None`` where a
    mapping is asked for), nor leaves under it; ``ignore``: skipped. Such a ``stored`` was written by
    an older clar_rl (:class:`OlderArtifact`)."""
    have, ignore = flatten(stored), tuple(ignore)
    out: set[str] = set()
    for name in flatten(requested):
        parts = name.split(".")
        prefixes = [".".join(parts[:i]) for i in range(1, len(parts) + 1)]
        if _under(name, ignore) or any(p in have for p in prefixes[:-1]):
            continue
        missing = next((p for p in prefixes if not any(_under(h, [p]) for h in have)), None)
        if missing is not None:
            out.add(missing)
    return sorted(out)


def check_identity(stored: Mapping[str, Any], requested: Mapping[str, Any], *, what: str, fix: str = "",
                   allow: Iterable[str] = (), never: Iterable[str] = (), fields: Iterable[str] | None = None,
                   ignore: Iterable[str] = (), hints: Sequence[str] = (),
                   error: type[ArtifactMismatch] = ArtifactMismatch) -> list[Difference]:
    """Refuse ``requested`` when it differs from ``stored`` (:func:`differences`), naming every field.

    A differing field under ``allow`` (a deliberate change, e.g. ``resume_allow_changes=[epochs]``) is
    accepted unless it is under ``never``. Returns the accepted differences; raises ``error`` for the
    others, as ``<what>:`` then ``  <field>: stored <v>, requested <v>`` lines, then ``hints``, ``fix``
    (its ``{fields}``: the refused fields that could be allowed) and, when a field under ``never`` is
    refused, a sentence saying those cannot be changed.
    """
    allow, never = tuple(allow), tuple(never)
    diffs = differences(stored, requested, fields=fields, ignore=ignore)
    refused = [d for d in diffs if not _under(d.field, allow) or _under(d.field, never)]
    if not refused:
        return diffs
    lines = "".join(f"\n  {d.field}: stored {d.stored!r}, requested {d.requested!r}" for d in refused)
    advice = list(hints)
    allowable = [d.field for d in refused if not _under(d.field, never)]
    if allowable and fix:
        advice.append(fix.format(fields=",".join(allowable)))
    if len(allowable) < len(refused):
        advice.append(f"Fields under {list(never)} cannot be changed (the stored weights would not fit).")
    raise error(f"{what}:{lines}\n{' '.join(advice)}".rstrip(), refused)


# one writer per folder
_HELD: dict[str, list[Any]] = {}  # realpath -> [fd, depth]: re-entrant within a process


class FolderLock:
    """Exclusive lock of a folder (created) for a ``with`` block: ``fcntl.flock`` on ``<folder>/.lock``.
    Re-entrant within one process; a second process gets :class:`FolderLocked` at once, naming the
    holder. The kernel releases it when its process dies; the lock file stays (removing it would
    race with a new writer)."""

    def __init__(self, folder: str | os.PathLike, *, purpose: str = "writing"):
        self.folder, self.purpose = Path(folder), purpose
        self._key: str | None = None

    def __enter__(self) -> "FolderLock":
        self.folder.mkdir(parents=True, exist_ok=True)
        self._key = key = os.path.realpath(self.folder)
        if key in _HELD:
            _HELD[key][1] += 1
            return self
        path = self.folder / LOCK_NAME
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as err:
            try:
                holder = os.pread(fd, 4096, 0).decode(errors="replace").strip()
            except OSError:
                holder = ""
            os.close(fd)
            if err.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise
            raise FolderLocked(f"{self.folder} is locked by another process ({holder or 'holder unknown'}; lock file "
                               f"{path}): only one process may be {self.purpose} it at a time. Wait for that process to "
                               "finish, or use another folder.") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"pid {os.getpid()}: {' '.join(sys.argv)[:300]}\n".encode(), 0)
        _HELD[key] = [fd, 1]
        return self

    def __exit__(self, *exc: Any) -> None:
        entry = _HELD.get(self._key or "")
        if entry is not None:
            entry[1] -= 1
            if entry[1] == 0:
                del _HELD[self._key]
                fcntl.flock(entry[0], fcntl.LOCK_UN)
                os.close(entry[0])
        self._key = None


# owned folders
def confined(base: str | os.PathLike, rel: str, *, what: str = "a file") -> Path:
    """``base / rel`` when ``rel`` (a name an artifact records) is a relative path that stays inside
    ``base``; else :class:`CorruptArtifact` naming it (``../x``, ``/etc/x``, a link out)."""
    base, p = Path(base), Path(str(rel))
    inside = (bool(str(rel)) and not p.is_absolute() and ".." not in p.parts
              and Path(os.path.realpath(base / p)).is_relative_to(os.path.realpath(base)))
    if not inside:
        raise CorruptArtifact(f"{base}: {what} {str(rel)!r} lies outside it (a name recorded in an artifact must be "
                              "a path inside it): refusing to follow it", base)
    return base / p


def _kind_of(path: Path) -> str:
    try:
        return str(read_manifest(path.parent, path.name).get("kind"))
    except (OSError, ValueError):
        return "<unreadable>"


def _walk_files(folder: Path) -> Iterator[Path]:
    """Every file (and link, never followed) under ``folder``, temps and locks left out."""
    for root, dirs, files in os.walk(folder):
        here = Path(root)
        dirs[:] = [d for d in dirs if not d.startswith(TMP_PREFIX)]
        yield from (here / d for d in dirs if (here / d).is_symlink())
        dirs[:] = [d for d in dirs if not (here / d).is_symlink()]
        # temps, and the locks of writers inside (an evaluation)
        yield from (here / f for f in files if not f.startswith(TMP_PREFIX) and f != LOCK_NAME)


def check_owned_dir(folder: str | os.PathLike, *, files: Iterable[str], kinds: Iterable[str], what: str,
                    marker: str | Any = None, keep: Iterable[str | os.PathLike] = (),
                    doing: str = "write into it") -> bool:
    """Whether ``folder`` holds any file (its lock and temps aside), after checking that all it
    holds, at any depth, is what a ``what`` writes; else :class:`ForeignFolder` naming what is not.
    The one ownership check of every writer.

    Args:
        files: ``fnmatch`` patterns (``*`` also matches ``/``) of the relative paths the writer makes.
        kinds: the ``manifest.json`` kinds it writes; a readable manifest of another kind anywhere
            inside makes the folder foreign (an unreadable one is its own damaged file).
        marker: a file name (a manifest of one of ``kinds``) or ``marker(folder) -> bool`` that a
            folder holding visible files must have (hidden ones, e.g. ``.hydra_run/``, need none).
        keep: paths that must survive: ``folder`` being or containing one is foreign.
        doing: for the message (``refusing to <doing>``).
    """
    folder = Path(folder)
    if not folder.exists():
        return False
    if not folder.is_dir():
        raise ForeignFolder(f"{folder} is a file, not a folder: refusing to {doing}. Choose another folder.")
    kinds = set(kinds)
    real = Path(os.path.realpath(folder))
    inside = [Path(k) for k in keep if Path(os.path.realpath(k)) == real or real in Path(os.path.realpath(k)).parents]
    held = sorted(p.relative_to(folder).as_posix() for p in _walk_files(folder))
    if not held and not inside:
        return False  # nothing but empty folders
    links = {h for h in held if (folder / h).is_symlink()}
    owned = re.compile("|".join(f"(?:{fnmatch.translate(pat)})" for pat in files) or "(?!)")
    foreign = [h for h in held if h in links or not owned.match(h)]
    data = {h: k for h in held if h not in links and (folder / h).name == MANIFEST_NAME
            and (k := _kind_of(folder / h)) not in kinds and k != "<unreadable>"}
    # hidden files (a recipe's log) need no marker
    unmarked = marker is not None and any(not h.startswith(".") for h in held) and not (
        marker(folder) if callable(marker) else (folder / marker).is_file() and _kind_of(folder / marker) in kinds)
    if not (inside or foreign or data or unmarked):
        return True
    parts = []
    if inside:
        parts.append(f"it is or contains {', '.join(map(str, inside))}")
    if data:
        parts.append("it holds other artifacts, e.g. a data set (" + ", ".join(f"{p}: {k}" for p, k in sorted(data.items())[:4])
                     + ")")
    if unmarked:
        top = sorted({h.split("/", 1)[0] for h in held})
        name = marker if isinstance(marker, str) else "its record"
        parts.append(f"it is not empty ({', '.join(top[:5])}{', ...' if len(top) > 5 else ''}) and holds no {what} "
                     f"({name})")
    foreign = [f for f in foreign if f not in data]
    if foreign and not unmarked:
        parts.append(f"it holds files a {what} does not write ({', '.join(foreign[:6])}"
                     f"{', ...' if len(foreign) > 6 else ''})")
    raise ForeignFolder(f"{folder}: refusing to {doing}: " + "; ".join(parts) + ". Choose another folder, or move "
                        "those files away yourself.")


def clear_owned_dir(folder: str | os.PathLike, *, spare: Iterable[str] = (), **check: Any) -> None:
    """Empty ``folder`` only if all it holds is its writer's (:func:`check_owned_dir`, same arguments),
    else :class:`ForeignFolder` and nothing is deleted. The folder and its lock stay (call it with
    the lock held); ``spare``: top-level names left as they are."""
    folder = Path(folder)
    if not check_owned_dir(folder, **{"doing": "delete it", **check}):
        return
    spare = {LOCK_NAME, *spare}
    for p in folder.iterdir():
        if p.name in spare:
            continue
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        else:
            p.unlink()


@contextmanager
def owned_dir(folder: str | os.PathLike, *, purpose: str, **check: Any) -> Iterator[Path]:
    """The folder a writer writes for a ``with`` block: checked (:func:`check_owned_dir`, same
    arguments) before anything is created, locked (:class:`FolderLock`), checked again."""
    folder = Path(folder)
    check_owned_dir(folder, **check)
    with FolderLock(folder, purpose=purpose):
        check_owned_dir(folder, **check)
        yield folder


# one feature cache
def identity_key(identity: Mapping[str, Any]) -> str:
    """Short stable hash (16 hex digits) of an identity dict (keys sorted, JSON)."""
    return hashlib.sha256(json.dumps(dict(identity), sort_keys=True, default=str).encode()).hexdigest()[:16]


class FeatureCache:
    """Values computed once and kept on disk, keyed on everything they depend on.

    Entry ``<root>/<prefix><key>/`` (``key``: :func:`identity_key` of the identity and
    ``format_version``): ``data/``, a ``TensorDict.memmap_`` directory, and ``manifest.json`` (kind,
    identity, sha256 and size of every file), written atomically (:func:`atomic_dir`) and verified
    whenever read; an entry that does not verify, or that ``check`` refuses, is recomputed with a
    ``RuntimeWarning``. Where ``root`` cannot be written the values are computed every time.

        cache = FeatureCache(demos / "reach" / "features", kind="clar_rl.bc_features")
        td = cache.get(identity, lambda d: TensorDict({"feature": f()}, [M]).memmap_(d))
    """

    def __init__(self, root: str | os.PathLike, *, kind: str, prefix: str = "", format_version: int = 1):
        self.root, self.kind, self.prefix, self.format_version = Path(root), kind, prefix, int(format_version)

    def key(self, identity: Mapping[str, Any]) -> str:
        return identity_key({**identity, "format_version": self.format_version})

    def entry(self, identity: Mapping[str, Any]) -> Path:
        """The entry folder of ``identity`` (whether or not it exists)."""
        return self.root / f"{self.prefix}{self.key(identity)}"

    def load(self, identity: Mapping[str, Any], *, check: Any = None, mmap: bool = False) -> Any:
        """The stored values of ``identity`` (a TensorDict); ``None`` when there are none, or (with a
        warning) when they do not verify or ``check(values)`` raises. ``mmap``: memory-map the
        verified files instead of reading them into memory."""
        entry = self.entry(identity)
        if not (entry / MANIFEST_NAME).exists():
            return None
        try:
            m = read_manifest(entry)
            if m.get("kind") != self.kind or m.get("key") != self.key(identity):
                raise CorruptArtifact(f"{entry}: holds {m.get('kind')!r} key {m.get('key')!r}, not this entry", entry)
            if mmap:
                if problems := checksum_problems(entry, m):
                    raise _corrupt(entry, f"differs from the files recorded when it was written: {problems}", "")
                values = TensorDict.load_memmap(entry / "data")
            else:
                values, _ = read_memmap_dir(entry / "data", records=data_records(m), prefix="data/")
            if check is not None:
                check(values)
            return values
        except Exception as err:  # noqa: BLE001 - a bad cache of any kind is recomputed, never trusted
            warnings.warn(f"feature cache {entry} is unusable ({type(err).__name__}: {err}); recomputing it",
                          RuntimeWarning, stacklevel=3)
            return None

    def get(self, identity: Mapping[str, Any], compute: Any, *, check: Any = None, mmap: bool = False,
            config: Any = None, force: bool = False) -> Any:
        """The values of ``identity``: loaded (:meth:`load`) or computed and stored.

        ``compute(folder)`` writes them into the empty ``folder`` as a tensordict memmap and may
        return counts for the manifest; ``config``: recorded in the manifest; ``force``: recompute
        even when a valid entry exists."""
        if not force and (found := self.load(identity, check=check, mmap=mmap)) is not None:
            return found
        entry = self.entry(identity)
        try:
            self.root.mkdir(parents=True, exist_ok=True)
            writable = os.access(self.root, os.W_OK)
        except OSError:
            writable = False
        if not writable:  # a read-only data set: compute into a temp folder, every time
            with tempfile.TemporaryDirectory() as d:
                compute(Path(d) / "data")
                return read_memmap_dir(Path(d) / "data")[0]
        if entry.exists():  # unusable (warned) or forced: replaced whole
            shutil.rmtree(entry)
        try:
            with atomic_dir(entry) as tmp:
                counts = compute(tmp / "data")
                write_data_manifest(tmp, kind=self.kind, format_version=self.format_version, config=config,
                                    counts=dict(counts or {}),
                                    extra={"key": self.key(identity), "identity": dict(identity)})
        except OSError:
            if not (entry / MANIFEST_NAME).exists():
                raise
            # another process stored the same entry meanwhile (the rename found it): read theirs
        values = self.load(identity, check=check, mmap=mmap)
        if values is None:
            raise CorruptArtifact(f"{entry}: the feature cache just written does not read back", entry)
        return values
