"""``RerunLogger``: log clouds, images and camera frusta per step to a rerun ``.rrd`` file.

rerun is optional: it is imported when the logger is built, with an error naming the extra.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDictBase

from clar_rl.core import keys
from clar_rl.transforms._base import TensorDictTransform

def _import_rerun():
    try:
        import rerun as rr
    except ImportError as err:  # pragma: no cover - exercised only without the extra
        raise ImportError("RerunLogger needs rerun-sdk: pip install 'clar_rl[rerun]'") from err
    return rr


def _np(x: torch.Tensor) -> np.ndarray:
    return x.detach().cpu().numpy()


class RerunLogger(TensorDictTransform):
    """Log what the model sees to the ``.rrd`` file ``path``, under ``world/``, one rerun time step
    per env step: the cloud (coloured by rgb, else by height), each camera's frustum with its rgb
    and depth, the hand; ``cameras``: those logged (default: all under ``"cameras"``);
    ``env_index``: the env of a batch logged."""

    def __init__(self, path: str | Path, *, cameras: Sequence[str] | None = None, env_index: int = 0):
        super().__init__(in_keys=[], out_keys=[])
        rr = _import_rerun()
        self.rec = rr.RecordingStream("clar_rl")
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        self.rec.save(str(path))
        self.cameras = list(cameras) if cameras is not None else None
        self.env_index = env_index
        self._step_count = 0
        self.rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)

    def _row(self, td: TensorDictBase) -> TensorDictBase:
        while td.batch_dims > 0:
            td = td[self.env_index if td.batch_size[0] > self.env_index else 0]
        return td

    def log(self, tensordict: TensorDictBase, step: int | None = None) -> None:
        """Log one (possibly batched) tensordict at ``step`` (default: an internal counter)."""
        rr = _import_rerun()
        td = self._row(tensordict)
        self.rec.set_time("step", sequence=self._step_count if step is None else step)
        cloud = td.get(keys.POINT_CLOUD, None)
        if cloud is not None:
            c = _np(cloud)
            if c.shape[-1] >= 6:
                colors = (np.clip(c[:, 3:6], 0, 1) * 255).astype(np.uint8)
            else:
                z = c[:, 2]
                t = (z - z.min()) / max(float(z.max() - z.min()), 1e-6)
                colors = (np.stack([t, 0.3 + 0.4 * (1 - t), 1 - t], -1) * 255).astype(np.uint8)
            self.rec.log("world/point_cloud", rr.Points3D(c[:, :3], colors=colors, radii=0.003))
        cams = td.get(keys.CAMERAS, None)
        if cams is not None:
            for name in self.cameras or list(cams.keys()):
                self._log_camera(rr, name, cams.get(name))
        robot = td.get(keys.ROBOT_STATE, None)
        if robot is not None:
            self.rec.log("world/hand", rr.Points3D(_np(robot[:3])[None], colors=[255, 200, 0], radii=0.01))

    def _log_camera(self, rr, name: str, cam: TensorDictBase) -> None:
        base = f"world/cameras/{name}"
        extr = _np(cam.get(keys.EXTRINSICS)).astype(np.float64)
        K = _np(cam.get(keys.INTRINSICS)).astype(np.float64)
        self.rec.log(base, rr.Transform3D(translation=extr[:3, 3], mat3x3=extr[:3, :3]))
        depth = cam.get(keys.DEPTH, None)
        rgb = cam.get(keys.RGB, None)
        hw = (depth if depth is not None else rgb).shape[:2]
        # MuJoCo cameras look along -z with +y up: rerun's RUB convention
        self.rec.log(
            base,
            rr.Pinhole(image_from_camera=K, resolution=[hw[1], hw[0]], camera_xyz=rr.ViewCoordinates.RUB),
        )
        if rgb is not None:
            self.rec.log(f"{base}/rgb", rr.Image(_np(rgb)))
        if depth is not None:
            self.rec.log(f"{base}/depth", rr.DepthImage(_np(depth), meter=1.0))

    def _transform(self, tensordict: TensorDictBase) -> TensorDictBase:
        self.log(tensordict)
        self._step_count += 1
        return tensordict

    def close(self) -> None:
        """Flush the recording to disk."""
        self.rec.flush()

    def __getstate__(self):
        raise TypeError("RerunLogger holds a recording stream: add it to the parent (batched) env, not to workers")


def _attention_colors(values: np.ndarray) -> np.ndarray:
    """(N,) -> (N, 3) uint8: dark blue (low) to yellow (high), normalised per call."""
    t = (values - values.min()) / max(float(values.max() - values.min()), 1e-12)
    return (np.stack([t, 0.2 + 0.7 * t, 1.0 - t], -1) * 255).astype(np.uint8)


def log_attention_maps(rec, model, batch: TensorDictBase, *, index: int = 0, view: int = 0, prefix: str = "attention") -> None:
    """Log ``model.attention_maps`` (``CLARPretrainer``) of one sample of ``batch`` under ``prefix``:
    ``cloud``, ``patches`` (coloured by received attention), ``image`` with ``image/centers`` and
    ``image/samples`` (the deformable sampling points, radius ~ weight)."""
    rr = _import_rerun()
    maps = model.attention_maps(batch[index : index + 1], view=view)
    pts = _np(batch.get(keys.POINT_CLOUD)[index, :, :3]).astype(np.float32)
    rec.log(f"{prefix}/cloud", rr.Points3D(pts, colors=[160, 160, 160], radii=0.002))
    centers = _np(maps["centers"][0]).astype(np.float32)
    att = _np(maps["patch_attention"][0]).astype(np.float64)
    rec.log(f"{prefix}/patches", rr.Points3D(centers, colors=_attention_colors(att), radii=0.012))
    if "sample_uv" not in maps:
        return
    rgb = batch.get((keys.VIEWS, keys.RGB), None)
    if rgb is not None:
        rec.log(f"{prefix}/image", rr.Image(_np(rgb[index, int(maps["view"][0])])))
    valid = _np(maps["valid"][0]).astype(bool)
    ref = _np(maps["ref_uv"][0])[valid]
    rec.log(f"{prefix}/image/centers", rr.Points2D(ref, colors=[255, 60, 60], radii=1.5))
    uv = _np(maps["sample_uv"][0])[valid].reshape(-1, 2)
    w = _np(maps["sample_weight"][0])[valid].reshape(-1)
    rec.log(f"{prefix}/image/samples", rr.Points2D(uv, colors=[60, 220, 255], radii=0.5 + 3.0 * w))
