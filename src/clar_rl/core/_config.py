"""The one base of every stage's configuration: :class:`Config`, and the checks of its values.

A config is a dataclass that inherits :class:`Config`: :meth:`Config.from_dict` reads a plain mapping
(unknown and missing fields named by their dotted names; a group typed as another ``Config`` read
from its mapping, an inline group from the same level), :meth:`Config.to_dict` writes it back, and
:meth:`Config.identity` says what a stored artifact must share with it, from the fields' metadata
(:func:`setting`). The value checks name the field and the valid values in one message format.
"""

from __future__ import annotations

import dataclasses
import math
import operator
import typing
from collections.abc import Callable, Mapping, Sequence
from typing import Any, ClassVar

#: what an identity function returns for a field that does not apply (it is then not recorded)
OMIT = object()


def check_int(name: str, value: Any, *, low: int | None = None, high: int | None = None, none: str | None = None) -> int | None:
    """``value`` as an int within ``[low, high]``, else ``ValueError`` naming the field and the valid
    values (bools and 2.5 are refused, never rounded). ``none``: what ``None`` means (then valid)."""
    if value is None and none is not None:
        return None
    valid = (f">= {low}" if high is None else f"in [{low}, {high}]") if low is not None else f"<= {high}"
    alt = f", or null for {none}" if none is not None else ""
    try:
        if isinstance(value, bool):
            raise TypeError
        v = operator.index(value)
    except TypeError:
        raise ValueError(f"{name} must be an integer {valid}{alt}; got {value!r}") from None
    if (low is not None and v < low) or (high is not None and v > high):
        raise ValueError(f"{name} must be an integer {valid}{alt}; got {v}")
    return int(v)


def check_number(name: str, value: Any, *, low: float = -math.inf, high: float = math.inf, none: str | None = None,
                 low_open: bool = False) -> float | None:
    """``value`` as a finite float within ``[low, high]`` (``(low, high]`` with ``low_open``), else
    ``ValueError`` naming the field and the valid values. ``none``: what ``None`` means (then valid)."""
    if value is None and none is not None:
        return None
    ok = not isinstance(value, bool) and isinstance(value, (int, float)) and math.isfinite(value) and \
        (value > low if low_open else value >= low) and value <= high
    if not ok:
        if high < math.inf and low > -math.inf:
            rng = f" in {'(' if low_open else '['}{low}, {high}]"
        elif low > -math.inf:
            rng = f" {'>' if low_open else '>='} {low}"
        else:
            rng = f" <= {high}" if high < math.inf else ""
        alt = f", or null for {none}" if none else ""
        raise ValueError(f"{name} must be a finite number{rng}{alt}; got {value!r}")
    return float(value)


def check_bool(name: str, value: Any, *, none: str | None = None) -> bool | None:
    """``value`` when it is ``True`` or ``False``, else ``ValueError`` naming the field (strings such
    as Hydra's ``'no'`` are refused, never parsed). ``none``: what ``None`` means (then valid)."""
    if value is None and none is not None:
        return None
    if not isinstance(value, bool):
        alt = f", or null for {none}" if none else ""
        hint = " (write true or false: yes/no/on/off are not read as flags)" if isinstance(value, str) else ""
        raise ValueError(f"{name} must be true or false{alt}, got {value!r}{hint}")
    return value


def check_fields(where: str, d: Any, valid: Sequence[str], what: str) -> dict[str, Any]:
    """``d`` as a dict whose keys are all in ``valid``, else ``ValueError`` naming every unknown field
    by its dotted name and the valid ones (``unknown BC config fields ['encoder.foo']; valid: [...]``)."""
    if not isinstance(d, Mapping):
        raise ValueError(f"{where or what} must be a mapping of its fields {list(valid)}; got {d!r}")
    unknown = sorted(set(d) - set(valid), key=str)
    if unknown:
        prefix = f"{where}." if where else ""
        raise ValueError(f"unknown {what} config fields {[prefix + str(k) for k in unknown]}; valid: {list(valid)}")
    return dict(d)


