"""GPU-host checks the CPU suite cannot make (run by bench/device/issue9.sh, PHASE=parity2).

1. A warp TaskPool rendering in place (RenderRGBD bound to the envs' mujoco-warp data, streams
   ordered by the env) gives bit-identical clouds to one rendering from render_state copies, over
   a reset and 5 steps, on CUDA.
2. The same warp episode run twice (re-seeded) gives the same clouds and states on CUDA.
Prints one line per check; exit status 1 if any fails.
"""

import sys

import torch

from clar_rl.core import keys
from clar_rl.envs.backend import Backend
from clar_rl.rollout import TaskPool, eval_seeds
from clar_rl.transforms import CloudSpec

TASKS = ["reach", "lever-pull", "stick-push", "reach"]
SEEDS = eval_seeds("reach", 2) + eval_seeds("lever-pull", 1) + eval_seeds("stick-push", 1)
SEEDS = [SEEDS[0], SEEDS[2], SEEDS[3], SEEDS[1]]
KW = dict(cloud=CloudSpec(cameras=("corner", "corner2"), height=64, width=64, num_points=256), device="cuda",
          backend=Backend("warp"), max_steps=10)


def run(pool, steps=5):
    g = torch.Generator().manual_seed(0)
    out = [pool.reset(SEEDS)]
    for _ in range(steps):
        a = torch.rand(len(TASKS), 4, generator=g) * 2 - 1
        out.append(pool.step(a.cuda()))
    return out


ok = True
with TaskPool(TASKS, render_in_place=True, **KW) as a, TaskPool(TASKS, render_in_place=False, **KW) as b:
    ra, rb = run(a), run(b)
    same = all(torch.equal(x[keys.POINT_CLOUD], y[keys.POINT_CLOUD]) for x, y in zip(ra, rb))
    print(f"in-place vs render_state clouds bit-identical over 6 observations: {same}"); ok &= same
    again = run(a)
    rep = all(torch.equal(x[keys.POINT_CLOUD], y[keys.POINT_CLOUD]) and torch.equal(x[keys.STATE], y[keys.STATE])
              for x, y in zip(ra, again))
    print(f"re-seeded rerun bit-identical (clouds, states): {rep}"); ok &= rep
    if not rep:
        d = max((x[keys.STATE] - y[keys.STATE]).abs().max().item() for x, y in zip(ra, again))
        print(f"  largest state difference {d:.2e}")
sys.exit(0 if ok else 1)
