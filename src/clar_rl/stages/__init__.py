"""clar_rl.stages: the library's stages, each a config plus run(cfg) (the recipes are thin Hydra
wrappers of them): ``demo`` (a task's expert episode as clouds, a picture and a table), ``probe``
(a linear probe of frozen point-cloud features), ``bc/`` (behaviour cloning), ``pretrain/`` (CLAR
pre-training).
"""
