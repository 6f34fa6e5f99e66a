"""What a point cloud is made with (:class:`CloudSpec`), validated once where it enters and then
passed whole (demo collection, the evaluation pool, ``TaskPool``, ``point_cloud_transforms``).

Adding a cloud setting: give :class:`CloudSpec` the field (its default, its check in
``__post_init__``) and a config the flat field of the same name (:meth:`CloudSpec.from_fields`).
Records written before it are then refused, never read with a guessed value.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar

import torch

from clar_rl.core import check_bool, check_int, check_number, plain
from clar_rl.envs import normalize_cameras, resolve_cameras, task_model
from clar_rl.envs.sites import MUJOCO_SITEGROUP, check_sitegroup
from clar_rl.ops import check_box, check_num_points


def check_device(name: str, value: Any, *, auto: bool = True, none: str | None = None) -> str | None:
    """A torch device name (``cpu``, ``cuda``, ``cuda:1``; ``auto`` when allowed), else
    ``ValueError`` naming the field and the valid values. ``none``: what ``None`` means."""
    if (value is None and none is not None) or (auto and isinstance(value, str) and value == "auto"):
        return value
    try:
        kind = torch.device(value).type if isinstance(value, (str, torch.device)) and str(value) else None
    except (RuntimeError, TypeError, ValueError):
        kind = None
    if kind not in ("cpu", "cuda"):
        valid = ("auto, " if auto else "") + "cpu, cuda or cuda:N" + (f", or null for {none}" if none else "")
        raise ValueError(f"{name} must be {valid}; got {value!r}")
    return str(value)


def check_cameras(cameras: Any, tasks: Sequence[str], name: str = "cameras") -> list[str]:
    """``cameras`` as a list of distinct camera names that every task's model has, else
    ``ValueError`` naming the field and the valid cameras."""
    cams = list(normalize_cameras(cameras, name))
    for task in tasks:
        try:
            resolve_cameras(task_model(task), cams)
        except ValueError as err:
            raise ValueError(f"{name}={cams}: {err}") from None
    return cams


def _check_crop(crop: Any) -> dict | None:
    if crop is None:
        return None
    if not isinstance(crop, Mapping):
        raise ValueError(f"crop must be a mapping with keys low, high, table_z (or crop=null), got {crop!r}")
    crop = dict(crop)
    unknown = sorted(set(crop) - {"low", "high", "table_z"})
    if unknown:
        raise ValueError(f"crop has unknown keys {unknown}; valid: low, high, table_z (or crop=null)")
    for key in ("low", "high"):
        bound = crop.get(key)
        if bound is not None:
            if not isinstance(bound, (list, tuple)) or len(bound) != 3:
                raise ValueError(f"crop.{key} must be (x, y, z) in world metres, or absent; got {bound!r}")
            crop[key] = [check_number(f"crop.{key}[{i}]", v) for i, v in enumerate(bound)]
    if "table_z" in crop:
        crop["table_z"] = check_number("crop.table_z", crop["table_z"], none="no table cut")
    try:
        check_box(crop.get("low"), crop.get("high"))
    except ValueError as err:
        raise ValueError(f"crop: {err}") from None
    return crop


@dataclass(frozen=True)
class CloudSpec:
    """How observations become a world-frame cloud: ``(*B, num_points, 3|6)`` float32 metres.

    Args:
        cameras: cameras fused into the cloud (a name or distinct names; stored as a tuple).
        height, width: render size, pixels; num_points: FPS output size.
        crop: overrides of the task's box (``low``, ``high`` ``(x, y, z)`` metres, ``table_z``).
        colors: append rgb in [0, 1] to each point (``(*B, N, 6)``).
        sitegroup: site groups drawn (MuJoCo's ``mjvOption.sitegroup``, 6 flags of 0/1).
        camera_poses: moved cameras ``{camera: (xpos (3,), xmat (3, 3), fovy degrees or None)}``
            (checked against the model where the chain is built); not compared by ``==``.
    """

    cameras: tuple[str, ...] = ("corner",)
    height: int = 128
    width: int = 128
    num_points: int = 1024
    crop: dict | None = None
    colors: bool = False
    sitegroup: tuple[int, ...] = MUJOCO_SITEGROUP
    camera_poses: Mapping[str, tuple] | None = field(default=None, compare=False)

    #: the fields every record (:meth:`to_dict`) holds
    RECORDED: ClassVar[tuple[str, ...]] = ("cameras", "height", "width", "num_points", "crop", "colors", "sitegroup")

    def __post_init__(self) -> None:
        cams = normalize_cameras(self.cameras, "cameras")
        set_ = object.__setattr__
        set_(self, "cameras", cams)
        set_(self, "height", check_int("height", self.height, low=1))
        set_(self, "width", check_int("width", self.width, low=1))
        set_(self, "num_points", check_num_points(self.num_points))
        set_(self, "crop", _check_crop(self.crop))
        set_(self, "colors", check_bool("colors", self.colors))
        set_(self, "sitegroup", check_sitegroup(self.sitegroup))
        poses = dict(self.camera_poses or {})
        unused = [name for name in poses if name not in cams]
        if unused:
            raise ValueError(f"camera_poses moves {unused}, which this chain does not render (cameras={list(cams)})")
        set_(self, "camera_poses", poses or None)

    @classmethod
    def from_fields(cls, obj: Any) -> "CloudSpec":
        """The spec of a config with flat fields of the same names (e.g. ``DemoConfig``); fields
        the object lacks keep their defaults."""
        return cls(**{f.name: getattr(obj, f.name) for f in dataclasses.fields(cls) if hasattr(obj, f.name)})

    @classmethod
    def from_record(cls, d: Mapping[str, Any]) -> "CloudSpec":
        """The spec of a :meth:`to_dict` record (other keys ignored); ``ValueError`` naming the missing
        fields (all but ``camera_poses`` are required)."""
        missing = [n for n in cls.RECORDED if n not in d]
        if missing:
            raise ValueError(f"a recorded point-cloud spec lacks {', '.join(missing)}")
        return cls(**{f.name: d[f.name] for f in dataclasses.fields(cls) if f.name in d})

    def replace(self, **changes: Any) -> "CloudSpec":
        """A checked copy with ``changes`` (``dataclasses.replace``)."""
        return dataclasses.replace(self, **changes)

    def check_tasks(self, tasks: Sequence[str]) -> "CloudSpec":
        """``self`` when every task's model has :attr:`cameras`, else ``ValueError`` naming the valid ones."""
        check_cameras(self.cameras, tasks)
        return self

    @property
    def channels(self) -> int:
        """3 (xyz) or 6 (xyz + rgb)."""
        return 6 if self.colors else 3

    def to_dict(self) -> dict[str, Any]:
        """The JSON form recorded in identities and manifests (lists, not tuples; ``camera_poses``
        only when cameras are moved)."""
        out = plain({n: getattr(self, n) for n in self.RECORDED})
        if self.camera_poses:
            out["camera_poses"] = {name: [_plain(v) for v in pose] for name, pose in self.camera_poses.items()}
        return out


def _plain(v: Any) -> Any:
    """Arrays and tensors as nested lists (JSON), numbers and None as they are."""
    return v.tolist() if hasattr(v, "tolist") else v
