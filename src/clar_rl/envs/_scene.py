"""A batched mujoco-warp render scene for one MuJoCo model.

Physics of the CPU envs stays on MuJoCo's C engine; only rendering runs here. Each env writes the
world-frame poses of its geoms, cameras and lights (``render_state``, see ``clar_rl.core.keys``) into its
tensordict; :meth:`WarpScene.render` copies a whole batch of those poses into the worlds of ONE
mujoco-warp ``Data`` and ray-traces every camera of every world in one launch. Kinematics are never
run on the device, so whatever MetaWorld edited in its model at reset (``body_pos`` of fixtures,
``site_pos``) is already folded into the poses the env sent.

The scene runs on ``cuda`` when Warp sees a GPU and on Warp's ``cpu`` device otherwise; outputs are
torch tensors on that device. Sites are drawn as MuJoCo's renderer draws them (:mod:`clar_rl.envs.sites`).
"""

from __future__ import annotations

import contextlib
import copy
import math
import os
import threading
from collections.abc import Collection, Sequence
from typing import Any
from concurrent.futures import ThreadPoolExecutor

import mujoco
import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

from clar_rl.core import keys
from clar_rl.envs.sites import MUJOCO_SITEGROUP, site_geoms
from clar_rl.ops import camera_extrinsics, fovy_intrinsics

__all__ = ["IMAGE_KINDS", "WarpScene", "camera_names", "normalize_cameras", "resolve_cameras", "default_render_device", "render_state_from_data"]

#: The ``render_state`` keys, each also the name of the ``MjData`` (and mujoco-warp ``Data``) field it
#: holds: ``(n<geom|cam|light|site>, 3)`` positions / directions, ``(n..., 3, 3)`` rotations (``*_xmat``).
RENDER_KEYS = (keys.GEOM_XPOS, keys.GEOM_XMAT, keys.CAM_XPOS, keys.CAM_XMAT, keys.LIGHT_XPOS, keys.LIGHT_XDIR,
               keys.SITE_XPOS, keys.SITE_XMAT)


def pose_shape(key: str) -> tuple[int, ...]:
    """The trailing shape of one row of the ``render_state`` field ``key``: (3, 3) or (3,)."""
    return (3, 3) if key.endswith("xmat") else (3,)


# Held while a render context is created and while it renders for the first time. Warp's ``@wp.func``
# decorator (warp 1.19) registers a new function in a module-wide dict under its qualified name and
# then returns what that dict holds, so two threads declaring closures of one name at once can each
# get the other's. mujoco-warp declares its megakernel's closures in a context's first ``render``
# (``cast_ray`` for camera rays and, with ``first_hit=True``, for shadow rays): sub-scenes rendering
# for the first time in parallel sometimes got a megakernel whose camera rays were the any-hit
# shadow cast, so every mesh hit had depth 0 (primitives the first hit found) for the scene's life.
_WARP_DECLARE_LOCK = threading.Lock()
_GEOM_GROUPS = (0, 1, 2)  # the geom groups drawn: MuJoCo's viewer default
#: The images a :class:`WarpScene` renders (``images=``), named by their output keys.
IMAGE_KINDS = (keys.RGB, keys.DEPTH, keys.SEGMENTATION)


def _warp():
    import warp as wp

    wp.config.quiet = True
    return wp


def camera_names(mj_model: mujoco.MjModel) -> list[str]:
    """Names of the model's cameras, in MuJoCo id order."""
    return [mj_model.camera(i).name for i in range(mj_model.ncam)]


def normalize_cameras(cameras: Any, name: str = "cameras") -> tuple[str, ...]:
    """The one normalisation of ``cameras``: a name or a sequence of distinct names -> a tuple
    (``ValueError`` naming ``name`` for none, a non-name or a repeated one)."""
    cams = (cameras,) if isinstance(cameras, str) else tuple(cameras or ())
    if not cams:
        raise ValueError(f"{name} is empty: name at least one camera, e.g. {name}=[corner]")
    bad = [c for c in cams if not isinstance(c, str)]
    if bad:
        raise ValueError(f"{name} must be camera names, got {list(cams)!r}")
    dup = sorted({c for c in cams if cams.count(c) > 1})
    if dup:
        raise ValueError(f"{name}={list(cams)} lists {dup} more than once: cameras must be distinct")
    return cams


