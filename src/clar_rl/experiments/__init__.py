"""clar_rl.experiments: the paper's experiments on the library's stages (nothing in the core imports
them; submodules are imported on use): ``tables`` (the paper's MetaWorld tables, the paper's numbers
beside ours), ``camera_sweep`` (a trained run evaluated with its camera moved along a grid),
``pretrain_proxy`` (does pre-training pay, at CPU scale).
"""
