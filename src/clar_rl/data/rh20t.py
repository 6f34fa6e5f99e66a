"""RH20T adapter: real multi-view RGB-D scenes in RH20T's on-disk layout -> CLAR pre-training samples.

RH20T itself is not reachable here: this module implements what the public RH20T tooling
(``rh20t/rh20t_api``) documents, and is tested on tiny scenes the tests write in that layout:

- ``rh20t_api/scene.py`` (``RH20TScene``): ``metadata.json["calib"]`` names the calibration timestamp
  (-1 = none), in ``<parent of the scene folder>/calib/<timestamp>/`` (the grand-parent for scenes
  under ``action/``); ``intrinsics.npy`` (3 x 4) and ``extrinsics.npy`` (``(1, 4, 4)``, indexed
  ``[0]``) are pickled dicts keyed by camera serial (read only with ``allow_pickle=True``,
  :func:`load_npy`); ``extrinsics_base_aligned = E[serial] @ inv(E[in_hand[0]]) @ tc_mat @
  inv(T_tcp_calib) @ align_mat_base``. Frame timestamps come from the ``color/`` file names (first 13
  characters, ms) or ``cam_<serial>/timestamps.npy``; the nearest frame is taken for a query time.
- ``utils/point_cloud.py``: depth PNGs are uint16 millimetres (0.25 mm for L515 cameras, whose serial
  starts with a letter); in-hand cameras are skipped when fusing; the intrinsics are for 1280x720.
- ``visualize.py``: the extrinsics map world (marker / robot base) to camera coordinates (OpenCV
  camera frame: +x right, +y down, +z forward).
- ``configs/configs.json`` + ``rh20t_api/configurations.py``: per configuration (``cfg_000N``) the
  in-hand serials, ``tc_mat`` (TCP -> in-hand camera), ``align_mat_base`` and the robot; the
  calibration-time TCP pose ``calib/<ts>/tcp.npy`` (:func:`calib_tcp_matrix`).
- ``rh20t_api/extract.py`` converts the released ``color.mp4``/``depth.mp4`` to the image layout,
  the only one read here (run it first).

Layout read here (image version)::

    <cfg folder>/calib/<calib ts>/{intrinsics.npy, extrinsics.npy[, tcp.npy]}
    <cfg folder>/task_0001_user_0001_scene_0001_cfg_0001/
        metadata.json                      {"calib": <calib ts>, ...}
        cam_<serial>/color/<ts>.jpg|.png   uint8 RGB
        cam_<serial>/depth/<ts>.png        uint16: mm (D400), 0.25 mm (L515)
        cam_<serial>/timestamps.npy        optional (resized version)

Assumptions (not stated by the sources): depth is z-depth registered to the colour image; lens
distortion is ignored; the calibrated intrinsics use OpenCV's pixel convention (centres at integer
coordinates) and are converted to this project's (centres at +0.5: ``(c + 0.5) * s``, ``f * s``);
``frame="marker"`` (default) puts clouds in the calibration marker's frame (RH20T's "world"),
``frame="base"`` in the robot base frame aligned across configurations.

Output: the sample format of :mod:`clar_rl.data._shards`, extrinsics camera-to-world in MuJoCo's
camera frame (-z forward, +x right, +y up), so the same code consumes simulated and real data.
"""

from __future__ import annotations

import bisect
import json
import os
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict

from clar_rl.core import keys

#: Right-multiplying a camera-to-world matrix in the OpenCV camera frame (+y down, +z forward) by
#: this gives it in MuJoCo's camera frame (+y up, -z forward): the y and z axes flip.
CV_TO_MUJOCO_CAMERA = np.diag([1.0, -1.0, -1.0, 1.0])

#: RH20T's calibrated intrinsics are for 1280x720 images (height, width).
CALIB_SIZE = (720, 1280)

_SCENE_RE = re.compile(r"task_(\d+)_user_(\d+)_scene_(\d+)_cfg_(\d+)")