def resolve_cameras(mj_model: mujoco.MjModel, cameras: str | Sequence[str]) -> list[int]:
    """Camera ids for ``cameras`` (:func:`normalize_cameras`); an unknown name raises ``ValueError``
    listing the valid names."""
    cameras, valid = normalize_cameras(cameras), camera_names(mj_model)
    for name in cameras:
        if name not in valid:
            raise ValueError(f"unknown camera {name!r}; valid cameras of this model: {valid}")
    return [valid.index(name) for name in cameras]


def default_render_device() -> str:
    """``"cuda"`` when Warp can use a GPU, else ``"cpu"``: where scenes render and warp envs step by default."""
    return "cuda" if _warp().is_cuda_available() else "cpu"


def _torch_device(wp_device) -> torch.device:
    return torch.device("cuda", wp_device.ordinal) if wp_device.is_cuda else torch.device("cpu")


class WarpScene:
    """Ray-traced RGB, metric depth and segmentation of ``cameras`` for a batch of worlds.

    Args:
        mj_model: the task's model (any instance: per-env edits arrive through the poses).
        cameras: camera names, rendered in this order.
        height, width: image size in pixels (same for every camera).
        images: which images to produce, any of :data:`IMAGE_KINDS`.
        device: ``"cuda"``, ``"cuda:N"``, ``"cpu"`` or ``None`` (GPU if Warp sees one).
        nworld: initial number of worlds; :meth:`render` re-sizes for other batch sizes.
        sitegroup: site groups to draw, MuJoCo's ``mjvOption.sitegroup`` (6 flags of 0/1; default
            groups 0-2; ``(0,) * 6``: none). Drawn sites need ``site_xpos``/``site_xmat`` in
            ``render_state`` (:mod:`clar_rl.envs.sites`).
        spec: the ``MjSpec`` ``mj_model`` was compiled from, to draw its sites (not needed for
            registered models: :func:`clar_rl.envs.sites.site_geoms`).
        threads: CPU only: render with this many threads (default: the cores, at most 8). Warp's CPU
            kernels run on one core but release the GIL, so chunks of worlds (or, for one world,
            groups of cameras) are rendered by sub-scenes in parallel, bit-identical to
            ``threads=1`` (bench/results/code_comment_figures.md).

    Geom groups 0-2 are drawn (MuJoCo's viewer default), meshes two-sided: the Sawyer's arm,
    pedestal and head meshes are open shells, and with back-face culling a world-mounted camera
    sees through them to the table or floor (8-67 pixels of a 128 px MetaWorld camera), which a
    depth sensor would not.

    Images: rgb ``(B, H, W, 3) uint8``, depth ``(B, H, W)`` metres along the camera axis (0: a miss),
    segmentation ``(B, H, W) int32``: geom id, ``ngeom + site id`` for a site (:attr:`site_label_offset`),
    -1 for a miss.
    """

    def __init__(
        self,
        mj_model: mujoco.MjModel,
        cameras: str | Sequence[str],
        height: int = 128,
        width: int = 128,
        *,
        images: Collection[str] = (keys.RGB, keys.DEPTH),
        device: str | None = None,
        nworld: int = 1,
        threads: int | None = None,
        sitegroup: Sequence[int] = MUJOCO_SITEGROUP,
        spec: mujoco.MjSpec | None = None,
    ):
        if height <= 0 or width <= 0:
            raise ValueError(f"image size must be positive, got height={height}, width={width}")
        if not images or any(k not in IMAGE_KINDS for k in images) or len(set(images)) != len(images):
            raise ValueError(f"images must name distinct images of {IMAGE_KINDS}, at least one; got {images!r}")
        self.images = tuple(k for k in IMAGE_KINDS if k in images)
        self.mj_model = mj_model
        self.camera_ids = resolve_cameras(mj_model, cameras)
        self.cameras = [camera_names(mj_model)[i] for i in self.camera_ids]
        self.height, self.width = int(height), int(width)
        self.rgb, self.depth, self.segmentation = (k in self.images for k in IMAGE_KINDS)
        self.sitegroup, self._spec = tuple(sitegroup), spec
        self.sites = site_geoms(mj_model, self.sitegroup, spec=spec)
        self._render_mjm, self._render_groups = self._render_model()
        for cid in self.camera_ids:
            if mj_model.cam_projection[cid] != mujoco.mjtProjection.mjPROJ_PERSPECTIVE:
                raise ValueError(f"camera {camera_names(mj_model)[cid]!r} is not a perspective camera")
            if mj_model.cam_sensorsize[cid, 1] != 0:
                # mujoco-warp then uses the sensor intrinsics; we only model fovy cameras.
                raise NotImplementedError("cameras with sensorsize/intrinsic are not supported yet")
        wp = _warp()
        self._wp_device = wp.get_device(device or default_render_device())
        self.device = _torch_device(self._wp_device)
        self._cam_ids_t = torch.as_tensor(self.camera_ids, device=self.device)
        self._site_ids_t = torch.as_tensor(self.site_ids, dtype=torch.int32, device=self.device)
        fovy = torch.as_tensor(mj_model.cam_fovy[self.camera_ids], dtype=torch.float32)
        self.intrinsics = fovy_intrinsics(fovy, self.height, self.width).to(self.device)  # (C, 3, 3)
        self._nworld = 0
        cpu = not self._wp_device.is_cuda
        self.threads = max(1, int(threads if threads is not None else min(os.cpu_count() or 1, 8))) if cpu else 1
        self._subs: dict[tuple, WarpScene] = {}
        self._pool: ThreadPoolExecutor | None = None
        self._bound: _RenderTarget | None = None  # render context over an external Data (render_data)
        self._data_views_cache: tuple | None = None  # (Data, nworld, views) of the last in-place render with sites
        self._resize(max(int(nworld), 1))

    # ------------------------------------------------------------------ device state
    @property
    def site_label_offset(self) -> int:
        """Segmentation label of site 0: a pixel labelled ``l >= site_label_offset`` shows site
        ``l - site_label_offset`` (the model's ``ngeom``)."""
        return int(self.mj_model.ngeom)

    @property
    def site_ids(self) -> list[int]:
        """Ids of the sites this scene draws (empty when none is)."""
        return [] if self.sites is None else [int(i) for i in self.sites.site_ids]

    def _render_model(self) -> tuple[mujoco.MjModel, list[int]]:
        """The model the renderer sees, and the geom groups it draws.

        Without sites it is the model itself. With sites it is a private copy of the site render
        model whose groups say only "drawn" (0) or not (1): the physics geoms of the enabled groups
        and every site geom are drawn, whatever the sites' own groups.
        """
        if self.sites is None:
            return self.mj_model, list(_GEOM_GROUPS)
        render = copy.deepcopy(self.sites.model)
        ngeom = self.mj_model.ngeom
        drawn = np.isin(self.mj_model.geom_group, _GEOM_GROUPS)
        render.geom_group[:ngeom] = np.where(drawn, 0, 1)
        render.geom_group[ngeom:] = 0
        return render, [0]

    def _resize(self, nworld: int) -> None:
        wp = _warp()
        import mujoco_warp as mjw

        with _WARP_DECLARE_LOCK, wp.ScopedDevice(self._wp_device):
            if not hasattr(self, "_m"):
                self._m = mjw.put_model(self._render_mjm)
            self._d = mjw.make_data(self._render_mjm, nworld=nworld)
        self._own = _RenderTarget(self, self._m, self._d, nworld)
        to_t = wp.to_torch
        ngeom = self.mj_model.ngeom
        geom_xpos, geom_xmat = to_t(self._d.geom_xpos), to_t(self._d.geom_xmat)
        # (destination view, render_state key, rows of the source to take: None = all)
        self._copies = [(geom_xpos[:, :ngeom], keys.GEOM_XPOS, None), (geom_xmat[:, :ngeom], keys.GEOM_XMAT, None)]
        self._copies += [(to_t(getattr(self._d, k)), k, None) for k in (keys.CAM_XPOS, keys.CAM_XMAT, keys.LIGHT_XPOS,
                                                                         keys.LIGHT_XDIR)]
        if self.sites is not None:
            rows = torch.as_tensor(self.sites.site_ids, device=self.device)
            self._copies += [(geom_xpos[:, ngeom:], keys.SITE_XPOS, rows), (geom_xmat[:, ngeom:], keys.SITE_XMAT, rows)]
        self._nworld = nworld

    @property
    def nworld(self) -> int:
        return self._nworld

    # ------------------------------------------------------------------ rendering
    def render(self, render_state: TensorDictBase) -> TensorDict:
        """Render every camera of every world of ``render_state`` (batch ``(*B,)``, ``()`` for one env:
        the :data:`RENDER_KEYS` world poses, the site poses only where this scene draws sites).
        Returns a ``(*B,)`` TensorDict on the scene's device: ``<camera>/{rgb, depth, segmentation,
        intrinsics, extrinsics}`` for the enabled outputs."""
        batch = tuple(render_state.batch_size)
        n = math.prod(batch)
        if n == 0:
            raise ValueError("render_state has an empty batch")
        flat = render_state.reshape(n)
        if self.threads > 1 and (n > 1 or len(self.cameras) > 1):
            return self._render_threaded(flat).reshape(batch)
        return self._render_flat(flat).reshape(batch)

    def render_data(self, warp_model, warp_data, nworld: int, *, run=None) -> TensorDict:
        """Render every camera of every world of a mujoco-warp ``Data`` where it lies (no pose copy),
        e.g. a ``MetaWorldWarpEnv``'s after its kinematics: ``(nworld,)`` images as :meth:`render`.
        ``warp_model``/``warp_data`` must be of this scene's model (per-world ``body_pos`` edits are
        fine) and on its device. The first call for a ``Data`` builds a render context of ``nworld``
        worlds for it, kept for later calls.

        ``run(fn)``: the simulation's ordering of Warp work with torch's stream (``MetaWorldWarpEnv``'s):
        calls ``fn(stream)`` once, ordered with torch's current stream, on which the images are read."""
        m = self.mj_model
        if (warp_data.geom_xpos.shape[1], warp_data.cam_xpos.shape[1], warp_data.light_xpos.shape[1]) != (
                m.ngeom, m.ncam, m.nlight):
            raise ValueError(
                f"render_data: the Data has {warp_data.geom_xpos.shape[1]} geoms, {warp_data.cam_xpos.shape[1]} "
                f"cameras, {warp_data.light_xpos.shape[1]} lights; this scene's model has {m.ngeom}, {m.ncam}, "
                f"{m.nlight}: it is not the same model"
            )
        if str(warp_data.geom_xpos.device) != str(self._wp_device):
            raise ValueError(f"render_data: the Data is on {warp_data.geom_xpos.device}, this scene renders on "
                             f"{self._wp_device}")
        if self.sites is not None:
            # the site geoms live only in this scene's render model: copy the simulation's poses
            # into its Data (on torch's current stream) and render that
            return self._render_flat(self._data_views(warp_data, int(nworld)))
        target = self._bound
        if target is None or target.d is not warp_data or target.nworld != int(nworld):
            target = self._bound = _RenderTarget(self, warp_model, warp_data, int(nworld))
        (run or (lambda fn: fn(None)))(lambda stream: target.launch())
        return target.read()

    def _data_views(self, warp_data, nworld: int) -> TensorDict:
        """Torch views (no copies) of a mujoco-warp ``Data``'s poses, as a ``(nworld,)`` render_state."""
        cached = self._data_views_cache
        if cached is not None and cached[0] is warp_data and cached[1] == nworld:
            return cached[2]
        views = TensorDict({k: _warp().to_torch(getattr(warp_data, k))[:nworld] for k in RENDER_KEYS},
                           batch_size=[nworld], device=self.device)
        self._data_views_cache = (warp_data, nworld, views)
        return views

    def _sub_scene(self, key: tuple, cameras: list[str], nworld: int) -> WarpScene:
        if key not in self._subs:
            self._subs[key] = WarpScene(self.mj_model, cameras, self.height, self.width, images=self.images,
                                        device=str(self._wp_device), nworld=nworld, threads=1,
                                        sitegroup=self.sitegroup, spec=self._spec)
        return self._subs[key]

    def _render_threaded(self, flat: TensorDictBase) -> TensorDict:
        """Split (worlds, or cameras for a single world) over ``threads`` sub-scenes."""
        n = flat.batch_size[0]
        if self._pool is None:
            self._pool = ThreadPoolExecutor(self.threads, thread_name_prefix="warp-render")
        if n > 1:
            k = min(self.threads, n)
            bounds = [round(i * n / k) for i in range(k + 1)]
            jobs = [(self._sub_scene(("w", i), self.cameras, bounds[i + 1] - bounds[i]), flat[bounds[i] : bounds[i + 1]])
                    for i in range(k)]
        else:
            k = min(self.threads, len(self.cameras))
            jobs = [(self._sub_scene(("c", i), self.cameras[i::k], 1), flat) for i in range(k)]
        parts = list(self._pool.map(lambda job: job[0]._render_flat(job[1]), jobs))
        if n > 1:
            return torch.cat(parts, dim=0)
        out = TensorDict({}, batch_size=flat.batch_size, device=self.device)
        for part in parts:
            out.update(part)
        return out.select(*self.cameras)

    def _render_flat(self, flat: TensorDictBase) -> TensorDict:
        """Render ``flat`` (batch ``(n,)``) with this scene's own device data, in one launch."""
        n = flat.batch_size[0]
        if n != self._nworld:
            self._resize(n)
        for view, key, rows in self._copies:
            src = flat.get(key, None)
            if src is None:
                if key in (keys.LIGHT_XPOS, keys.LIGHT_XDIR) and view.shape[1] == 0:
                    continue
                needed = [k for _, k, _ in self._copies]
                if key in (keys.SITE_XPOS, keys.SITE_XMAT):
                    raise KeyError(f"render_state lacks {key!r}: this scene draws {len(self.site_ids)} site(s) "
                                   f"(sitegroup={list(self.sitegroup)}) and needs {needed}; write it with site poses, "
                                   f"or render geoms only with sitegroup=[0, 0, 0, 0, 0, 0]")
                raise KeyError(f"render_state lacks {key!r}; it needs {needed}")
            if rows is not None:
                # rows live on the scene's device; a CPU-physics render_state is indexed where it lies
                src = src.reshape(n, *src.shape[-(view.dim() - 1):]).index_select(1, rows.to(src.device))
            view.copy_(src.reshape(view.shape), non_blocking=True)
        self._own.launch(on_torch_stream=True)
        return self._own.read()

    def __repr__(self) -> str:
        return (
            f"WarpScene(cameras={self.cameras}, size={self.height}x{self.width}, images={list(self.images)}, "
            f"sites={len(self.site_ids)}, device={self.device}, nworld={self._nworld})"
        )


