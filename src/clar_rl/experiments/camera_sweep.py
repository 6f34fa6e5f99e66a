"""Camera-robustness sweep: a trained BC run evaluated with its camera moved along a grid.

The run's evaluation camera is orbited about a target (:func:`clar_rl.ops.orbit_camera`): azimuth,
elevation, distance (a multiple of the base camera's) and field of view; every grid point runs the
same evaluation seeds (:func:`clar_rl.stages.bc.evaluate_run` with ``camera_poses``). Under
``out_dir``: ``points/<label>.json`` (one point's evaluation, read back by a resumed sweep),
``camera_sweep.md`` / ``.csv`` (success against offset, per task and over all episodes, 95 % Wilson
intervals) and ``camera_sweep.png`` (one panel per varied axis).
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from clar_rl.core import check_bool
from clar_rl.data.demo_cameras import default_target
from clar_rl.experiments.tables import interval_text, markdown_table, write_csv
from clar_rl.ops import CameraOffset, orbit_camera
from clar_rl.stages.bc import CHECKPOINT_KINDS, evaluate_run, run_checkpoint, wilson_interval
from clar_rl.storage.manifest import atomic_file, atomic_write_text

#: the grid's axes: ``CameraOffset`` field -> (its base value, its label in plots)
AXES: dict[str, tuple[float, str]] = {
    "azimuth_deg": (0.0, "azimuth offset (deg)"),
    "elevation_deg": (0.0, "elevation offset (deg)"),
    "distance_scale": (1.0, "distance (x base)"),
    "fovy_deg": (0.0, "fovy offset (deg)"),
}
GRIDS = ("axes", "product")


@dataclass
class CameraSweepConfig:
    """What to sweep (``recipes/config/camera_sweep.yaml``): ``run_dir``'s ``which`` checkpoint with
    ``camera`` (``None``: the run's one evaluation camera) orbited about ``target`` (world metres;
    ``None``: the workspace centre on the table, (0, 0.6, 0)) by each axis's values (offsets from the
    base camera; ``distance_scale`` a multiple of its distance), each axis alone (``grid=axes``) or
    their ``product``. ``episodes`` ... ``progress``: :func:`clar_rl.stages.bc.evaluate_run`'s
    (``None``: the run's). ``out_dir``: ``None``: ``<run_dir>/camera_sweep_<which>_<camera>``."""

    run_dir: str
    which: str = "best"
    camera: str | None = None
    target: Sequence[float] | None = None
    azimuth_deg: Sequence[float] = (-90.0, -60.0, -30.0, -15.0, 0.0, 15.0, 30.0, 60.0, 90.0)
    elevation_deg: Sequence[float] = (-15.0, 0.0, 15.0, 30.0)
    distance_scale: Sequence[float] = (0.8, 1.0, 1.25)
    fovy_deg: Sequence[float] = (-10.0, 0.0, 10.0)
    grid: str = "axes"
    episodes: int | None = None
    steps: int | None = None
    backend: str | None = None
    num_workers: int = 1
    render_device: str | None = None
    device: str = "auto"
    progress: bool = True
    out_dir: str | None = None
    extra: dict[str, Any] | None = field(default_factory=dict)  # recorded as is (e.g. the encoder's name)

    def __post_init__(self) -> None:
        if self.extra is None:
            self.extra = {}
        if not isinstance(self.extra, dict):
            raise ValueError(f"extra must be a mapping recorded with every point (e.g. extra={{encoder: clar_frozen}}), got {self.extra!r}")
        if self.which not in CHECKPOINT_KINDS:
            raise ValueError(f"which must be one of {', '.join(CHECKPOINT_KINDS)}, got {self.which!r}")
        self.progress = check_bool("progress", self.progress)
        if self.grid not in GRIDS:
            raise ValueError(f"grid must be one of {GRIDS}, got {self.grid!r}")
        if self.target is not None and len(self.target) != 3:
            raise ValueError(f"target must be 3 numbers (world metres), got {self.target!r}")
        for axis in AXES:
            if len(getattr(self, axis)) == 0:
                raise ValueError(f"{axis} needs at least one value (its base value {AXES[axis][0]} for none)")


def sweep_offsets(cfg: CameraSweepConfig) -> list[CameraOffset]:
    """The grid's points, in a stable order, without repeats (the base camera at most once)."""
    values = {axis: [float(v) for v in getattr(cfg, axis)] for axis in AXES}
    if cfg.grid == "product":
        points = [CameraOffset(**dict(zip(AXES, combo))) for combo in itertools.product(*values.values())]
    else:
        points = [CameraOffset(**{axis: v}) for axis, vals in values.items() for v in vals]
    return list(dict.fromkeys(points))


def base_camera_pose(tasks: Sequence[str], camera: str) -> tuple[torch.Tensor, torch.Tensor, float]:
    """``camera``'s pose ``(xpos (3,), xmat (3, 3) float64, fovy)`` in the tasks' models; ``ValueError``
    when the tasks place it differently (sweep them one at a time)."""
    from clar_rl.envs import task_model
    from clar_rl.transforms import model_camera_pose

    poses = {t: model_camera_pose(task_model(t), camera) for t in tasks}
    first_task, (xpos, xmat, fovy) = next(iter(poses.items()))
    for t, (p, m, f) in poses.items():
        if not (torch.allclose(p, xpos, atol=1e-9) and torch.allclose(m, xmat, atol=1e-9) and f == fovy):
            raise ValueError(f"camera {camera!r} sits differently in {t!r} and {first_task!r}: sweep them separately")
    return xpos, xmat, fovy


def run_camera_sweep(cfg: CameraSweepConfig) -> dict[str, Any]:
    """Evaluate every grid point (reading back those already in ``out_dir``) and write the tables and plot.

    Returns ``{"points": [point record, ...], "table": markdown, "out_dir": str, "files": {...}}``;
    a point record holds ``offset``, ``pose`` (xpos, xmat, fovy), ``tasks`` (evaluate_run's per-task
    results) and ``all`` (pooled over tasks). ``ValueError``: the run evaluates on several cameras
    and ``camera`` is unset; ``out_dir`` holds another sweep's points; an offset leaves the valid range.
    """
    run_dir = Path(cfg.run_dir)
    checkpoint, run_cfg, identity = run_checkpoint(run_dir, which=cfg.which)
    camera = cfg.camera
    if camera is None:
        cams = identity["eval_cameras"]
        if len(cams) != 1:
            raise ValueError(f"the run evaluates on cameras {list(cams)}: choose the one to move with camera=<name>")
        camera = cams[0]
    target = torch.tensor(cfg.target if cfg.target is not None else default_target(), dtype=torch.float64)
    xpos0, xmat0, fovy0 = base_camera_pose(run_cfg.tasks, camera)
    # how the run was made robust (BCConfig.augment, DemoConfig.camera_randomization): recorded with every point
    training = {"augment": identity.get("augment"),
                "camera_randomization": identity["data"]["demos"]["camera_randomization"]}
    out_dir = Path(cfg.out_dir or run_dir / f"camera_sweep_{cfg.which}_{camera}")
    points_dir = out_dir / "points"
    points_dir.mkdir(parents=True, exist_ok=True)
    # a point evaluated from another checkpoint (the run trained on since) is not this sweep's
    sweep_id = {"run_dir": str(run_dir.resolve()), "which": cfg.which, "checkpoint": checkpoint.name, "camera": camera,
                "target": target.tolist(), "episodes": cfg.episodes, "steps": cfg.steps, "backend": cfg.backend}
    offsets = sweep_offsets(cfg)
    # check every pose before the first evaluation: a bad offset fails in seconds, not after hours
    poses = {o: orbit_camera(xpos0, xmat0, target, o, fovy0) for o in offsets}
    records = []
    for offset in offsets:
        path = points_dir / f"{offset.label}.json"
        if path.exists():
            rec = json.loads(path.read_text())
            diff = {k: (rec["sweep"].get(k), v) for k, v in sweep_id.items() if rec["sweep"].get(k) != v}
            if diff:
                raise ValueError(
                    f"{path} was written by another sweep; differing fields (stored, requested): {diff}; "
                    "use another out_dir"
                )
            records.append(rec)
            continue
        xpos, xmat, fovy = poses[offset]
        ev = evaluate_run(
            run_dir, which=cfg.which, episodes=cfg.episodes, cameras=[camera], steps=cfg.steps,
            num_workers=cfg.num_workers, render_device=cfg.render_device, out_dir=points_dir / offset.label,
            device=cfg.device, backend=cfg.backend, progress=cfg.progress,
            camera_poses={camera: (xpos, xmat, fovy)},
        )
        successes = sum(r["successes"] for r in ev["tasks"].values())
        n = sum(r["n"] for r in ev["tasks"].values())
        rec = {
            "sweep": sweep_id, "offset": dataclasses.asdict(offset), "label": offset.label,
            "pose": {"xpos": xpos.tolist(), "xmat": xmat.tolist(), "fovy": fovy},
            "backend": ev["backend"], "seconds": ev["seconds"], "tasks": ev["tasks"],
            "all": {"n": n, "successes": successes, "success_rate": successes / n, "ci95": wilson_interval(successes, n)},
            "extra": cfg.extra, "training": training,
        }
        rec = json.loads(json.dumps(rec, default=str))  # as it reads back: a resumed sweep returns the same
        atomic_write_text(path, json.dumps(rec, indent=2, default=str))  # a point is either absent or whole
        records.append(rec)
    trained = "; ".join(f"{k} {v}" for k, v in training.items() if v)
    files = write_sweep_results(records, out_dir, title=f"{run_dir} ({cfg.which}, encoder {run_cfg.encoder.kind}), "
                                f"camera {camera!r} about {[round(v, 3) for v in target.tolist()]}"
                                + (f", trained with {trained}" if trained else ""))
    return {"points": records, "out_dir": str(out_dir), "files": files,
            "table": (out_dir / "camera_sweep.md").read_text()}


def _axis_of(offset: dict[str, float]) -> str:
    """The one axis a point moves (``base`` for the base camera, ``grid`` for a product point)."""
    moved = [a for a, (base, _) in AXES.items() if offset[a] != base]
    return moved[0] if len(moved) == 1 else ("base" if not moved else "grid")


#: the CSV columns of a result (``{n, successes, success_rate}``), after the point's
CSV_RESULT = ["n", "successes", "success_rate", "ci95_low", "ci95_high"]


def _csv_result(r: dict[str, Any]) -> list[Any]:
    lo, hi = wilson_interval(r["successes"], r["n"])
    return [r["n"], r["successes"], f"{r['success_rate']:.4f}", f"{lo:.4f}", f"{hi:.4f}"]


def _cell(r: dict[str, Any] | None) -> str:
    """``60 % (31-83)``: success and its 95 % Wilson interval; ``""`` for none."""
    return "" if r is None else f"{100 * r['success_rate']:.0f} % ({interval_text(r['successes'], r['n'])})"


def _grid_order(offset: dict[str, float]) -> tuple[float, ...]:
    return tuple(offset[a] for a in AXES)


def write_sweep_results(records: list[dict[str, Any]], out_dir: Path, *, title: str) -> dict[str, str]:
    """``camera_sweep.md``, ``camera_sweep.csv`` and ``camera_sweep.png`` from the point records."""
    tasks = list(records[0]["tasks"])
    files = {ext: out_dir / f"camera_sweep.{ext}" for ext in ("md", "csv", "png")}
    write_csv(files["csv"], ["label", *AXES, "task", *CSV_RESULT],
              ([rec["label"], *(rec["offset"][a] for a in AXES), t, *_csv_result(r)]
               for rec in records for t, r in [*rec["tasks"].items(), ("all", rec["all"])]))
    rows = [[*(f"{rec['offset'][a]:g}" for a in AXES), *(_cell(rec["tasks"][t]) for t in tasks), _cell(rec["all"])]
            for rec in sorted(records, key=lambda r: _grid_order(r["offset"]))]
    lines = [f"# camera sweep: {title}", "", "success (95 % Wilson interval); the same evaluation seeds at every point", "",
             *markdown_table([*AXES, *tasks, "all"], rows)]
    atomic_write_text(files["md"], "\n".join(lines) + "\n")
    _plot_many({"all tasks": records}, files["png"], per_task=True)
    return {ext: str(p) for ext, p in files.items()}


def _plot_many(sweeps: dict[str, list[dict[str, Any]]], path: Path, *, per_task: bool = False) -> None:
    """One panel per varied axis; one pooled line (with Wilson bars) per sweep, and with ``per_task``
    (one sweep) faint per-task lines."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    everything = [r for recs in sweeps.values() for r in recs]
    axes = [a for a in AXES if any(_axis_of(r["offset"]) == a for r in everything)] or ["azimuth_deg"]
    fig, panels = plt.subplots(1, len(axes), figsize=(3.6 * len(axes), 3.2), squeeze=False)
    for ax, axis in zip(panels[0], axes):
        for label, records in sweeps.items():
            pts = sorted([r for r in records if _axis_of(r["offset"]) in ("base", axis)], key=lambda r: r["offset"][axis])
            if not pts:
                continue
            x = [r["offset"][axis] for r in pts]
            y = [100 * r["all"]["success_rate"] for r in pts]
            ci = [wilson_interval(r["all"]["successes"], r["all"]["n"]) for r in pts]
            err = [[yi - 100 * lo for yi, (lo, _) in zip(y, ci)], [100 * hi - yi for yi, (_, hi) in zip(y, ci)]]
            ax.errorbar(x, y, yerr=err, marker="o", capsize=3, label=label)
            tasks = list(pts[0]["tasks"])
            if per_task and len(tasks) > 1:  # per-task lines, faint, beside the pooled one
                for t in tasks:
                    ax.plot(x, [100 * r["tasks"][t]["success_rate"] for r in pts], marker=".", alpha=0.5, label=t)
        ax.axvline(AXES[axis][0], color="k", lw=0.5, alpha=0.4)
        ax.set_xlabel(AXES[axis][1])
        ax.set_ylim(-5, 105)
        ax.grid(alpha=0.3)
        if len(sweeps) > 1 or per_task:
            ax.legend(fontsize=6)
    panels[0][0].set_ylabel("success (%), 95 % Wilson")
    fig.tight_layout()
    with atomic_file(path) as tmp:
        fig.savefig(tmp, dpi=120, format="png")
    plt.close(fig)


def read_sweep(out_dir: str | os.PathLike) -> list[dict[str, Any]]:
    """The point records kept in a sweep folder (``points/*.json``), sorted by offset."""
    paths = sorted(Path(out_dir, "points").glob("*.json"))
    if not paths:
        raise FileNotFoundError(f"{out_dir} holds no sweep points (expected {Path(out_dir, 'points')}/*.json)")
    return sorted((json.loads(p.read_text()) for p in paths), key=lambda r: _grid_order(r["offset"]))


def compare_sweeps(sweeps: dict[str, str | os.PathLike], out_dir: str | os.PathLike) -> dict[str, str]:
    """One table and plot of several sweeps (``sweeps``: label -> a sweep's ``out_dir``): pooled success
    per grid point (empty where a sweep lacks the point), written as ``camera_sweep_compare.md`` /
    ``.csv`` / ``.png`` to ``out_dir``; returns the three paths."""
    if not sweeps:
        raise ValueError("compare_sweeps needs at least one sweep: {label: out_dir}")
    files = {ext: Path(out_dir) / f"camera_sweep_compare.{ext}" for ext in ("md", "csv", "png")}
    data = {label: {r["label"]: r for r in read_sweep(d)} for label, d in sweeps.items()}
    offsets = {r["label"]: r["offset"] for recs in data.values() for r in recs.values()}
    order = sorted(offsets, key=lambda k: _grid_order(offsets[k]))
    rows, csv_rows = [], []
    for key in order:
        rows.append([*(f"{offsets[key][a]:g}" for a in AXES),
                     *(_cell(recs[key]["all"] if key in recs else None) for recs in data.values())])
        csv_rows += [[label, key, *(offsets[key][a] for a in AXES), *_csv_result(recs[key]["all"])]
                     for label, recs in data.items() if key in recs]
    write_csv(files["csv"], ["sweep", "label", *AXES, *CSV_RESULT], csv_rows)
    lines = ["# camera sweep comparison: pooled success over the tasks (95 % Wilson interval)", "",
             *markdown_table([*AXES, *data], rows)]
    atomic_write_text(files["md"], "\n".join(lines) + "\n")
    _plot_many({label: list(recs.values()) for label, recs in data.items()}, files["png"])
    return {ext: str(p) for ext, p in files.items()}
