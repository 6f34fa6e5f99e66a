"""The one config base (:class:`clar_rl.core._config.Config`) on a tiny config: unknown fields named
by their dotted path with the valid ones, strict booleans, checked numbers, the to_dict/from_dict
round trip, and the identity read from the fields' metadata."""

from __future__ import annotations

from dataclasses import dataclass

import pytest

from clar_rl.core import OMIT, Config, setting
from clar_rl.core import check_bool, check_int, check_number


@dataclass
class Inner(Config):
    NAME = "tiny"

    kind: str = setting("a", identity=True, never=True)
    width: int = setting(4, identity=lambda c: c.width if c.kind == "a" else OMIT)
    note: str = "x"

    def __post_init__(self) -> None:
        self.width = check_int("inner.width", self.width, low=1)


@dataclass
class Tiny(Config):
    NAME = "tiny"

    name: str = setting(missing="name the run, e.g. name=demo")
    flag: bool = setting(False, identity=True)
    lr: float = setting(0.1, identity=True)
    sizes: tuple[int, ...] = (1, 2)
    inner: Inner = setting(factory=Inner, identity=True)
    epochs: int = 3

    def __post_init__(self) -> None:
        self.groups_from_mappings()
        self.flag = check_bool("flag", self.flag)
        self.lr = check_number("lr", self.lr, low=0.0, low_open=True)


@dataclass
class Flat(Config):
    NAME = "flat"

    tiny: Tiny = setting(inline=True)
    extra: int = 0


def test_unknown_nested_field_is_named_by_its_dotted_path_with_the_valid_ones():
    with pytest.raises(ValueError, match=r"unknown tiny config fields \['inner\.colour'\]; "
                                         r"valid: \['kind', 'width', 'note'\]"):
        Tiny.from_dict({"name": "n", "inner": {"colour": 1}})
    with pytest.raises(ValueError, match=r"unknown tiny config fields \['run\.inner\.colour'\]"):
        Tiny.from_dict({"name": "n", "inner": {"colour": 1}}, "run")
    with pytest.raises(ValueError, match=r"unknown tiny config fields \['bogus'\]; valid: \['name', 'flag'"):
        Tiny.from_dict({"name": "n", "bogus": 1})
    with pytest.raises(ValueError, match=r"name is missing: name the run, e.g. name=demo"):
        Tiny.from_dict({})
    assert Tiny.from_dict({"name": "n", "hydra": {"run": 1}}).name == "n"  # Hydra's own group: ignored


def test_an_inline_group_reads_its_fields_at_the_same_level():
    flat = Flat.from_dict({"name": "n", "lr": 0.5, "extra": 2, "inner": {"width": 7}})
    assert flat.tiny.lr == 0.5 and flat.tiny.inner.width == 7 and flat.extra == 2
    assert Flat.field_names() == ["name", "flag", "lr", "sizes", "inner", "epochs", "extra"]
    with pytest.raises(ValueError, match=r"unknown flat config fields \['lrr'\]; valid: \['name', 'flag', 'lr'"):
        Flat.from_dict({"name": "n", "lrr": 1})
    assert Flat.from_dict(flat.to_dict()) == flat


@pytest.mark.parametrize("value", ["no", "off", "yes", 1, 0, None])
def test_booleans_are_strict(value):
    with pytest.raises(ValueError, match=r"flag must be true or false"):
        Tiny.from_dict({"name": "n", "flag": value})
    assert Tiny.from_dict({"name": "n", "flag": True}).flag is True


@pytest.mark.parametrize("value", [0.0, -1, float("nan"), float("inf"), "0.1", True])
def test_numbers_are_checked(value):
    with pytest.raises(ValueError, match=r"lr must be a finite number > 0.0"):
        Tiny.from_dict({"name": "n", "lr": value})
    with pytest.raises(ValueError, match=r"inner\.width must be an integer >= 1; got 2.5"):
        Tiny.from_dict({"name": "n", "inner": {"width": 2.5}})


def test_round_trip_to_dict_from_dict():
    cfg = Tiny.from_dict({"name": "n", "flag": True, "sizes": [3, 4], "inner": {"kind": "b", "width": 2}})
    assert cfg.sizes == (3, 4) and isinstance(cfg.inner, Inner)  # a list for a tuple field: a tuple
    d = cfg.to_dict()
    assert d == {"name": "n", "flag": True, "lr": 0.1, "sizes": [3, 4], "inner": {"kind": "b", "width": 2, "note": "x"},
                 "epochs": 3}
    assert Tiny.from_dict(d) == cfg
    with pytest.raises(ValueError, match=r"a stored tiny config lacks epochs"):
        Tiny.from_dict({k: v for k, v in d.items() if k != "epochs"}, complete=True)
    assert Tiny(name="n", inner={"width": 9}).inner.width == 9  # a mapping from Python too


def test_identity_is_read_from_the_metadata():
    cfg = Tiny(name="n")
    assert cfg.identity() == {"flag": False, "lr": 0.1, "inner.kind": "a", "inner.width": 4}
    assert Tiny(name="n", inner=Inner(kind="b")).identity() == {"flag": False, "lr": 0.1, "inner.kind": "b"}  # OMIT
    assert Tiny.never_changed() == ("inner.kind",)
    assert Tiny.not_identity() == ("name", "sizes", "inner.note", "epochs")

    @dataclass
    class Wider(Tiny):
        depth: int = setting(2, identity=True)  # marked here only: compared without being listed anywhere

    assert Wider(name="n").identity()["depth"] == 2


def test_one_message_format_for_an_identity_mismatch():
    """The identity of two configs compared by the one check: every refused field on its own line,
    ``stored`` then ``requested``, then the fix and the fields marked ``never``."""
    from clar_rl.storage.store import ArtifactMismatch, check_identity

    stored = Tiny(name="n").identity()
    requested = Tiny(name="n", lr=0.2, inner=Inner(kind="b")).identity()
    with pytest.raises(ArtifactMismatch) as err:
        check_identity(stored, requested, what="run r does not match", allow=["inner.kind"],
                       never=Tiny.never_changed(), fix="allow=[{fields}]")
    assert str(err.value) == ("run r does not match:\n"
                              "  inner.kind: stored 'a', requested 'b'\n"
                              "  inner.width: stored 4, requested '<absent>'\n"
                              "  lr: stored 0.1, requested 0.2\n"
                              "allow=[inner.width,lr] Fields under ['inner.kind'] cannot be changed (the stored weights "
                              "would not fit).")
    assert [d.field for d in err.value.differences] == ["inner.kind", "inner.width", "lr"]