def parse_scene_name(name: str) -> dict[str, int | str]:
    """``task_0001_user_0002_scene_0003_cfg_0004`` -> ``{task: "task_0001", task_id: 1, user: 2, scene: 3, cfg: 4}``."""
    m = _SCENE_RE.search(name)
    if m is None:
        raise ValueError(f"{name!r} is not an RH20T scene name (task_XXXX_user_XXXX_scene_XXXX_cfg_XXXX)")
    t, u, s, c = (int(g) for g in m.groups())
    return {"task": f"task_{t:04d}", "task_id": t, "user": u, "scene": s, "cfg": c}


def depth_unit(serial: str) -> float:
    """Metres per depth-PNG unit of camera ``serial``: 0.25 mm for an L515, 1 mm otherwise (RH20T's
    rule, ``utils/point_cloud.py``: L515 serials start with a letter, D400 serials are digits)."""
    return 1.0 / 4000.0 if serial[:1].isalpha() else 1.0 / 1000.0


# Calibration
@dataclass
class RH20TCalibration:
    """One ``calib/<timestamp>/`` folder: ``intrinsics`` serial -> (3, 3) float64 pinhole K in pixels
    of the calibration size (OpenCV convention), ``extrinsics`` serial -> (4, 4) float64
    marker(world)-to-camera (OpenCV camera frame), ``tcp`` the calibration-time TCP pose as stored
    (``tcp.npy``) or None."""

    intrinsics: dict[str, np.ndarray]
    extrinsics: dict[str, np.ndarray]
    tcp: np.ndarray | None
    directory: Path


def load_npy(path: str | os.PathLike, *, allow_pickle: bool = False) -> np.ndarray:
    """``np.load`` of one ``.npy`` file, without pickle unless asked: a pickled file (RH20T's
    per-camera dicts) can run any code it holds, so it is refused by default with a ``ValueError``
    that says how to opt in."""
    try:
        return np.load(path, allow_pickle=allow_pickle)
    except ValueError as err:
        if allow_pickle or "pickle" not in str(err):
            raise
        raise ValueError(
            f"{path} is a pickled .npy (an object array, e.g. RH20T's dict of per-camera arrays); unpickling "
            f"it can run arbitrary code stored in the file, so it is not loaded by default. If you trust "
            "this data set, pass allow_pickle=True (RH20TScene(..., allow_pickle=True), convert_rh20t(..., "
            "allow_pickle=True) or load_calibration(directory, allow_pickle=True))"
        ) from None


def _load_dict_npy(path: Path, *, allow_pickle: bool) -> dict:
    value = load_npy(path, allow_pickle=allow_pickle)
    item = value.item() if value.dtype == object and value.shape == () else None
    if not isinstance(item, dict):
        raise ValueError(f"{path} must hold a dict (RH20T's per-camera layout), got an array of {value.dtype} {value.shape}")
    return item


def load_calibration(directory: str | os.PathLike, *, allow_pickle: bool = False) -> RH20TCalibration:
    """Read ``intrinsics.npy`` (serial -> 3x4 or 3x3), ``extrinsics.npy`` (serial -> (1,4,4) or (4,4)),
    ``tcp.npy``. The first two are pickled dicts: they load only with ``allow_pickle=True``."""
    directory = Path(directory)
    intr, extr = {}, {}
    for serial, K in _load_dict_npy(directory / "intrinsics.npy", allow_pickle=allow_pickle).items():
        intr[str(serial)] = np.asarray(K, dtype=np.float64)[:3, :3]
    for serial, E in _load_dict_npy(directory / "extrinsics.npy", allow_pickle=allow_pickle).items():
        E = np.asarray(E, dtype=np.float64)
        if E.ndim == 3:  # RH20TScene indexes [0]
            E = E[0]
        if E.shape != (4, 4):
            raise ValueError(f"{directory}/extrinsics.npy[{serial!r}] has shape {E.shape}, expected (1, 4, 4) or (4, 4)")
        extr[str(serial)] = E
    tcp_path = directory / "tcp.npy"
    tcp = np.asarray(load_npy(tcp_path), dtype=np.float64).reshape(-1) if tcp_path.exists() else None
    return RH20TCalibration(intrinsics=intr, extrinsics=extr, tcp=tcp, directory=directory)


