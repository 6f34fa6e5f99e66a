"""Benchmark: observation clouds per second, clar_rl's pipeline against a DP3/Lift3D-style baseline.

A benchmark, not a test: it prints Markdown tables (and writes CSV/MD with ``--out``) whose every
figure comes with a ratio against a baseline measured in the same process.

Measured:

* ``render->fps``: clar_rl's transform chain (``point_cloud_transforms``: batched mujoco-warp render,
  back-projection, fusion, crop, FPS to N points) over B worlds at once, fed with render states
  recorded from real expert rollouts. This is the GPU-side throughput.
* ``cpu physics``: MetaWorld steps/s of the envs feeding it (one process; ``ParallelEnv`` workers).
* ``whole``: step + render + back-project + fuse + crop + FPS through a ``TransformedEnv`` over a
  batched env (``ParallelEnv`` of CPU workers), as a user runs it.
* ``baseline``: one env in one process, as DP3 and Lift3D run it: step, MuJoCo OpenGL render
  (``mujoco.Renderer``: EGL on a GPU host, OSMesa on a CPU host; needs PyOpenGL) of depth per
  camera, numpy back-projection (with correct fovy intrinsics and camera pose), crop, one FPS call
  per frame (on the GPU a single-launch kernel, as DP3's pytorch3d call; fpsample on the CPU).

    python bench/pointcloud.py --quick                    # CPU, a few minutes
    python bench/pointcloud.py --device cuda --out DIR    # GPU host
"""

from __future__ import annotations

import argparse
import csv
import os
import platform
import statistics
import sys
import time
from functools import partial
from pathlib import Path

# MuJoCo picks its OpenGL backend at import: EGL on a GPU host, OSMesa (software) otherwise.
if "MUJOCO_GL" not in os.environ:
    _gpu = "cuda" in " ".join(sys.argv) or os.path.exists("/dev/nvidia0")
    os.environ["MUJOCO_GL"] = "egl" if _gpu else "osmesa"
    os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

import numpy as np
import torch
from tensordict import TensorDict

from clar_rl.core import keys
from clar_rl.envs import make_metaworld_env, render_state_from_data, task_model
from clar_rl.envs.experts import ScriptedExpert
from clar_rl.ops import farthest_point_sample
from clar_rl.envs import workspace_for_task
from clar_rl.transforms import point_cloud_transforms
from clar_rl.transforms import CloudSpec

CAMERA_SETS = {1: ["corner"], 3: ["corner", "corner2", "corner3"]}


def sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def timeit(fn, device: str, *, min_time: float = 0.5, warmup: int = 2, max_reps: int = 200) -> float:
    """Median seconds per call of ``fn`` over repeats filling about ``min_time`` seconds."""
    for _ in range(warmup):
        fn()
    sync(device)
    times = []
    start = time.perf_counter()
    while (time.perf_counter() - start < min_time or len(times) < 3) and len(times) < max_reps:
        t0 = time.perf_counter()
        fn()
        sync(device)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def recorded_states(task: str, n: int, seed: int = 0) -> TensorDict:
    """``n`` distinct render states from expert rollouts of ``task`` (several seeds, several steps)."""
    states = []
    expert = ScriptedExpert(task)
    s = seed
    while len(states) < n:
        env = make_metaworld_env(task, seed=s)
        td = env.reset()
        for t in range(120):
            td = env.step(expert(td))["next"]
            if t % 8 == 0:
                states.append(td[keys.RENDER_STATE].clone())
            if len(states) >= n:
                break
        env.close()
        s += 1
    return torch.stack(states)


