"""The on-disk format of pre-training data sets: shard names, the resumable writer and the reader.

Written by the MetaWorld builder (:mod:`clar_rl.data._pretrain`) and the RH20T converter
(:mod:`clar_rl.data.rh20t`) alike. Sample format (``docs/CONTRACTS.md``, "Pre-training samples"), one
row of a shard::

    point_cloud            (N, 3)        float32  world metres: the fused cloud of ALL V views, cropped
                                                  to the task's workspace box, FPS to N points
    point_cloud_colors     (N, 3)        float32  rgb in [0, 1] of those points
    point_cloud_num_valid  ()            int64    min(cropped points, N): < N means repeated points
    views/rgb              (V, H, W, 3)  uint8
    views/depth            (V, H, W)     float32  metres along the camera axis, 0 = miss
    views/intrinsics       (V, 3, 3)     float32  pinhole K (u right, v down, pixel centres at +0.5)
    views/extrinsics       (V, 4, 4)     float32  camera-to-world, MuJoCo camera frame (-z forward, +y up)
    task_id                ()            int64    index into the manifest's task list

On disk::

    out_dir/
      manifest.json        kind, format_version, config, code version, seed, counts, tasks
                           [{name, descriptions}], layout, shards [{name, samples, first_sample,
                           manifest_sha256, content_sha256}], complete
      shard_00000/         the store's one shard format, as demo shards have it:
        data/              a tensordict memmap (``TensorDict.load_memmap``)
        manifest.json      sha256 and size of every file
      shard_00001/ ...

A shard is written atomically (:func:`clar_rl.storage.store.write_data_shard`): a ``shard_*``
directory is complete or was damaged afterwards (which its manifest detects). A set of an older
``format_version`` (1: the memmap beside the shard's manifest) is refused, never read.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shutil
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

from clar_rl.core import keys
from clar_rl.data._pretrain_config import BuildSummary, PretrainDataConfig
from clar_rl.storage.manifest import MANIFEST_NAME, checksums_digest, read_manifest, sha256_file, write_manifest
from clar_rl.storage.store import (OlderArtifact, absent_fields, check_identity, checksum_problems, owned_dir,
                                   remove_stale_tmp, write_data_shard)

FORMAT_VERSION = 2
DATASET_KIND = "clar_pretrain_dataset"
SHARD_KIND = "clar_pretrain_shard"
_SHARD_PREFIX = "shard_"
#: every path of a pre-training data set (``clar_rl.storage.store.check_owned_dir`` patterns), Hydra's log included
PRETRAIN_SET_FILES = ("manifest.json", "shard_*/*", ".hydra_run/*")
#: what the top manifest records of every shard (:meth:`ShardedDatasetWriter._record`)
_SHARD_RECORD = ("index", "name", "samples", "first_sample", "manifest_sha256", "content_sha256")


def shard_name(index: int) -> str:
    """Directory name of shard ``index`` (``shard_00000``)."""
    return f"{_SHARD_PREFIX}{index:05d}"


def _dir_bytes(directory: Path) -> int:
    return sum(p.stat().st_size for p in directory.rglob("*") if p.is_file())


class ShardedDatasetWriter:
    """Resumable writer of a sharded pre-training data set (format in the module docstring).

    Args:
        out_dir: data set directory (created).
        config: JSON-ready dict that defines the content; a directory holding another config raises.
        seed: recorded in the manifests.
        tasks: ``[{"name": str, "descriptions": [str, ...]}, ...]`` (``task_id`` indexes this list).
        num_samples, shard_size: layout; shard ``k`` holds samples ``[k * shard_size, ...)``.
        layout: extra JSON-ready description of how samples map to the source (stored as is).

    Use :meth:`build`, or :meth:`open` (checks and cleans the directory), :meth:`write_shard` for each
    of :meth:`missing` and :meth:`finalize`.
    """

    def __init__(self, out_dir: str | os.PathLike, *, config: Mapping[str, Any], seed: int | None,
                 tasks: Sequence[Mapping[str, Any]], num_samples: int, shard_size: int,
                 layout: Mapping[str, Any] | None = None) -> None:
        self.out_dir, self.config, self.seed = Path(out_dir), json.loads(json.dumps(config)), seed
        self.tasks = [{"name": str(t["name"]), "descriptions": [str(d) for d in t.get("descriptions", [])]} for t in tasks]
        self.num_samples, self.shard_size = int(num_samples), int(shard_size)
        self.num_shards = math.ceil(self.num_samples / self.shard_size)
        self.layout = dict(layout or {})
        self._records: dict[int, dict[str, Any]] = {}

    def shard_range(self, index: int) -> tuple[int, int]:
        start = index * self.shard_size
        return start, min(start + self.shard_size, self.num_samples)

    # ------------------------------------------------------------------ open / resume
    def open(self) -> None:
        """Check the directory (and start :meth:`build`'s clock): refuse another format or config, drop
        partial tmp shards and shards that do not verify against their manifests; rewrite the top
        manifest. A data set that holds no shard yet holds nothing to protect: its config is replaced
        by this one, so it never refuses the corrected command. Whether the folder is a data set's at
        all is :meth:`build`'s check (:func:`~clar_rl.storage.store.owned_dir`).
        """
        self._t0 = time.perf_counter()
        self.out_dir.mkdir(parents=True, exist_ok=True)
        built = any(p.is_dir() for p in self.out_dir.glob(f"{_SHARD_PREFIX}*"))
        old = read_manifest(self.out_dir) if (self.out_dir / MANIFEST_NAME).exists() else None
        if old is not None and built:
            if old.get("format_version") != FORMAT_VERSION:
                raise ValueError(f"{self.out_dir} holds format_version {old.get('format_version')}, this code writes "
                                 f"{FORMAT_VERSION}: use another out_dir")
            stored = old.get("config") or {}
            missing = absent_fields(stored, self.config)
            if missing:
                raise OlderArtifact(self.out_dir / MANIFEST_NAME, f"its config lacks {', '.join(missing)}",
                                    "another out_dir, or delete this one to rebuild")
            check_identity(stored, self.config, fix="Use another out_dir, or delete this one to rebuild.",
                           what=f"{self.out_dir} already holds a data set built with another config (stored)")
        remove_stale_tmp(self.out_dir)  # shards (and manifests) whose writing was interrupted
        self._records = {}
        for index in range(self.num_shards):
            directory = self.out_dir / shard_name(index)
            if not directory.exists():
                continue
            manifest = self._verified_manifest(index)
            if manifest is None:  # damaged after it was written: rebuild it
                shutil.rmtree(directory)
            else:
                self._records[index] = self._record(index, directory, manifest)
        self.finalize()

    def _verified_manifest(self, index: int) -> dict[str, Any] | None:
        """The shard's manifest if the shard is complete and matches its checksums, else None."""
        directory = self.out_dir / shard_name(index)
        if not directory.is_dir():
            return None
        try:
            manifest = read_manifest(directory)
        except (FileNotFoundError, ValueError):  # missing or unreadable: damaged
            return None
        start, stop = self.shard_range(index)
        ok = (manifest.get("kind") == SHARD_KIND and manifest.get("counts", {}).get("samples") == stop - start
              and manifest.get("shard_index") == index and manifest.get("first_sample") == start)
        return manifest if ok and not checksum_problems(directory, manifest) else None

    def missing(self) -> list[int]:
        """Indices of the shards still to write."""
        return [i for i in range(self.num_shards) if i not in self._records]

    # ------------------------------------------------------------------ writing
    def build(self, make: Callable[[int, Any], tuple[TensorDictBase, Mapping[str, Any]]], *, desc: str,
              progress: bool = True, max_shards: int | None = None,
              on_shard: Callable[[int, Path], None] | None = None, backend: str = "") -> BuildSummary:
        """With the folder checked to hold a data set or nothing (``ForeignFolder`` else) and locked
        (``FolderLocked`` while another build writes it), :meth:`open` it, then write ``make(index,
        pbar) -> (samples, extra)`` as each missing shard (the first ``max_shards`` of them), calling
        ``on_shard(index, path)`` after each, and :meth:`finalize`; returns the :class:`BuildSummary`
        (``backend``: recorded in it)."""
        from tqdm.auto import tqdm

        with owned_dir(self.out_dir, files=PRETRAIN_SET_FILES, kinds=[DATASET_KIND, SHARD_KIND], marker=MANIFEST_NAME,
                       what="pre-training data set", doing="build a data set into it",
                       purpose="building a pre-training data set in"):
            self.open()
            todo = self.missing()
            skipped = self.num_shards - len(todo)
            todo = todo if max_shards is None else todo[:max_shards]
            done = self.num_samples - sum(self.shard_range(i)[1] - self.shard_range(i)[0] for i in todo)
            built = 0
            with tqdm(total=self.num_samples, initial=done, disable=not progress, unit="sample", desc=desc) as pbar:
                for index in todo:
                    samples, extra = make(index, pbar)
                    path = self.write_shard(index, samples, extra)
                    built += samples.batch_size[0]
                    if on_shard is not None:
                        on_shard(index, path)
            complete = self.finalize()
            return BuildSummary(out_dir=self.out_dir, samples=self.num_samples, shards=self.num_shards,
                                shards_built=len(todo), shards_skipped=skipped, bytes=_dir_bytes(self.out_dir),
                                seconds=time.perf_counter() - self._t0, complete=complete, built_samples=built,
                                backend=backend)

    def write_shard(self, index: int, samples: TensorDictBase, extra: Mapping[str, Any] | None = None) -> Path:
        """Write ``samples`` (batch ``[n]``, CPU) as shard ``index`` (:func:`write_data_shard`, over a
        shard of that index, if any)."""
        start, stop = self.shard_range(index)
        if samples.batch_size != torch.Size([stop - start]):
            raise ValueError(f"shard {index} needs {stop - start} samples, got batch {tuple(samples.batch_size)}")
        final = self.out_dir / shard_name(index)
        write_data_shard(final, samples, replace=True, kind=SHARD_KIND, format_version=FORMAT_VERSION, seed=self.seed,
                         counts={"samples": stop - start},
                         extra={"shard_index": index, "first_sample": start, **dict(extra or {})})
        self._records[index] = self._record(index, final, read_manifest(final))
        self.finalize()
        return final

    def _record(self, index: int, directory: Path, manifest: Mapping[str, Any]) -> dict[str, Any]:
        start, stop = self.shard_range(index)
        return {"index": index, "name": shard_name(index), "samples": stop - start, "first_sample": start,
                "manifest_sha256": sha256_file(directory / MANIFEST_NAME),
                "content_sha256": checksums_digest(manifest.get("checksums", {}))}

    def finalize(self) -> bool:
        """Rewrite the top manifest; return True when every shard is complete."""
        complete = not self.missing()
        write_manifest(
            self.out_dir, kind=DATASET_KIND, format_version=FORMAT_VERSION, config=self.config, seed=self.seed,
            counts={"samples": self.num_samples, "shards": self.num_shards, "tasks": len(self.tasks),
                    "shards_complete": len(self._records)},
            extra={"complete": complete, "tasks": self.tasks, "layout": {"shard_size": self.shard_size, **self.layout},
                   "shards": [self._records[i] for i in sorted(self._records)]},
        )
        return complete


class PretrainDataset:
    """Read a data set written by :func:`build_pretrain_dataset` or :mod:`clar_rl.data.rh20t`, every
    shard a memory-mapped tensordict (nothing is read until indexed); ``allow_incomplete``: open an
    unfinished build (its complete shards). ``ds[i]`` -> batch ``()``; ``ds[idx]`` (1-D tensor, list or
    slice) -> batch ``(len(idx),)`` in that order, in RAM. With a DataLoader (batched reads,
    ``__getitems__``): ``collate_fn=PretrainDataset.collate``; with torchrl: :meth:`replay_buffer`.
    """

    def __init__(self, root: str | os.PathLike, *, allow_incomplete: bool = False) -> None:
        self.root = Path(root)
        self.manifest = read_manifest(self.root)
        if self.manifest.get("kind") != DATASET_KIND:
            raise ValueError(f"{self.root} holds a {self.manifest.get('kind')!r}, not a {DATASET_KIND!r}")
        if self.manifest.get("format_version") != FORMAT_VERSION:
            raise ValueError(f"{self.root}: format_version {self.manifest.get('format_version')} is not {FORMAT_VERSION}")
        if not self.manifest.get("complete") and not allow_incomplete:
            counts = self.manifest.get("counts", {})
            raise ValueError(f"{self.root} is an incomplete build ({counts.get('shards_complete')} of {counts['shards']} "
                             "shards): resume the build, or pass allow_incomplete=True")
        self._records = sorted(self.manifest.get("shards", []), key=lambda r: r["index"])
        lacks = sorted({k for r in self._records for k in _SHARD_RECORD if k not in r})
        if self.layout.get("source") == "metaworld":
            lacks += [f"config.{f.name}" for f in dataclasses.fields(PretrainDataConfig) if f.name not in self.config]
        if lacks:
            raise OlderArtifact(self.root / MANIFEST_NAME, f"its manifest lacks {', '.join(lacks)}",
                                "python recipes/build_pretrain_data.py out_dir=<a new dir> (or delete this one)")
        self._shards = [TensorDict.load_memmap(self.root / r["name"] / "data") for r in self._records]
        sizes = [s.batch_size[0] for s in self._shards]
        for r, n in zip(self._records, sizes):
            if n != r["samples"]:
                raise ValueError(f"{self.root / r['name']} has {n} samples, the manifest says {r['samples']}")
        self._offsets = torch.tensor([0] + list(np.cumsum(sizes)), dtype=torch.int64)

    # ------------------------------------------------------------------ metadata
    @property
    def tasks(self) -> list[str]:
        """Task names; ``task_id`` indexes this list."""
        return [t["name"] for t in self.manifest["tasks"]]

    def descriptions(self, task_id: int) -> list[str]:
        """Natural-language descriptions of task ``task_id``."""
        return list(self.manifest["tasks"][int(task_id)]["descriptions"])

    @property
    def config(self) -> dict[str, Any]:
        return self.manifest.get("config") or {}

    @property
    def layout(self) -> dict[str, Any]:
        return self.manifest.get("layout") or {}

    @property
    def num_views(self) -> int:
        return int(self._shards[0][keys.VIEWS, keys.DEPTH].shape[1]) if self._shards else 0

    def provenance(self, index: int) -> dict[str, Any]:
        """Where sample ``index`` came from: ``{task, episode, step}`` (MetaWorld) or ``{scene,
        timestamp}`` (RH20T)."""
        if self.layout.get("source") == "metaworld":
            cfg = PretrainDataConfig.from_dict(self.config, complete=True)
            t, e, f = cfg.locate(self._global_index(index))
            return {"task": cfg.tasks[t], "episode": e, "step": f * cfg.frame_stride}
        shard, local = self._locate(torch.tensor([index]))
        samples = read_manifest(self.root / self._records[int(shard[0])]["name"]).get("samples")
        return dict(samples[int(local[0])]) if samples else {}

    # ------------------------------------------------------------------ indexing
    def __len__(self) -> int:
        return int(self._offsets[-1])

    @property
    def batch_size(self) -> torch.Size:
        return torch.Size([len(self)])

    def _global_index(self, index: int) -> int:
        # samples of an incomplete build are numbered by their shard's first_sample
        shard, local = self._locate(torch.tensor([index]))
        return int(self._records[int(shard[0])]["first_sample"]) + int(local[0])

    def _locate(self, idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        n = len(self)
        if idx.numel() and (int(idx.min()) < -n or int(idx.max()) >= n):
            raise IndexError(f"index out of range for a data set of {n} samples")
        idx = torch.where(idx < 0, idx + n, idx)
        shard = torch.searchsorted(self._offsets, idx, right=True) - 1
        return shard, idx - self._offsets[shard]

    def __getitem__(self, index: int | slice | Sequence[int] | torch.Tensor) -> TensorDict:
        if isinstance(index, (int, np.integer)) or (isinstance(index, torch.Tensor) and index.dim() == 0):
            shard, local = self._locate(torch.tensor([int(index)]))
            return self._shards[int(shard[0])][int(local[0])].to_tensordict()
        if isinstance(index, slice):
            index = torch.arange(len(self))[index]
        idx = torch.as_tensor(index, dtype=torch.int64).reshape(-1)
        shard, local = self._locate(idx)
        parts, positions = [], []
        for s in torch.unique(shard).tolist():  # one memmap gather per shard
            where = (shard == s).nonzero().flatten()
            parts.append(self._shards[s][local[where]].to_tensordict())
            positions.append(where)
        if len(parts) < 2:
            return parts[0] if parts else self._shards[0][torch.zeros(0, dtype=torch.int64)].to_tensordict()
        return torch.cat(parts)[torch.argsort(torch.cat(positions))]  # back in the order asked for

    def __getitems__(self, indices: Sequence[int]) -> TensorDict:
        """Batched read for ``torch.utils.data.DataLoader`` (one memmap gather per shard)."""
        return self[list(indices)]

    @staticmethod
    def collate(batch: TensorDictBase | Sequence[TensorDictBase]) -> TensorDictBase:
        """DataLoader ``collate_fn``: a batched TensorDict passes through, a list of samples is stacked."""
        if isinstance(batch, TensorDictBase):
            return batch
        return torch.stack(list(batch))

    # ------------------------------------------------------------------ integrity / export
    def verify(self) -> list[str]:
        """Problems found (empty: all good): every shard file against its manifest's sha256, every shard
        manifest against the sha256 the top-level manifest recorded for it."""
        problems = []
        for r in self._records:
            directory = self.root / r["name"]
            try:
                manifest = read_manifest(directory)
            except (FileNotFoundError, ValueError) as err:
                problems.append(f"{r['name']}: unreadable manifest ({err})")
                continue
            if sha256_file(directory / MANIFEST_NAME) != r.get("manifest_sha256"):
                problems.append(f"{r['name']}/{MANIFEST_NAME}: sha256 differs from the top-level manifest")
            problems += [f"{r['name']}/{p}" for p in checksum_problems(directory, manifest)]
        return problems

    def replay_buffer(self, batch_size: int, *, scratch_dir: str | os.PathLike | None = None, sampler=None, **kwargs):
        """A torchrl ``TensorDictReplayBuffer`` over a ``LazyMemmapStorage`` (in ``scratch_dir``;
        ``None``: a temporary directory) holding a copy of every sample: twice the disk use."""
        from torchrl.data import LazyMemmapStorage, TensorDictReplayBuffer

        rb = TensorDictReplayBuffer(
            storage=LazyMemmapStorage(len(self), scratch_dir=scratch_dir), sampler=sampler, batch_size=batch_size, **kwargs
        )
        for shard in self._shards:
            rb.extend(shard.to_tensordict())
        return rb

    def __repr__(self) -> str:
        return f"PretrainDataset(root={str(self.root)!r}, samples={len(self)}, shards={len(self._shards)}, tasks={len(self.tasks)})"
