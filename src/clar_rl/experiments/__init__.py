"""clar_rl.experiments: the paper's experiments, built on the library's stages (above ``bc``;
nothing in the core imports them).

``tables``: the paper's MetaWorld tables (main, perspective, multi-task, ablation, baselines) with
the paper's numbers beside ours (``recipes/experiments/tables.py``).
``camera_sweep``: a trained run evaluated with its camera moved along a grid
(``recipes/experiments/camera_sweep.py``).

Submodules are imported on use (``from clar_rl.experiments import tables``), so importing the
package costs nothing.
"""
