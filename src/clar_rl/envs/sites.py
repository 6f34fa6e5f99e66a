"""Drawing MuJoCo sites the way MuJoCo's own renderer does.

MuJoCo's OpenGL renderer, with its default visual options (``mjvOption.sitegroup = [1, 1, 1, 0, 0,
0]``), draws every site of groups 0-2 whose ``rgba`` alpha is above 0 as an opaque primitive that
writes depth. In MetaWorld that is the task's goal marker (an opaque 1-2 cm sphere in reach,
lever-pull, shelf-place, ...) and small spheres on the arm and fingers, so the clouds of every
published MetaWorld point-cloud result (Lift3D, DP3, CLAR) contain them. mujoco-warp's ray tracer
draws geoms only; :class:`~clar_rl.envs._scene.WarpScene` therefore renders a *render model*: the
physics model plus one geom per drawn site, appended after the model's own geoms (same type, size,
colour and material as the site; ``contype = conaffinity = 0``). Its poses are copied from the
simulation every render (``geom_xpos/geom_xmat`` of the physics geoms, ``site_xpos/site_xmat`` of the
sites), so the render model never runs physics and the physics model is never changed.

Which pose is drawn: MetaWorld edits ``site_pos`` at reset (reach's goal) and moves its target
sites every step with ``_set_pos_site`` (a write to ``data.site_xpos``), then calls ``mj_forward``,
which recomputes ``site_xpos`` from ``site_pos`` and the body poses; MuJoCo's renderer draws what
``data.site_xpos`` holds when it is called after a step, i.e. that kinematic pose, and so do we.

Segmentation labels a site pixel ``ngeom + site_id`` (geoms keep ``[0, ngeom)``, a miss is -1),
so sites can be told from geoms (``label >= ngeom``) and dropped.
"""

from __future__ import annotations

import threading
import weakref
from collections.abc import Sequence
from dataclasses import dataclass

import mujoco
import numpy as np

__all__ = [
    "MUJOCO_SITEGROUP",
    "NO_SITES",
    "SiteGeoms",
    "check_sitegroup",
    "drawn_site_ids",
    "model_source",
    "register_model_source",
    "site_geoms",
]

#: MuJoCo's default ``mjvOption.sitegroup``: sites of groups 0, 1, 2 are drawn.
MUJOCO_SITEGROUP: tuple[int, ...] = (1, 1, 1, 0, 0, 0)
#: Draw no sites (geoms only).
NO_SITES: tuple[int, ...] = (0, 0, 0, 0, 0, 0)

_NGROUP = mujoco.mjNGROUP  # 6
# site types MuJoCo draws, each also a geom type mujoco-warp traces
_SITE_TYPES = {int(getattr(mujoco.mjtGeom, f"mjGEOM_{t}"))
               for t in ("SPHERE", "CAPSULE", "ELLIPSOID", "CYLINDER", "BOX")}


def check_sitegroup(sitegroup: Sequence[int] | None) -> tuple[int, ...]:
    """``sitegroup`` as MuJoCo's 6 on/off flags (``mjvOption.sitegroup``), validated.

    ``None`` means MuJoCo's default, :data:`MUJOCO_SITEGROUP`. Raises ``ValueError`` for anything
    that is not 6 flags of 0/1 (``[1, 1, 1, 0, 0, 0]`` draws groups 0-2; ``[0, 0, 0, 0, 0, 0]`` none).
    """
    if sitegroup is None:
        return MUJOCO_SITEGROUP
    flags = [] if isinstance(sitegroup, (str, bytes)) else list(sitegroup)
    if len(flags) != _NGROUP or any(isinstance(f, float) and not float(f).is_integer() for f in flags) or any(
        int(f) not in (0, 1) for f in flags
    ):
        raise ValueError(
            f"sitegroup must be {_NGROUP} flags of 0/1, one per site group as in MuJoCo's mjvOption.sitegroup "
            f"(default {list(MUJOCO_SITEGROUP)}: groups 0-2 drawn; {list(NO_SITES)}: no sites), got {sitegroup!r}"
        )
    return tuple(int(f) for f in flags)


def drawn_site_ids(model: mujoco.MjModel, sitegroup: Sequence[int] = MUJOCO_SITEGROUP) -> np.ndarray:
    """Ids of the sites MuJoCo's renderer draws under ``sitegroup``: group on, alpha > 0. ``(S,) int``."""
    flags = np.asarray(sitegroup, dtype=bool)
    groups = np.clip(model.site_group, 0, _NGROUP - 1)
    on = flags[groups] & (model.site_group >= 0) & (model.site_group < _NGROUP) & (model.site_rgba[:, 3] > 0)
    return np.nonzero(on)[0].astype(np.int64)


@dataclass(frozen=True, eq=False)
class SiteGeoms:
    """A render model that draws a physics model's sites as extra geoms.

    Attributes:
        model: the render ``MjModel``: geoms ``[0, ngeom)`` are the physics model's (same order, type,
            size, mesh, material, colour), geom ``ngeom + k`` draws site ``site_ids[k]``.
        site_ids: ``(S,) int64`` physics site id of each appended geom.
    """

    model: mujoco.MjModel
    site_ids: np.ndarray


