"""clar_rl: correct, fast point-cloud observations for robot manipulation, and CLAR pre-training.

Layers (lower never imports higher), one folder each: ``core`` -> ``storage`` -> ``ops`` -> ``envs`` -> ``models`` -> ``transforms`` -> ``policies`` -> ``rollout`` -> ``training`` -> ``data`` -> ``stages`` -> ``experiments``.
"""

__version__ = "0.1.0"
