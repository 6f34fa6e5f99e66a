"""clar_rl.storage: what clar_rl keeps on disk: ``manifest`` (the manifest every artifact carries),
``store`` (atomic writes, verified reads, identity, locks, caches), ``checkpoint`` (sharded,
checksummed training checkpoints) and ``checkpoint_travel`` (a small copy a run can resume from).
"""
