"""clar_rl.core: what every layer may use: tensordict key names (``keys``), the global RNGs
(``rng``), pictures (``plotting``), the one config base (:class:`Config`) and its value checks."""

from clar_rl.core._config import OMIT, Config, check_bool, check_fields, check_int, check_number, plain, setting

__all__ = [
    "check_bool",
    "check_fields",
    "check_int",
    "check_number",
    "Config",
    "OMIT",
    "plain",
    "setting",
]
