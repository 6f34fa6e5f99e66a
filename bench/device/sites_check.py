"""GPU check of drawn sites (issue 14): the CUDA scene against Warp's CPU device, and the cost of sites.

For 8 reach worlds (C MuJoCo states, seeds 0-7): segmentation and depth of one camera rendered on
CUDA with MuJoCo's default sitegroup equal those rendered on the CPU device (site pixels included);
then the render time of a batch with sites against the same batch without, in the same process.

    python bench/device/sites_check.py OUT_DIR [REF]      # on the GPU host
    python bench/device/sites_check.py --make-ref REF      # here, on the CPU: the CPU-device reference

With REF (made here by ``--make-ref``: the 8 states and their CPU-device segmentation and depth), the GPU
host needs no Warp CPU device (the carried stack then leaves out warp-clang); without it the reference
is rendered on the GPU host's CPU device.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import torch

from clar_rl.core import keys
from clar_rl.envs import IMAGE_KINDS, WarpScene, make_metaworld_env, task_model
from clar_rl.envs.sites import NO_SITES


def _states(task: str, n: int):
    out = []
    for seed in range(n):
        env = make_metaworld_env(task, seed=seed)
        out.append(env.reset()[keys.RENDER_STATE])
        env.close()
    return torch.stack(out)


def _time(scene: WarpScene, rs, reps: int = 20) -> float:
    scene.render(rs)
    torch.cuda.synchronize()
    t = time.perf_counter()
    for _ in range(reps):
        scene.render(rs)
    torch.cuda.synchronize()
    return (time.perf_counter() - t) / reps


TASK, SIZE = "reach", 128


def cpu_reference(rs=None) -> dict:
    """The 8 reach states and their segmentation / depth rendered on Warp's CPU device."""
    rs = _states(TASK, 8) if rs is None else rs
    cpu = WarpScene(task_model(TASK), ["corner"], SIZE, SIZE, images=IMAGE_KINDS, device="cpu", threads=1).render(rs)
    return {"render_state": rs, "seg": cpu["corner", keys.SEGMENTATION], "depth": cpu["corner", keys.DEPTH]}


def main(out_dir: str, ref_path: str | None = None) -> None:
    lines = ["# Sites on CUDA (issue 14)", "", f"GPU: {torch.cuda.get_device_name()}", ""]
    task, size = TASK, SIZE
    model = task_model(task)
    ref = torch.load(ref_path, weights_only=False) if ref_path else cpu_reference()
    rs = ref["render_state"]
    scene = WarpScene(model, ["corner"], size, size, images=IMAGE_KINDS, device="cuda")
    cuda = scene.render(rs.to("cuda"))
    # a render_state held on the CPU (C MuJoCo physics: collection, evaluation workers) renders the same
    held = scene.render(rs)
    cpu_held_equal = bool(torch.equal(held["corner", keys.SEGMENTATION], cuda["corner", keys.SEGMENTATION]))
    seg_c, seg_p = cuda["corner", keys.SEGMENTATION].cpu(), ref["seg"]
    site_c, site_p = seg_c >= model.ngeom, seg_p >= model.ngeom
    goal = model.ngeom + model.site("goal").id
    depth_err = (cuda["corner", keys.DEPTH].cpu() - ref["depth"]).abs()
    lines += [
        f"reach, 8 worlds, corner {size} px: site pixels CUDA {int(site_c.sum())}, CPU device {int(site_p.sum())}; "
        f"goal pixels per world CUDA {(seg_c == goal).sum((1, 2)).tolist()}, CPU {(seg_p == goal).sum((1, 2)).tolist()}",
        f"segmentation equal on {float((seg_c == seg_p).float().mean()) * 100:.4f} % of pixels; "
        f"site labels equal on {float((seg_c[site_c | site_p] == seg_p[site_c | site_p]).float().mean()) * 100:.2f} % "
        f"of site pixels; max |depth CUDA - CPU| {float(depth_err.max()):.2e} m, median {float(depth_err.median()):.2e} m",
        f"a CPU-held render_state renders the same on CUDA: {cpu_held_equal}",
        "",
        "| worlds | render with sites | without | ratio |",
        "|---|---|---|---|",
    ]
    for n in (8, 256, 1024):
        big = rs[torch.arange(n) % rs.shape[0]].to("cuda")
        on = WarpScene(model, ["corner"], size, size, device="cuda", nworld=n)
        off = WarpScene(model, ["corner"], size, size, device="cuda", nworld=n, sitegroup=NO_SITES)
        t_on, t_off = _time(on, big), _time(off, big)
        lines.append(f"| {n} | {t_on * 1e3:.2f} ms | {t_off * 1e3:.2f} ms | {t_on / t_off:.2f}x |")
    text = "\n".join(lines) + "\n"
    print(text)
    Path(out_dir).mkdir(parents=True, exist_ok=True)
    (Path(out_dir) / "sites_check.md").write_text(text)


if __name__ == "__main__":
    if sys.argv[1:2] == ["--make-ref"]:
        torch.save(cpu_reference(), sys.argv[2])
    else:
        main(sys.argv[1] if len(sys.argv) > 1 else ".", sys.argv[2] if len(sys.argv) > 2 else None)