def tile(states: TensorDict, b: int, device: str) -> TensorDict:
    reps = -(-b // states.batch_size[0])
    return torch.cat([states] * reps)[:b].to(device)


# ----------------------------------------------------------------------------------- ours


def bench_render_to_fps(task, cams, size, batches, device, num_points, states, fps_backend):
    rows = []
    chain = point_cloud_transforms(task, CloudSpec(cameras=cams, height=size, width=size, num_points=num_points),
                                   device=device, fps_backend=fps_backend)
    for b in batches:
        td = TensorDict({keys.RENDER_STATE: tile(states, b, device)}, batch_size=[b], device=device)
        try:
            sec = timeit(lambda: chain(td.clone(False)), device)
        except torch.OutOfMemoryError:
            print(f"  B={b}: out of memory, skipped", flush=True)
            torch.cuda.empty_cache()
            break
        out = chain(td.clone(False))
        rows.append({"stage": "render->fps", "cameras": len(cams), "px": size, "batch": b,
                     "ms_per_batch": sec * 1e3, "clouds_per_s": b / sec,
                     "min_valid": int(out[keys.POINT_CLOUD_NUM_VALID].min())})
        print(f"  render->fps cams={len(cams)} px={size} B={b}: {b / sec:,.0f} clouds/s ({sec * 1e3:.2f} ms)", flush=True)
    return rows


def bench_render_stages(task, cams, size, b, device, num_points, states, fps_backend):
    """Time of each stage at one batch size (where the time goes)."""
    chain = point_cloud_transforms(task, CloudSpec(cameras=cams, height=size, width=size, num_points=num_points),
                                   device=device, fps_backend=fps_backend)
    td = TensorDict({keys.RENDER_STATE: tile(states, b, device)}, batch_size=[b], device=device)
    rows, cur = [], td
    for t in chain:
        inp = cur.clone(False)
        sec = timeit(lambda: t(inp.clone(False)), device, min_time=0.3)
        cur = t(inp.clone(False))
        rows.append({"stage": type(t).__name__, "cameras": len(cams), "px": size, "batch": b, "ms_per_batch": sec * 1e3})
    return rows


def bench_cpu_physics(task, workers_list, envs_per_worker, steps=100):
    """Env steps per second of clar_rl's MetaWorld env alone (no rendering): 1 process, then
    ParallelEnv(workers, SerialEnv(envs_per_worker))."""
    from torchrl.envs import ParallelEnv, SerialEnv

    rows = []
    env = make_metaworld_env(task, seed=0)
    env.reset()
    a = torch.zeros(4)
    td = env.reset()
    t0 = time.perf_counter()
    for _ in range(steps * 2):
        td["action"] = a
        td = env.step(td)["next"]
        if td["truncated"].item():
            td = env.reset()
    rows.append({"stage": "cpu physics", "workers": 1, "envs": 1, "steps_per_s": steps * 2 / (time.perf_counter() - t0)})
    env.close()
    for w in workers_list:
        maker = partial(make_metaworld_env, task)
        penv = ParallelEnv(w, partial(SerialEnv, envs_per_worker, maker)) if envs_per_worker > 1 else ParallelEnv(w, maker)
        penv.set_seed(0)
        td = penv.reset()
        n = w * envs_per_worker
        td["action"] = torch.zeros(*penv.batch_size, 4)
        for _ in range(5):
            td = penv.step(td)
        t0 = time.perf_counter()
        for _ in range(steps):
            td = penv.step(td)
        dt = time.perf_counter() - t0
        rows.append({"stage": "cpu physics", "workers": w, "envs": n, "steps_per_s": n * steps / dt})
        print(f"  cpu physics workers={w} envs={n}: {n * steps / dt:,.0f} steps/s", flush=True)
        penv.close()
    return rows


def bench_whole(task, cams, size, workers, envs_per_worker, device, num_points, fps_backend, steps=30):
    """step + render + ... + FPS through TransformedEnv(ParallelEnv(...)) on ``device``."""
    from torchrl.envs import ParallelEnv, SerialEnv, TransformedEnv

    maker = partial(make_metaworld_env, task)
    if workers == 0:
        base = SerialEnv(envs_per_worker, maker, device=device) if envs_per_worker > 1 else make_metaworld_env(task, device=device)
    elif envs_per_worker > 1:
        base = ParallelEnv(workers, partial(SerialEnv, envs_per_worker, maker), device=device)
    else:
        base = ParallelEnv(workers, maker, device=device)
    env = TransformedEnv(base, point_cloud_transforms(task, CloudSpec(cameras=cams, height=size, width=size, num_points=num_points),
                                                      device=device, fps_backend=fps_backend))
    env.set_seed(0)
    td = env.reset()
    n = max(1, int(np.prod(env.batch_size)))
    expert = ScriptedExpert(task)
    for _ in range(3):
        td = env.step(expert(td))["next"]
    sync(device)
    t0 = time.perf_counter()
    for _ in range(steps):
        td = expert(td)
        td, nxt = env.step_and_maybe_reset(td)
        td = nxt
    sync(device)
    dt = time.perf_counter() - t0
    env.close()
    return {"stage": "whole", "cameras": len(cams), "px": size, "workers": workers, "envs": n,
            "clouds_per_s": n * steps / dt}


# ------------------------------------------------------------------------------ baseline


def baseline_backproject(depth: np.ndarray, fovy_deg: float, cam_pos: np.ndarray, cam_mat: np.ndarray) -> np.ndarray:
    """numpy back-projection of one depth image, the way DP3/Lift3D do it per frame (here with the
    correct fovy intrinsics and camera pose)."""
    h, w = depth.shape
    f = 0.5 * h / np.tan(np.deg2rad(fovy_deg) / 2)
    jj, ii = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    x = (jj - w / 2) / f * depth
    y = -(ii - h / 2) / f * depth
    pts = np.stack([x, y, -depth], -1).reshape(-1, 3)
    pts = pts @ cam_mat.reshape(3, 3).T + cam_pos
    return pts[depth.reshape(-1) > 0]


def bench_baseline(task, cams, size, device, num_points, frames=20, baseline_fps_backend="triton"):
    """One env in one process: step, OpenGL render per camera, numpy back-project, crop, one FPS call."""
    import mujoco

    env = make_metaworld_env(task, seed=0)
    td = env.reset()
    model, data = env.mj_model, env.mj_data
    renderer = mujoco.Renderer(model, size, size)
    renderer.enable_depth_rendering()
    box = workspace_for_task(task)
    lo, hi = np.array(box["low"]), np.array(box["high"])
    expert = ScriptedExpert(task)
    fovy = {c: float(model.cam_fovy[model.camera(c).id]) for c in cams}
    if device.startswith("cuda"):
        # DP3 calls pytorch3d's single-launch CUDA FPS once per frame; pytorch3d has no wheel here,
        # so the closest installable equivalent is our single-launch Triton kernel (the iterative
        # torch backend, ~100 ms per cloud, would make the baseline unfairly slow).
        def fps(pts):
            t = torch.from_numpy(pts).float().to(device)[None]
            idx = farthest_point_sample(t, num_points, backend=baseline_fps_backend)
            return t[0, idx[0]].cpu().numpy()
    else:
        def fps(pts):
            import fpsample

            idx = fpsample.fps_sampling(pts.astype(np.float32), min(num_points, len(pts)))
            return pts[idx]

    def frame():
        nonlocal td
        td = env.step(expert(td))["next"]
        if td["truncated"].item():
            td = env.reset()
        clouds = []
        for c in cams:
            renderer.update_scene(data, camera=c)
            depth = renderer.render()
            cid = model.camera(c).id
            clouds.append(baseline_backproject(depth, fovy[c], data.cam_xpos[cid], data.cam_xmat[cid]))
        pts = np.concatenate(clouds)
        keep = (pts >= lo).all(1) & (pts <= hi).all(1) & (pts[:, 2] > box["table_z"])
        return fps(pts[keep])

    sec = timeit(frame, device, min_time=2.0, max_reps=frames)
    renderer.close()
    env.close()
    return {"stage": "baseline", "cameras": len(cams), "px": size, "batch": 1, "clouds_per_s": 1 / sec, "ms_per_batch": sec * 1e3}


# ---------------------------------------------------------------------------------- main


def markdown(rows, cols):
    out = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in rows:
        cells = []
        for c in cols:
            v = r.get(c, "")
            cells.append(f"{v:,.1f}" if isinstance(v, float) else str(v))
        out.append("| " + " | ".join(cells) + " |")
    return "\n".join(out)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--task", default="assembly")
    p.add_argument("--num-points", type=int, default=1024)
    p.add_argument("--batches", default=None, help="comma list of world counts")
    p.add_argument("--sizes", default="128,224")
    p.add_argument("--cameras", default="1,3")
    p.add_argument("--workers", default=None, help="comma list of ParallelEnv worker counts for 'whole'")
    p.add_argument("--envs-per-worker", type=int, default=None)
    p.add_argument("--fps-backend", default="auto")
    p.add_argument("--quick", action="store_true")
    p.add_argument("--skip-baseline", action="store_true")
    p.add_argument("--out", default=None)
    a = p.parse_args(argv)
    device = a.device
    cuda = device.startswith("cuda")
    if a.batches:
        batches = [int(x) for x in a.batches.split(",")]
    else:
        batches = [1, 16, 64, 256, 1024, 4096] if cuda else ([1, 4, 16] if a.quick else [1, 4, 16, 64])
    sizes = [int(x) for x in a.sizes.split(",")]
    cam_counts = [int(x) for x in a.cameras.split(",")]
    ncpu = os.cpu_count() or 1
    workers = [int(x) for x in a.workers.split(",")] if a.workers else ([min(16, ncpu)] if cuda else [min(2, ncpu)])
    epw = a.envs_per_worker or (16 if cuda else 2)
    hw = torch.cuda.get_device_name() if cuda else platform.processor() or platform.machine()
    print(f"# clar_rl point-cloud benchmark on {hw} ({ncpu} CPU cores), device={device}, task={a.task}, N={a.num_points}", flush=True)
    states = recorded_states(a.task, 64)
    rows, stage_rows, whole_rows, phys_rows = [], [], [], []
    def guarded(what, fn, default=None):
        # one failing section (e.g. no OpenGL for the baseline) must not lose the others
        try:
            return fn()
        except Exception as err:  # noqa: BLE001
            print(f"  {what}: FAILED {type(err).__name__}: {err}", flush=True)
            return default

    for nc in cam_counts:
        cams = CAMERA_SETS[nc]
        for size in sizes:
            base = None if a.skip_baseline else guarded(
                f"baseline cams={nc} px={size}", lambda: bench_baseline(a.task, cams, size, device, a.num_points))
            if base:
                print(f"  baseline cams={nc} px={size}: {base['clouds_per_s']:.1f} clouds/s", flush=True)
                rows.append(base)
            for r in guarded(f"render->fps cams={nc} px={size}", lambda: bench_render_to_fps(
                    a.task, cams, size, batches, device, a.num_points, states, a.fps_backend), []):
                if base:
                    r["x_baseline"] = r["clouds_per_s"] / base["clouds_per_s"]
                rows.append(r)
            for w in workers:
                r = guarded(f"whole cams={nc} px={size} workers={w}", lambda: bench_whole(
                    a.task, cams, size, w, epw, device, a.num_points, a.fps_backend, steps=10 if a.quick else 30))
                if r is None:
                    continue
                if base:
                    r["x_baseline"] = r["clouds_per_s"] / base["clouds_per_s"]
                print(f"  whole cams={nc} px={size} workers={w} envs={r['envs']}: {r['clouds_per_s']:,.0f} clouds/s"
                      + (f" ({r['x_baseline']:.1f}x baseline)" if base else ""), flush=True)
                whole_rows.append(r)
    stage_b = batches[-1] if cuda else batches[0]
    stage_rows += guarded("stages", lambda: bench_render_stages(
        a.task, CAMERA_SETS[1], 128, stage_b, device, a.num_points, states, a.fps_backend), [])
    phys_rows += guarded("cpu physics", lambda: bench_cpu_physics(a.task, workers, epw, steps=30 if a.quick else 100), [])

    text = [
        f"# clar_rl point-cloud benchmark",
        f"hardware: {hw}, {ncpu} CPU cores; device {device}; torch {torch.__version__}; python {sys.version.split()[0]}",
        f"task {a.task}, {a.num_points} points, FPS backend {a.fps_backend}",
        "",
        "## render -> FPS (transform chain over B recorded states) and baseline",
        markdown(rows, ["stage", "cameras", "px", "batch", "ms_per_batch", "clouds_per_s", "x_baseline", "min_valid"]),
        "",
        "## whole pipeline (step + render + back-project + fuse + crop + FPS) through TransformedEnv(ParallelEnv)",
        markdown(whole_rows, ["stage", "cameras", "px", "workers", "envs", "clouds_per_s", "x_baseline"]),
        "",
        f"## stage times (1 camera, 128 px, B={stage_b})",
        markdown(stage_rows, ["stage", "batch", "ms_per_batch"]),
        "",
        "## CPU physics feeding it (MetaWorld, C MuJoCo)",
        markdown(phys_rows, ["stage", "workers", "envs", "steps_per_s"]),
    ]
    report = "\n".join(text)
    print(report)
    if a.out:
        out = Path(a.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / f"pointcloud_{'cuda' if cuda else 'cpu'}.md").write_text(report + "\n")
        allrows = rows + whole_rows + stage_rows + phys_rows
        fields = sorted({k for r in allrows for k in r})
        with open(out / f"pointcloud_{'cuda' if cuda else 'cpu'}.csv", "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=fields)
            w.writeheader()
            w.writerows(allrows)


if __name__ == "__main__":
    main()