class _RenderTarget:
    """A mujoco-warp render context over one ``Data`` (the scene's own, or a simulation's), with torch
    views of its image buffers; :meth:`launch` ray-traces every camera of every world at once."""

    def __init__(self, scene: WarpScene, warp_model, warp_data, nworld: int) -> None:
        wp = _warp()
        import mujoco_warp as mjw

        self.scene, self.m, self.d, self.nworld = scene, warp_model, warp_data, int(nworld)
        with _WARP_DECLARE_LOCK, wp.ScopedDevice(scene._wp_device):
            self.rc = mjw.create_render_context(
                scene._render_mjm,
                nworld=self.nworld,
                cam_res=(scene.width, scene.height),
                render_rgb=scene.rgb,
                render_depth=scene.depth,
                # with depth, segmentation is always rendered: the consistency check needs it
                render_seg=scene.segmentation or scene.depth,
                cam_active=list(scene.camera_ids),
                enabled_geom_groups=scene._render_groups,
                enable_backface_culling=False,  # open mesh shells stay solid (WarpScene's docstring)
            )
        self.rendered = False  # this context's first render declares Warp code: under the lock
        to_t = wp.to_torch
        self.depth = to_t(self.rc.depth_data) if scene.depth else None
        self.rgb = to_t(self.rc.rgb_data) if scene.rgb else None
        self.seg = to_t(self.rc.seg_data) if (scene.segmentation or scene.depth) else None
        self.cam_xpos = to_t(warp_data.cam_xpos)
        self.cam_xmat = to_t(warp_data.cam_xmat)
        self._adr_cache: dict[str, list[int]] = {}

    def launch(self, *, on_torch_stream: bool = False) -> None:
        """The Warp launches of one render: on Warp's current stream of the device, or, with
        ``on_torch_stream`` on CUDA, on torch's current stream (ordered after the pose copies that
        torch made into this target's Data and before torch reads the images)."""
        wp = _warp()
        import mujoco_warp as mjw

        first = _WARP_DECLARE_LOCK if not self.rendered else contextlib.nullcontext()
        stream = contextlib.nullcontext()
        if on_torch_stream and self.scene._wp_device.is_cuda:
            stream = wp.ScopedStream(wp.stream_from_torch(torch.cuda.current_stream(self.scene.device)))
        with first, wp.ScopedDevice(self.scene._wp_device), stream:
            mjw.refit_bvh(self.m, self.d, self.rc)
            mjw.render(self.m, self.d, self.rc)
        self.rendered = True

    def read(self) -> TensorDict:
        """The images of the last render, checked, as torch tensors (torch's current stream)."""
        sc, n = self.scene, self.nworld
        if sc.depth:
            self._check_consistent()
        batch = (n,)
        out = TensorDict({}, batch_size=batch, device=sc.device)
        hw = sc.height * sc.width
        cam_xpos = self.cam_xpos[:n, sc._cam_ids_t]  # (n, C, 3)
        cam_xmat = self.cam_xmat[:n, sc._cam_ids_t]  # (n, C, 3, 3)
        extr = camera_extrinsics(cam_xpos, cam_xmat)  # (n, C, 4, 4)
        for c, name in enumerate(sc.cameras):
            cam = {}
            if sc.depth:
                adr = self._adr("depth")[c]
                cam[keys.DEPTH] = self.depth[:n, adr : adr + hw].reshape(*batch, sc.height, sc.width).clone()
            if sc.rgb:
                adr = self._adr("rgb")[c]
                # packed little-endian ARGB uint32 -> bytes (b, g, r, a)
                packed = self.rgb[:n, adr : adr + hw].contiguous().view(torch.uint8).reshape(n, hw, 4)
                cam[keys.RGB] = packed[..., [2, 1, 0]].reshape(*batch, sc.height, sc.width, 3)
            if sc.segmentation:
                adr = self._adr("seg")[c]
                seg = self.seg[:n, adr : adr + hw, 0].reshape(*batch, sc.height, sc.width).clone()
                if sc.sites is not None:  # render geom ngeom + k draws site site_ids[k]
                    ngeom = sc.site_label_offset
                    is_site = seg >= ngeom
                    seg[is_site] = ngeom + sc._site_ids_t[seg[is_site] - ngeom]
                cam[keys.SEGMENTATION] = seg
            cam[keys.INTRINSICS] = sc.intrinsics[c].expand(*batch, 3, 3).clone()
            cam[keys.EXTRINSICS] = extr[:, c].reshape(*batch, 4, 4)
            out[name] = TensorDict(cam, batch_size=batch, device=sc.device)
        return out

    def _check_consistent(self) -> None:
        """Raise if any pixel is a hit (segmentation >= 0) with depth 0, or has depth without a hit.

        Both images come from the same ray, so they disagree only when the render itself is wrong
        (as a megakernel built with the shadow-ray cast gave: every mesh hit at depth 0). With
        depth and segmentation rendered for every camera, their buffers share one layout.
        """
        sc, n = self.scene, self.nworld
        hit = self.seg[:n, :, 0] >= 0  # (n, C*H*W)
        bad = hit != (self.depth[:n] > 0)
        if not bool(bad.any()):
            return
        per = bad.reshape(n, len(sc.cameras), -1).sum(-1)  # (n, C): cameras are laid out in order
        w, c = (int(i) for i in torch.nonzero(per)[0])
        cam = sc.cameras[c]
        zero_depth = int((hit & (self.depth[:n] == 0)).reshape(n, len(sc.cameras), -1)[w, c].sum())
        raise RuntimeError(
            f"WarpScene rendered an inconsistent image: camera {cam!r}, world {w}: {int(per[w, c])} of "
            f"{sc.height * sc.width} pixels disagree between depth and segmentation ({zero_depth} hits "
            f"with depth 0, {int(per[w, c]) - zero_depth} depths without a hit); {int((per > 0).sum())} "
            f"(world, camera) images are affected. The render context is corrupt and stays so: build a new "
            f"WarpScene; if this repeats, report it with your warp and mujoco-warp versions."
        )

    def _adr(self, which: str) -> list[int]:
        if which not in self._adr_cache:
            arr = {"rgb": self.rc.rgb_adr, "depth": self.rc.depth_adr, "seg": self.rc.seg_adr}[which]
            self._adr_cache[which] = [int(a) for a in arr.numpy()]
        return self._adr_cache[which]


def render_state_from_data(mj_data: mujoco.MjData) -> TensorDict:
    """World-frame poses of one ``MjData`` that a renderer needs, as a float32 ``render_state``
    tensordict (batch ``()``, copies)."""
    return TensorDict({k: torch.from_numpy(np.array(getattr(mj_data, k), dtype=np.float32).reshape(-1, *pose_shape(k)))
                       for k in RENDER_KEYS}, batch_size=())
