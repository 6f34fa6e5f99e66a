"""Camera-robustness sweep of a behaviour-cloning run (Hydra; config/camera_sweep.yaml).

    python recipes/experiments/camera_sweep.py run_dir=runs/bc/clar_seed0                 # each axis alone
    python recipes/experiments/camera_sweep.py run_dir=runs/bc/clar_seed0 azimuth_deg=[-30,0,30] \
        elevation_deg=[0] distance_scale=[1] fovy_deg=[0]                                 # azimuth only

The run's evaluation camera is orbited about the workspace centre (clar_rl.ops.orbit_camera)
and the policy evaluated at every grid point from the same seeds (clar_rl.experiments.camera_sweep). Each
point's result is kept under <out_dir>/points and read back on a rerun (resumable); the table
(camera_sweep.md / .csv, 95 % Wilson intervals) and the plot (camera_sweep.png) are rewritten.

One table and plot of finished sweeps (e.g. one per encoder), nothing evaluated:

    python recipes/experiments/camera_sweep.py 'compare={clar_frozen: runs/bc/a/camera_sweep_best_corner,
        pointnet: runs/bc/b/camera_sweep_best_corner}' out_dir=outputs/camera_sweep_compare
"""

from __future__ import annotations

import hydra
from omegaconf import DictConfig, OmegaConf

from clar_rl.experiments.camera_sweep import CameraSweepConfig, compare_sweeps, run_camera_sweep


def build(cfg: DictConfig) -> CameraSweepConfig:
    d = OmegaConf.to_container(cfg, resolve=True)
    d.pop("hydra", None)
    d.pop("compare", None)
    return CameraSweepConfig(**d)


@hydra.main(config_path="../config", config_name="camera_sweep", version_base=None)
def main(cfg: DictConfig) -> dict:
    if cfg.get("compare"):
        files = compare_sweeps(OmegaConf.to_container(cfg.compare, resolve=True), cfg.out_dir or "outputs/camera_sweep_compare")
        print(open(files["md"]).read())
        return files
    out = run_camera_sweep(build(cfg))
    print(out["table"])
    print(f"written to {out['out_dir']}")
    return out


if __name__ == "__main__":
    main()
