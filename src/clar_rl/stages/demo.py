"""The demo stage: a MetaWorld task's scripted expert, fused world-frame clouds -> a rerun
recording, a picture of one cloud and a summary table (``recipes/demo.py`` is its Hydra wrapper).

:func:`run` rolls out ``num_envs`` envs of one task (env i from ``seed + i``) and writes to
``out_dir``: ``demo.rrd`` (with ``rerun``), ``cloud.png`` (env 0 at ``picture_step``, or the last
step), ``summary.md`` / ``summary.csv`` (per env: success, fewest and mean valid points) and
``manifest.json`` (first: the folder's marker). ``out_dir`` must be absent, empty or an earlier
demo's, whose files are replaced (else ``ForeignFolder``). Not the expert demonstrations of
behaviour cloning (:mod:`clar_rl.data.demos`).
"""

from __future__ import annotations

import csv
import dataclasses
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from clar_rl.core import Config, check_bool, check_int, keys
from clar_rl.core.plotting import save_cloud_png
from clar_rl.data.demos import check_tasks
from clar_rl.envs.backend import Backend
from clar_rl.envs import METAWORLD_MAX_PATH_LENGTH
from clar_rl.rollout import TaskPool
from clar_rl.storage.manifest import MANIFEST_NAME, write_manifest
from clar_rl.storage.store import clear_owned_dir, owned_dir
from clar_rl.transforms import CloudSpec, RerunLogger, check_device

__all__ = ["DemoRunConfig", "run", "DEMO_RUN_KIND", "DEMO_RUN_FILES"]

#: the manifest kind of a demo's out_dir, and every file it writes there
DEMO_RUN_KIND = "demo"
DEMO_RUN_FILES = ("manifest.json", "demo.rrd", "cloud.png", "summary.md", "summary.csv", ".hydra_run/*")


@dataclass
class DemoRunConfig(Config):
    """What to render (``recipes/config/demo.yaml`` holds the same defaults)."""

    NAME = "demo"

    task: str = "assembly"
    cameras: list[str] = field(default_factory=lambda: ["corner", "corner2", "corner3"])
    height: int = 128
    width: int = 128
    num_points: int = 1024
    colors: bool = True
    steps: int = 120                        # env steps (at most MetaWorld's episode length, 500)
    num_envs: int = 2                       # envs rendered together by one batched call
    seed: int = 0
    device: str | None = None               # render device: None = cuda if Warp sees a GPU, else cpu
    out_dir: str = "outputs/demo"
    rerun: bool = True                      # write <out_dir>/demo.rrd (needs rerun-sdk)
    picture_step: int = 60                  # which step's cloud is drawn to cloud.png

    def __post_init__(self) -> None:
        self.task = check_tasks([self.task], "task")[0]
        cloud = self.cloud.check_tasks([self.task])  # the cloud fields, checked once (CloudSpec)
        self.cameras = list(cloud.cameras)
        for name, low, high in (("steps", 1, METAWORLD_MAX_PATH_LENGTH), ("num_envs", 1, None), ("seed", 0, None),
                                ("picture_step", 0, None)):
            setattr(self, name, check_int(name, getattr(self, name), low=low, high=high))
        self.rerun = check_bool("rerun", self.rerun)
        self.device = check_device("device", self.device, auto=False, none="cuda if Warp sees a GPU, else cpu")
        if not isinstance(self.out_dir, str) or not self.out_dir.strip():
            raise ValueError(f"out_dir must name the folder the demo writes, e.g. out_dir=outputs/demo; got {self.out_dir!r}")

    @property
    def cloud(self) -> CloudSpec:
        """The cloud fields (cameras, height, width, num_points, colors) as one checked spec."""
        return CloudSpec.from_fields(self)


def run(cfg: DemoRunConfig) -> dict[str, Any]:
    """Render the expert episode as ``cfg`` says; returns ``{"rows": per-env summary, "table":
    the Markdown table, "files": names written, "seconds": rollout wall clock}``."""
    own = dict(files=DEMO_RUN_FILES, kinds=[DEMO_RUN_KIND], what="demo", marker=MANIFEST_NAME, doing="write a demo into it")
    with owned_dir(cfg.out_dir, purpose="writing a demo into", **own) as out:
        clear_owned_dir(out, spare=[".hydra_run"], **own)  # an earlier demo's files: this one's replace them
        write_manifest(out, kind=DEMO_RUN_KIND, format_version=1, config=dataclasses.asdict(cfg), seed=cfg.seed)
        return _run(cfg, out)


def _run(cfg: DemoRunConfig, out: Path) -> dict[str, Any]:
    from tqdm import tqdm

    pool = TaskPool([cfg.task] * cfg.num_envs, cloud=cfg.cloud, backend=Backend.parse("auto", [cfg.task], cfg.device),
                    keep_images=cfg.rerun, device=cfg.device, num_workers=1, max_steps=cfg.steps)
    logger = RerunLogger(out / "demo.rrd", cameras=cfg.cameras) if cfg.rerun else None
    nvalid = []
    drawn = []  # whether this run drew cloud.png (a file from an earlier demo must not stand for it)

    def on_step(step: int, obs: Any) -> None:
        nvalid.append(obs[keys.POINT_CLOUD_NUM_VALID].cpu())
        if logger is not None:
            logger.log(obs, step=step)
        if step == cfg.picture_step or (step == cfg.steps - 1 and not drawn):
            save_cloud_png(obs[keys.POINT_CLOUD][0], out / "cloud.png",
                           title=f"{cfg.task}, step {step}, {'+'.join(cfg.cameras)}")
            drawn.append(step)

    t0 = time.perf_counter()
    try:
        with pool, tqdm(total=cfg.steps, desc=f"{cfg.task} expert", unit="step") as bar:
            result = pool.rollout(pool.expert(), [cfg.seed + i for i in range(cfg.num_envs)], cfg.steps,
                                  on_step=on_step, progress=bar)
    finally:
        if logger is not None:
            logger.close()
    elapsed = time.perf_counter() - t0
    valid = torch.stack(nvalid)  # (steps, envs)
    rows = [{"env": i, "success": bool(result.success[i]), "min_valid_points": int(valid[:, i].min()),
             "mean_valid_points": float(valid[:, i].float().mean())} for i in range(cfg.num_envs)]
    with open(out / "summary.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    lines = [f"# demo: {cfg.task}, cameras {cfg.cameras}, {cfg.steps} steps x {cfg.num_envs} envs ({elapsed:.1f} s)", "",
             "| env | success | min valid points | mean valid points |", "|---|---|---|---|"]
    lines += [f"| {r['env']} | {r['success']} | {r['min_valid_points']} | {r['mean_valid_points']:.0f} |" for r in rows]
    (out / "summary.md").write_text("\n".join(lines) + "\n")
    files = sorted(["summary.csv", "summary.md"] + (["cloud.png"] if drawn else []) + (["demo.rrd"] if cfg.rerun else []))
    write_manifest(out, kind="demo", format_version=1, config=dataclasses.asdict(cfg), seed=cfg.seed,
                   counts={"steps": cfg.steps, "envs": cfg.num_envs}, files=files)
    return {"rows": rows, "table": "\n".join(lines), "files": files, "seconds": elapsed}