def find_calib_dir(scene_dir: str | os.PathLike, calib_root: str | os.PathLike | None = None) -> Path:
    """The calibration folder of a scene: ``metadata.json["calib"]`` under ``calib_root`` or, as
    ``RH20TScene`` does, under ``<parent>/calib/`` (``<grand-parent>/calib/`` for ``action/`` scenes)."""
    scene_dir = Path(scene_dir)
    meta = json.loads((scene_dir / "metadata.json").read_text())
    ts = meta.get("calib", -1)
    if ts in (-1, None):
        raise ValueError(f"{scene_dir}: metadata.json has no calibration (calib = {ts})")
    parent = scene_dir.parent.parent if scene_dir.parent.name == "action" else scene_dir.parent
    candidates = ([Path(calib_root) / str(ts)] if calib_root is not None else []) + [parent / "calib" / str(ts)]
    for c in candidates:
        if (c / "extrinsics.npy").exists():
            return c
    raise FileNotFoundError(f"{scene_dir}: calibration {ts} not found in {[str(c) for c in candidates]}")


def load_configurations(path_or_list: str | os.PathLike | Sequence[Mapping[str, Any]]) -> dict[int, dict[str, Any]]:
    """RH20T's ``configs/configs.json`` (or its list of dicts) -> ``{conf_num: entry}``."""
    if isinstance(path_or_list, (str, os.PathLike)):
        path_or_list = json.loads(Path(path_or_list).read_text())
    return {int(c["conf_num"]): dict(c) for c in path_or_list}


def calib_tcp_matrix(tcp: np.ndarray, robot: str | None = None) -> np.ndarray:
    """Calibration-time TCP pose (``calib/<ts>/tcp.npy``) -> (4, 4) base-from-TCP, metres.

    Follows ``RH20TScene._load_calib_tcp`` + ``configurations.py``: UR5 and flexiv poses are used as
    stored; franka's are ``[xyz, rotation vector]`` right-multiplied by diag(1, -1, -1); kuka's are
    ``[xyz in mm, euler sxyz]``. A 7-D pose is ``[x, y, z, qw, qx, qy, qz]``, a 6-D one
    ``[x, y, z, euler sxyz]`` (transforms3d's conventions, computed by MuJoCo's quaternion functions).
    """
    import mujoco

    tcp = np.asarray(tcp, dtype=np.float64).reshape(-1)
    if robot == "franka" and tcp.shape[0] < 6:
        raise ValueError(f"franka calib tcp needs [xyz, rotvec], got {tcp.shape}")
    if robot == "kuka":
        tcp = np.concatenate([tcp[:3] / 1000.0, np.mod(tcp[3:6], 2 * np.pi)])
    q = np.array([1.0, 0.0, 0.0, 0.0])
    if robot == "franka":
        mujoco.mju_quatIntegrate(q, tcp[3:6], 1.0)  # a rotation vector is the rate of one unit of time
    elif tcp.shape[0] >= 7:
        q = tcp[3:7] / np.linalg.norm(tcp[3:7])
    elif tcp.shape[0] == 6:
        mujoco.mju_euler2Quat(q, tcp[3:6], "XYZ")  # sxyz: static (extrinsic) axes x, y, z
    else:
        raise ValueError(f"calib tcp must be 6-D or 7-D, got shape {tcp.shape}")
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, q)
    T = np.eye(4)
    T[:3, :3] = R.reshape(3, 3) @ np.diag([1.0, -1.0, -1.0]) if robot == "franka" else R.reshape(3, 3)
    T[:3, 3] = tcp[:3]
    return T