def setting(default: Any = dataclasses.MISSING, *, factory: Callable[[], Any] | Any = dataclasses.MISSING,
            identity: bool | Callable[[Any], Any] | None = None, never: bool = False, inline: bool = False,
            missing: str = "") -> Any:
    """A config field (``dataclasses.field``) with what :class:`Config` reads from its metadata.

    Args:
        identity: part of :meth:`Config.identity` (``True``: its value; a function of the config
            that holds the field: the value recorded, :data:`OMIT` to leave it out; ``False``: not
            part of it; ``None``: the class's ``IDENTITY_BY_DEFAULT``).
        never: an identity field a resume can never change (the stored weights would not fit).
        inline: a group (a :class:`Config`) whose fields sit at this level of the mapping.
        missing: for a field without a default, the hint of the error when it is absent.
    """
    meta = {"identity": identity, "never": never, "inline": inline, "missing": missing}
    return dataclasses.field(default=default, default_factory=factory, metadata=meta)


def plain(value: Any) -> Any:
    """``value`` JSON-ready: dataclasses as dicts, tuples as lists, mappings and lists recursively."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, Mapping):
        return {k: plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain(v) for v in value]
    return value


def _meta(f: dataclasses.Field, key: str, default: Any = None) -> Any:
    return f.metadata.get(key, default)


class Config:
    """The base of every configuration dataclass: ``NAME`` (in the unknown-field message), ``SKIP``
    (top-level keys :meth:`from_dict` ignores) and ``IDENTITY_BY_DEFAULT`` (whether a field without
    ``identity`` metadata is part of :meth:`identity`)."""

    NAME: ClassVar[str] = "config"
    SKIP: ClassVar[tuple[str, ...]] = ("hydra",)
    IDENTITY_BY_DEFAULT: ClassVar[bool] = False

    @classmethod
    def _groups(cls) -> dict[str, type[Config]]:
        """``{field name: its Config class}`` of the fields typed as another config (``X | None`` too)."""
        cached = cls.__dict__.get("_GROUPS_CACHE")
        if cached is not None:
            return cached
        hints = typing.get_type_hints(cls)
        out = {}
        for f in dataclasses.fields(cls):
            hint = hints.get(f.name)
            for t in (hint, *typing.get_args(hint)):
                if isinstance(t, type) and issubclass(t, Config):
                    out[f.name] = t
        cls._GROUPS_CACHE = out
        return out

    @classmethod
    def field_names(cls) -> list[str]:
        """The names :meth:`from_dict` reads at this level (an inline group's fields in its place)."""
        out = []
        for f in dataclasses.fields(cls):
            out += cls._groups()[f.name].field_names() if _meta(f, "inline") else [f.name]
        return out

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], where: str = "", *, complete: bool = False) -> Any:
        """The config of mapping ``d`` (a Hydra ``DictConfig`` too); absent fields take their defaults.
        ``where``: the group's dotted name; ``complete``: a stored record, which must hold every field.

        Raises ``ValueError`` naming the dotted field: an unknown one (with the valid ones), a
        missing one, or (from the config's checks) a wrong value."""
        if type(d).__name__ == "DictConfig":
            from omegaconf import OmegaConf

            d = OmegaConf.to_container(d, resolve=True)
        if not where and isinstance(d, Mapping):
            d = {k: v for k, v in d.items() if k not in cls.SKIP}
        d = check_fields(where, d, cls.field_names(), cls.NAME)
        prefix = f"{where}." if where else ""
        if complete:
            lacks = [n for n in cls.field_names() if n not in d]
            if lacks:
                raise ValueError(f"a stored {cls.NAME} config{' ' + where if where else ''} lacks {', '.join(lacks)}")
        d = cls._fill(d)
        required = [f for f in dataclasses.fields(cls) if f.name not in d and not _meta(f, "inline")
                    and f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING]
        if required:
            hint = _meta(required[0], "missing")
            raise ValueError(f"{', '.join(prefix + f.name for f in required)} {'is' if len(required) == 1 else 'are'} "
                             f"missing{': ' + hint if hint else ''}")
        groups = cls._groups()
        kwargs = {}
        for f in dataclasses.fields(cls):
            if _meta(f, "inline"):
                sub = groups[f.name]
                kwargs[f.name] = sub.from_dict({k: d[k] for k in sub.field_names() if k in d}, where, complete=complete)
                continue
            if f.name not in d:
                continue
            value = d[f.name]
            if f.name in groups:
                if isinstance(value, Mapping):
                    value = groups[f.name].from_dict(value, prefix + f.name, complete=complete)
            elif isinstance(value, list) and str(f.type).startswith("tuple"):
                value = tuple(value)
            kwargs[f.name] = value
        return cls(**kwargs)

    @classmethod
    def _fill(cls, d: dict[str, Any]) -> dict[str, Any]:
        """``d`` (checked names) before it is read, for a config that completes a group from its other
        fields. The default: as it is."""
        return d

    def groups_from_mappings(self) -> None:
        """For ``__post_init__``: each group field given as a mapping made its config; a value of
        another type (``None`` where the field takes none) is a ``ValueError`` naming the field."""
        for f in dataclasses.fields(self):
            sub = self._groups().get(f.name)
            if sub is None:
                continue
            value = getattr(self, f.name)
            if value is None and "None" not in str(f.type):
                value = ...
            if isinstance(value, Mapping):
                object.__setattr__(self, f.name, sub.from_dict(value, "" if _meta(f, "inline") else f.name))
            elif value is not None and not isinstance(value, sub):
                got = None if value is ... else value
                raise ValueError(f"{f.name} must be a {sub.__name__} or a mapping of its fields; got {got!r}")

    def to_dict(self) -> dict[str, Any]:
        """Plain and JSON-ready (tuples as lists, inline groups flat): what :meth:`from_dict` reads back."""
        out = {}
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if _meta(f, "inline"):
                out.update(value.to_dict())
            else:
                out[f.name] = value.to_dict() if isinstance(value, Config) else plain(value)
        return out

    @classmethod
    def _is_identity(cls, f: dataclasses.Field) -> Any:
        spec = _meta(f, "identity")
        return cls.IDENTITY_BY_DEFAULT if spec is None else spec

    def identity(self) -> dict[str, Any]:
        """``{dotted field: value}`` of the identity fields (a group marked identity contributes its own,
        dotted): what a stored artifact must share with this config."""
        out = {}
        for f in dataclasses.fields(self):
            spec = self._is_identity(f)
            if not spec:
                continue
            value = spec(self) if callable(spec) else getattr(self, f.name)
            if value is OMIT:
                continue
            if isinstance(value, Config) and spec is True:
                out.update({f"{f.name}.{k}": v for k, v in value.identity().items()})
            else:
                out[f.name] = value.to_dict() if hasattr(value, "to_dict") else plain(value)
        return out

    @classmethod
    def _dotted(cls, picked: Callable[[dataclasses.Field], Any], method: str) -> tuple[str, ...]:
        """The fields ``picked`` and, of the other group fields, the group's own ``method()``, dotted."""
        out = []
        for f in dataclasses.fields(cls):
            sub = cls._groups().get(f.name)
            if picked(f):
                out.append(f.name)
            elif sub is not None:
                out += [f"{f.name}.{n}" for n in getattr(sub, method)()]
        return tuple(out)

    @classmethod
    def never_changed(cls) -> tuple[str, ...]:
        """The dotted fields marked ``never`` (a group's own, under its name)."""
        return cls._dotted(lambda f: _meta(f, "never"), "never_changed")

    @classmethod
    def not_identity(cls) -> tuple[str, ...]:
        """The dotted fields that are not part of the identity (a comparison's ``ignore``)."""
        return cls._dotted(lambda f: not cls._is_identity(f), "not_identity")
