"""Demo recipe: a MetaWorld task, its scripted expert, fused world-frame clouds -> .rrd + PNG.

    python recipes/demo.py                          # embedded defaults (assembly, 3 cameras)
    python recipes/demo.py task=shelf-place cameras=[corner] steps=50 rerun=false

Seeds: env i starts from ``seed + i``. Writes to ``out_dir``: ``demo.rrd`` (clouds, images, camera frusta per step), ``cloud.png``,
``summary.md`` / ``summary.csv`` (per-env success and cloud sizes) and ``manifest.json``.
"""

from __future__ import annotations

import csv
import time
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf
from tqdm import tqdm

from clar_rl import keys
from clar_rl.data.demos import TaskExperts
from clar_rl.manifest import write_manifest
from clar_rl.plotting import save_cloud_png
from clar_rl.rollout import TaskPool


@hydra.main(config_path="config", config_name="demo", version_base=None)
def main(cfg: DictConfig) -> None:
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    cameras = list(cfg.cameras)
    # one implementation of batched rollouts: clar_rl.rollout (envs in-process, one batched render)
    pool = TaskPool(
        [cfg.task] * cfg.num_envs, cameras=cameras, height=cfg.height, width=cfg.width,
        num_points=cfg.num_points, colors=cfg.colors, keep_images=bool(cfg.rerun), device=cfg.device,
        num_workers=1, max_steps=cfg.steps,
    )
    logger = None
    if cfg.rerun:
        from clar_rl.transforms import RerunLogger

        logger = RerunLogger(out / "demo.rrd", cameras=cameras)
    nvalid = []

    def on_step(step, obs):
        nvalid.append(obs[keys.POINT_CLOUD_NUM_VALID].cpu())
        if logger is not None:
            logger.log(obs, step=step)
        if step == cfg.picture_step or step == cfg.steps - 1 and not (out / "cloud.png").exists():
            save_cloud_png(obs[keys.POINT_CLOUD][0], out / "cloud.png", title=f"{cfg.task}, step {step}, {'+'.join(cameras)}")

    t0 = time.perf_counter()
    bar = tqdm(total=cfg.steps, desc=f"{cfg.task} expert", unit="step")
    try:
        result = pool.rollout(TaskExperts(pool.task_names), [cfg.seed + i for i in range(cfg.num_envs)], cfg.steps,
                              on_step=on_step, progress=bar)
    finally:
        bar.close()
        pool.close()
    elapsed = time.perf_counter() - t0
    if logger is not None:
        logger.close()
    success = result.success
    nvalid = torch.stack(nvalid)  # (steps, envs)
    rows = [
        {"env": i, "success": bool(success[i]), "min_valid_points": int(nvalid[:, i].min()),
         "mean_valid_points": float(nvalid[:, i].float().mean())}
        for i in range(cfg.num_envs)
    ]
    with open(out / "summary.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    lines = [f"# demo: {cfg.task}, cameras {cameras}, {cfg.steps} steps x {cfg.num_envs} envs ({elapsed:.1f} s)", "",
             "| env | success | min valid points | mean valid points |", "|---|---|---|---|"]
    lines += [f"| {r['env']} | {r['success']} | {r['min_valid_points']} | {r['mean_valid_points']:.0f} |" for r in rows]
    (out / "summary.md").write_text("\n".join(lines) + "\n")
    files = [p.name for p in out.iterdir() if p.is_file() and p.suffix in (".png", ".csv", ".md", ".rrd")]
    write_manifest(out, kind="demo", format_version=1, config=OmegaConf.to_container(cfg, resolve=True),
                   seed=cfg.seed, counts={"steps": cfg.steps, "envs": cfg.num_envs}, files=files)
    print("\n".join(lines))
    print(f"wrote {', '.join(sorted(files))} to {out}")


if __name__ == "__main__":
    main()