# Scene reader
class RH20TScene:
    """One RH20T scene folder (image layout), its calibrated cameras and fused clouds.

    Args:
        scene_dir: ``.../task_XXXX_user_XXXX_scene_XXXX_cfg_XXXX``.
        calib_root: folder holding ``<calib ts>/`` (default: ``<parent>/calib``).
        frame: ``"marker"`` (calibration marker = RH20T's world) or ``"base"`` (robot base,
            aligned across configurations; needs ``configuration`` and the calibration ``tcp.npy``).
        configuration: this scene's entry of RH20T's ``configs.json`` (``in_hand``, ``tc_mat``,
            ``align_mat_base``, ``robot``), or :func:`load_configurations`' ``{conf_num: entry}``;
            without it no camera is known to be in-hand.
        serials: cameras to use (default: every calibrated camera with images, in-hand ones
            excluded, sorted).
        allow_pickle: read RH20T's pickled ``.npy`` dicts (pickle can run code stored in the file:
            refused by default; pass True for data you trust).

    All matrices float64 numpy unless noted.
    """

    def __init__(self, scene_dir: str | os.PathLike, *, calib_root: str | os.PathLike | None = None,
                 frame: str = "marker", configuration: Mapping[str, Any] | Mapping[int, Mapping[str, Any]] | None = None,
                 serials: Sequence[str] | None = None, allow_pickle: bool = False) -> None:
        self.scene_dir = Path(scene_dir)
        self.allow_pickle = bool(allow_pickle)
        if not self.scene_dir.is_dir():
            raise FileNotFoundError(f"no scene folder {self.scene_dir}")
        self.info = parse_scene_name(self.scene_dir.name)
        self.metadata = json.loads((self.scene_dir / "metadata.json").read_text())
        self.calib = load_calibration(find_calib_dir(self.scene_dir, calib_root), allow_pickle=self.allow_pickle)
        if configuration is not None and "in_hand" not in configuration:
            by_num = configuration
            if int(self.info["cfg"]) not in by_num:
                raise KeyError(f"no configuration {self.info['cfg']} for {self.scene_dir.name} (have {sorted(by_num)})")
            configuration = by_num[int(self.info["cfg"])]
        self.configuration = dict(configuration) if configuration is not None else None
        if frame not in ("marker", "base"):
            raise ValueError(f"frame must be 'marker' or 'base', got {frame!r}")
        self.frame = frame
        in_hand = set(self.configuration.get("in_hand", [])) if self.configuration else set()
        have = sorted(p.name[4:] for p in self.scene_dir.glob("cam_*") if (p / "color").is_dir() or (p / "timestamps.npy").exists())
        if serials is None:
            serials = [s for s in have if s in self.calib.extrinsics and s in self.calib.intrinsics and s not in in_hand]
        else:
            serials = [str(s) for s in serials]
            missing = [s for s in serials if s not in have or s not in self.calib.extrinsics or s not in self.calib.intrinsics]
            if missing:
                raise ValueError(f"{self.scene_dir.name}: cameras {missing} lack images or calibration (have {have})")
        if not serials:
            raise ValueError(f"{self.scene_dir.name}: no calibrated external camera with images")
        self.serials: list[str] = list(serials)
        self._world_from_marker = self._frame_transform()
        self._timestamps: dict[tuple[str, str], list[int]] = {}

    # ------------------------------------------------------------------ frames
    @property
    def task(self) -> str:
        """``task_XXXX`` of the scene name."""
        return str(self.info["task"])

    def _frame_transform(self) -> np.ndarray:
        """(4, 4) output-frame-from-marker."""
        if self.frame == "marker":
            return np.eye(4)
        if self.configuration is None:
            raise ValueError("frame='base' needs the scene's RH20T configuration (in_hand, tc_mat, align_mat_base, robot)")
        if self.calib.tcp is None:
            raise FileNotFoundError(f"frame='base' needs {self.calib.directory}/tcp.npy (calibration-time TCP pose)")
        in_hand = list(self.configuration["in_hand"])
        if not in_hand or in_hand[0] not in self.calib.extrinsics:
            raise ValueError(f"the in-hand camera {in_hand[:1]} has no extrinsics in {self.calib.directory}")
        tc = np.asarray(self.configuration["tc_mat"], dtype=np.float64)
        align = np.asarray(self.configuration.get("align_mat_base", np.eye(4)), dtype=np.float64)
        T_tcp = calib_tcp_matrix(self.calib.tcp, self.configuration.get("robot"))
        # RH20TScene.extrinsics_base_aligned: cam_from_aligned_base = E @ marker_from_base @ align
        marker_from_base = np.linalg.inv(self.calib.extrinsics[in_hand[0]]) @ tc @ np.linalg.inv(T_tcp)
        return np.linalg.inv(marker_from_base @ align)

    def camera_to_world(self, serial: str) -> np.ndarray:
        """(4, 4) camera-to-world of ``serial``, MuJoCo camera frame (-z forward, +x right, +y up),
        world = ``self.frame``."""
        cam_from_marker = self.calib.extrinsics[serial]
        return self._world_from_marker @ np.linalg.inv(cam_from_marker) @ CV_TO_MUJOCO_CAMERA

    def intrinsics(self, serial: str, height: int, width: int) -> np.ndarray:
        """(3, 3) K of ``serial`` for an image of ``height x width`` (pixel centres at +0.5)."""
        K = self.calib.intrinsics[serial]
        sy, sx = height / CALIB_SIZE[0], width / CALIB_SIZE[1]
        out = np.eye(3)
        out[0, 0], out[0, 1], out[0, 2] = K[0, 0] * sx, K[0, 1] * sx, (K[0, 2] + 0.5) * sx
        out[1, 1], out[1, 2] = K[1, 1] * sy, (K[1, 2] + 0.5) * sy
        return out

    # ------------------------------------------------------------------ frames on disk
    def timestamps(self, serial: str, kind: str = "color") -> list[int]:
        """Sorted timestamps (ms) of camera ``serial``'s ``kind`` (``color`` | ``depth``) frames: from
        the image names, else from ``timestamps.npy`` (a pickled dict: needs ``allow_pickle=True``).
        RH20T's loader assumes depth and colour frames share their times; this reader only needs the
        nearest."""
        if (serial, kind) not in self._timestamps:
            cam = self.scene_dir / f"cam_{serial}"
            # the image names carry the timestamps without pickle; timestamps.npy is a pickled dict
            if (cam / kind).is_dir():
                suffixes = (".jpg", ".png") if kind == "color" else (".png",)
                ts = sorted(int(p.name[:13]) for p in (cam / kind).iterdir() if p.suffix in suffixes)
            elif kind == "color" or (cam / "timestamps.npy").exists():
                stamps = _load_dict_npy(cam / "timestamps.npy", allow_pickle=self.allow_pickle)
                ts = sorted(int(t) for t in (stamps["color"] if kind == "color" else stamps.get("depth", [])))
            else:
                ts = []
            self._timestamps[serial, kind] = ts
        return self._timestamps[serial, kind]

    @staticmethod
    def _nearest(ts: list[int], t: int) -> int:
        i = bisect.bisect_left(ts, t)
        cands = [ts[j] for j in (i - 1, i) if 0 <= j < len(ts)]
        return min(cands, key=lambda x: (abs(x - t), x))

    def nearest_timestamp(self, serial: str, t: int) -> int:
        """The (colour) frame of ``serial`` closest in time to ``t`` (ms); ties go to the earlier frame."""
        ts = self.timestamps(serial)
        if not ts:
            raise ValueError(f"camera {serial} of {self.scene_dir.name} has no frames")
        return self._nearest(ts, t)

    @property
    def start_timestamp(self) -> int:
        return min(self.timestamps(s)[0] for s in self.serials)

    @property
    def end_timestamp(self) -> int:
        return max(self.timestamps(s)[-1] for s in self.serials)

    def read(self, serial: str, t: int) -> tuple[np.ndarray, np.ndarray]:
        """Colour and depth of ``serial``'s frame nearest to ``t``.

        Returns:
            rgb (H, W, 3) uint8, depth (H, W) float32 metres (0 = no measurement).
        """
        from PIL import Image

        t = self.nearest_timestamp(serial, t)
        cam = self.scene_dir / f"cam_{serial}"
        color = next((p for p in (cam / "color" / f"{t}.jpg", cam / "color" / f"{t}.png") if p.exists()), None)
        depth = cam / "depth" / f"{t}.png"
        if not depth.exists() and self.timestamps(serial, "depth"):
            depth = cam / "depth" / f"{self._nearest(self.timestamps(serial, 'depth'), t)}.png"
        if color is None or not depth.exists():
            if (cam / "color.mp4").exists():
                raise NotImplementedError(f"{cam} holds mp4 videos: convert them to images with rh20t_api/extract.py first")
            raise FileNotFoundError(f"{cam}: no colour/depth image for timestamp {t}")
        rgb = np.asarray(Image.open(color).convert("RGB"), dtype=np.uint8)
        raw = np.asarray(Image.open(depth))
        if raw.dtype != np.uint16:
            raw = raw.astype(np.uint16)  # PIL may open 16-bit PNGs as int32 ('I' mode)
        d = raw.astype(np.float32) * np.float32(depth_unit(serial))
        if rgb.shape[:2] != d.shape:
            raise ValueError(f"{cam}: colour {rgb.shape[:2]} and depth {d.shape} sizes differ (expected registered images)")
        return rgb, d

    # ------------------------------------------------------------------ samples
    def views(self, t: int, *, image_size: tuple[int, int] | None = None, serials: Sequence[str] | None = None) -> TensorDict:
        """The ``views`` of the frames nearest to ``t``: TensorDict batch ``(V,)`` with ``rgb``
        (V, H, W, 3) uint8, ``depth`` (V, H, W) float32 m, ``intrinsics`` (V, 3, 3), ``extrinsics``
        (V, 4, 4) float32 camera-to-world. ``image_size=(H, W)`` resizes (colour bilinear, depth
        nearest, so no depth is invented between surfaces); ``None`` keeps the first camera's size
        and resizes the others to it."""
        from PIL import Image

        serials = list(serials or self.serials)
        rgbs, depths, Ks, Es = [], [], [], []
        for serial in serials:
            rgb, d = self.read(serial, t)
            if image_size is None:
                image_size = d.shape
            H, W = int(image_size[0]), int(image_size[1])
            if d.shape != (H, W):
                rgb = np.asarray(Image.fromarray(rgb).resize((W, H), Image.BILINEAR))
                d = np.asarray(Image.fromarray(d).resize((W, H), Image.NEAREST), dtype=np.float32)
            rgbs.append(torch.from_numpy(np.array(rgb)))  # copy: PIL's arrays are read-only
            depths.append(torch.from_numpy(np.array(d)))
            Ks.append(torch.from_numpy(self.intrinsics(serial, H, W)).float())
            Es.append(torch.from_numpy(self.camera_to_world(serial)).float())
        return TensorDict({keys.RGB: torch.stack(rgbs), keys.DEPTH: torch.stack(depths), keys.INTRINSICS: torch.stack(Ks),
                           keys.EXTRINSICS: torch.stack(Es)}, batch_size=[len(serials)])

    def sample(self, t: int, *, num_points: int = 1024, low: Sequence[float] | None = None,
               high: Sequence[float] | None = None, table_z: float | None = None, min_depth: float | None = None,
               max_depth: float | None = None, image_size: tuple[int, int] | None = None,
               serials: Sequence[str] | None = None, task_id: int = 0) -> TensorDict:
        """One pre-training sample (batch ``()``) fused from all views at time ``t``.

        ``low``/``high``/``table_z`` crop in the output frame (metres); ``min_depth``/``max_depth``
        drop depth outside that range first (RH20T's visualiser uses 0.3 .. 0.8 m).
        """
        from clar_rl.data._pretrain import sample_batch
        from clar_rl.ops import depth_to_cloud

        v = self.views(t, image_size=image_size, serials=serials)
        depth = v[keys.DEPTH]
        if min_depth is not None:
            depth = torch.where(depth >= min_depth, depth, torch.zeros(()))
        # the same cloud code as the MetaWorld builder and the point-cloud transforms
        cloud = depth_to_cloud(depth, v[keys.INTRINSICS], v[keys.EXTRINSICS], rgb=v[keys.RGB], num_points=num_points,
                               low=low, high=high, table_z=table_z, max_depth=max_depth,
                               cameras=list(serials or self.serials))
        v.set(keys.DEPTH, depth)
        # the builder's sample assembler, on a batch of one
        return sample_batch(task_id, {k: x[None] for k, x in v.items()}, *(x[None] for x in cloud))[0]


