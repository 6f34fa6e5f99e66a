"""clar_rl.storage: what clar_rl keeps on disk: manifests, the artifact store (atomic writes, verified
reads, identity, locks, caches) and checkpoints.

Modules:

- ``checkpoint``: Sharded, checksummed, atomically written training checkpoints.
- ``checkpoint_travel``: Travel checkpoints: a small copy of a checkpoint that a run can resume
  from.
- ``manifest``: Small manifests that every artifact carries: format version, config, code version,
  seed, counts, checksums.
- ``store``: The artifact store: how clar_rl writes, checks and reads what it keeps on disk.
"""
