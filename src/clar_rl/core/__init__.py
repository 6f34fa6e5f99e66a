"""clar_rl.core: what every layer may use: tensordict key names, the global RNGs, pictures.

Modules:

- ``keys``: Tensordict key names: the one module that defines them (others import from here).
- ``plotting``: Pictures of clouds and curves (matplotlib, Agg: no display needed).
- ``rng``: The process's global random generators: seed them, capture them, restore them.
"""