# Conversion to a pre-training data set
def convert_rh20t(scene_dirs: Sequence[str | os.PathLike], out_dir: str | os.PathLike, *, interval_ms: int = 500,
                  num_views: int | None = None, image_size: tuple[int, int] | None = None, num_points: int = 1024,
                  low: Sequence[float] | None = None, high: Sequence[float] | None = None, table_z: float | None = None,
                  min_depth: float | None = None, max_depth: float | None = None, frame: str = "marker",
                  configurations: str | os.PathLike | Sequence[Mapping[str, Any]] | None = None,
                  calib_root: str | os.PathLike | None = None, task_descriptions: Mapping[str, Sequence[str]] | None = None,
                  shard_size: int = 256, progress: bool = True, allow_pickle: bool = False):
    """Convert RH20T scenes into a pre-training data set (:class:`~clar_rl.data.PretrainDataset`) and
    return its :class:`~clar_rl.data.BuildSummary`.

    Samples: for every scene in order, the times ``start, start + interval_ms, ...`` up to its last
    frame, each fusing the nearest frame of the first ``num_views`` cameras (default: the smallest
    camera count over the scenes) resized to ``image_size`` ``(H, W)`` (default: the first view's).
    Tasks are the scenes' ``task_XXXX`` names in order of appearance. Shards and resuming work as for
    :func:`~clar_rl.data.build_pretrain_dataset`; the shard manifests record each sample's
    ``{scene, timestamp}``. ``allow_pickle``: see :class:`RH20TScene` (needed for real data).
    """
    from clar_rl.data._shards import ShardedDatasetWriter

    confs = load_configurations(configurations) if configurations is not None else None
    scenes = [RH20TScene(d, calib_root=calib_root, frame=frame, configuration=confs, allow_pickle=allow_pickle)
              for d in scene_dirs]
    if not scenes:
        raise ValueError("no scenes given")
    V = num_views or min(len(s.serials) for s in scenes)
    short = [s.scene_dir.name for s in scenes if len(s.serials) < V]
    if short:
        raise ValueError(f"scenes {short} have fewer than num_views={V} usable cameras")
    if image_size is None:
        first = scenes[0]
        image_size = tuple(first.read(first.serials[0], first.start_timestamp)[1].shape)
    image_size = (int(image_size[0]), int(image_size[1]))
    task_names = list(dict.fromkeys(s.task for s in scenes))  # in order of appearance
    plan = [(si, t) for si, s in enumerate(scenes)
            for t in range(s.start_timestamp, s.end_timestamp + 1, int(interval_ms))]
    # what each sample is cut with (:meth:`RH20TScene.sample`), recorded as the data set's config
    crop = {"num_points": int(num_points), "low": None if low is None else list(low),
            "high": None if high is None else list(high), "table_z": table_z, "min_depth": min_depth,
            "max_depth": max_depth, "image_size": image_size}
    config = {"source": "rh20t", "scenes": [s.scene_dir.name for s in scenes], "interval_ms": int(interval_ms),
              "num_views": V, "frame": frame, "shard_size": int(shard_size), **crop}
    descriptions = dict(task_descriptions or {})
    writer = ShardedDatasetWriter(out_dir, config=config, seed=None, num_samples=len(plan), shard_size=shard_size,
                                  tasks=[{"name": n, "descriptions": list(descriptions.get(n, []))} for n in task_names],
                                  layout={"source": "rh20t", "order": "scene-major, then time"})

    def make(index: int, pbar: Any) -> tuple[TensorDict, dict[str, Any]]:
        start, stop = writer.shard_range(index)
        rows, prov = [], []
        for si, t in plan[start:stop]:
            s = scenes[si]
            rows.append(s.sample(t, **crop, serials=s.serials[:V], task_id=task_names.index(s.task)))
            prov.append({"scene": s.scene_dir.name, "timestamp": int(t)})
            pbar.update(1)
        return torch.stack(rows), {"samples": prov}

    return writer.build(make, desc="rh20t", progress=progress)
