"""clar_rl.core: what every layer may use: tensordict key names, the global RNGs, pictures, the one
config base.

Modules:

- ``config``: :class:`Config`, the base of every stage's configuration (``from_dict``, ``to_dict``,
  identity from the fields' metadata), and the checks of config values.
- ``keys``: Tensordict key names: the one module that defines them (others import from here).
- ``plotting``: Pictures of clouds and curves (matplotlib, Agg: no display needed).
- ``rng``: The process's global random generators: seed them, capture them, restore them.
"""

from clar_rl.core._config import OMIT, Config, check_bool, check_fields, check_int, check_number, setting

__all__ = [
    "check_bool",
    "check_fields",
    "check_int",
    "check_number",
    "Config",
    "OMIT",
    "setting",
]