# Held weakly (an entry goes with its model): the XML path of each registered model, and the render
# models built for it, per sitegroup.
_SOURCES: weakref.WeakKeyDictionary[mujoco.MjModel, str] = weakref.WeakKeyDictionary()
_BUILT: weakref.WeakKeyDictionary[mujoco.MjModel, dict[tuple[int, ...], SiteGeoms]] = weakref.WeakKeyDictionary()
_LOCK = threading.Lock()


def register_model_source(model: mujoco.MjModel, xml_path: str) -> None:
    """Record the XML file ``model`` was compiled from, so a scene can rebuild it with site geoms.

    Every MetaWorld model clar_rl builds is registered (``task_model``, the envs' own models); call
    this for a model of your own (or pass ``spec=`` to :class:`~clar_rl.envs._scene.WarpScene`). The
    model is held weakly. A model edited after compilation is fine: what a renderer reads of its
    geoms, cameras, lights and materials is copied from it (:func:`site_geoms`).
    """
    with _LOCK:
        _SOURCES[model] = str(xml_path)


def model_source(model: mujoco.MjModel) -> str | None:
    """The XML path registered for ``model`` (:func:`register_model_source`), or ``None``."""
    with _LOCK:
        return _SOURCES.get(model)


def site_geoms(
    model: mujoco.MjModel,
    sitegroup: Sequence[int] = MUJOCO_SITEGROUP,
    *,
    spec: mujoco.MjSpec | None = None,
) -> SiteGeoms | None:
    """The render model drawing the sites of ``sitegroup`` of the physics model ``model`` (any
    instance: poses arrive with every render); ``None`` when no site is drawn. ``spec``: the
    ``MjSpec`` ``model`` was compiled from (copied, never edited), not needed for models registered
    with :func:`register_model_source` (every MetaWorld task model). ``ValueError`` when sites are
    to be drawn but no spec is known, or the spec does not compile to ``model``'s geoms."""
    flags = tuple(sitegroup)
    ids = drawn_site_ids(model, flags)
    if ids.size == 0:
        return None
    if spec is None:
        with _LOCK:
            cached = _BUILT.get(model, {}).get(flags)
        if cached is not None:
            return cached
        path = model_source(model)
        if path is None:
            names = [model.site(int(i)).name or f"#{int(i)}" for i in ids[:5]]
            raise ValueError(
                f"this model has {ids.size} site(s) that MuJoCo's renderer draws under sitegroup={list(flags)} "
                f"(e.g. {names}); drawing them needs the model's MjSpec: pass spec=mujoco.MjSpec.from_file(path) "
                f"(or from_string), register the XML with clar_rl.envs.sites.register_model_source(model, path), "
                f"or draw geoms only with sitegroup={list(NO_SITES)}"
            )
        out = _build(model, mujoco.MjSpec.from_file(path), ids, flags)
        with _LOCK:
            _BUILT.setdefault(model, {})[flags] = out
        return out
    return _build(model, spec.copy(), ids, flags)


def _build(model: mujoco.MjModel, spec: mujoco.MjSpec, ids: np.ndarray, flags: tuple[int, ...]) -> SiteGeoms:
    # One static (unnamed) body, appended last to the world, holds the site geoms: MuJoCo numbers
    # geoms in body order, so the physics geoms keep their ids and the site geoms come after them.
    holder = spec.worldbody.add_body()
    for sid in ids:
        sid = int(sid)
        kind = int(model.site_type[sid])
        if kind not in _SITE_TYPES:
            raise ValueError(f"site {model.site(sid).name!r} has type {kind}, which MuJoCo does not draw as a site")
        g = holder.add_geom()
        g.type = mujoco.mjtGeom(kind)
        g.size = np.asarray(model.site_size[sid], dtype=np.float64)
        g.rgba = np.asarray(model.site_rgba[sid], dtype=np.float64)
        g.group = int(model.site_group[sid])
        g.contype = 0
        g.conaffinity = 0
        g.mass = 0.0
        matid = int(model.site_matid[sid])
        if matid >= 0:
            g.material = model.material(matid).name
    render = spec.compile()
    ngeom = model.ngeom
    same = (render.ngeom - ids.size, render.ncam, render.nlight, render.nmesh, render.nmat, render.ntex)
    have = (ngeom, model.ncam, model.nlight, model.nmesh, model.nmat, model.ntex)
    if same != have or not (
        np.array_equal(render.geom_type[:ngeom], model.geom_type)
        and np.array_equal(render.geom_dataid[:ngeom], model.geom_dataid)
    ):
        raise ValueError(
            f"the spec does not compile to this model (geoms, cameras, lights, meshes, materials, textures: "
            f"{same} vs {have}, or other geom types): pass the model's own spec"
        )
    # The model may have been edited after it was compiled (MetaWorld's reset edits, a builder's
    # camera fovy): what the renderer reads of geoms, cameras, lights and materials comes from it.
    for name in dir(model):
        if not name.startswith(("geom_", "cam_", "light_", "mat_")):
            continue
        src = getattr(model, name)
        if not isinstance(src, np.ndarray):
            continue
        dst = getattr(render, name)
        if name.startswith("geom_"):
            dst[:ngeom] = src
        else:
            dst[...] = src
    return SiteGeoms(model=render, site_ids=ids)
