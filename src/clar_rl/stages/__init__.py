"""clar_rl.stages: the library's stages, each a config plus run(cfg); the recipes are thin Hydra
wrappers of them.

Modules:

- ``demo``: The demo stage: a MetaWorld task's scripted expert, fused world-frame clouds -> a rerun
  recording, a picture of one cloud and a summary table (``recipes/demo.py`` is its Hydra wrapper).
- ``probe``: A linear probe of frozen point-cloud features: how linearly a cloud's feature tells
  where the hand and the task's object are.
- ``bc/``: behaviour cloning: configs, training rows and feature caches, the run folder, training
  and evaluation, results, and the stage (BCStageConfig + run).
- ``pretrain/``: the CLAR pre-training stage (PretrainRunConfig + run).
"""
