"""Benchmark: env steps/s of MetaWorld batched on mujoco-warp, beside the CPU pipelines, in one run.

A benchmark, not a test: it prints Markdown tables (and writes MD/CSV under ``--out`` after every
section, so a run cut short keeps what it measured).

Measured:

* ``warp``: :class:`~clar_rl.envs.warp.MetaWorldWarpEnv` with N worlds driven by the
  batched scripted expert through ``step_and_maybe_reset`` (actions, physics, observations,
  success, and the reset of every world at step ``max_steps`` = 200 inside the timed window), with
  and without ``render_state``.
* ``warp+clouds``: the same env under ``point_cloud_transforms`` (render, back-project, fuse, crop,
  FPS to 1024 points) from 1 and 3 cameras at 128 px: clouds (= env steps) per second.
* ``cpu``: the CPU pipelines measured in the same run with bench/pointcloud.py's functions:
  MetaWorld C physics (1 process; ``ParallelEnv``), the whole cloud pipeline through
  ``TransformedEnv(ParallelEnv)``, and the one-env-one-process baseline (DP3/Lift3D style).

    python bench/batched_env.py --device cpu --worlds 4            # CPU smoke run (Warp CPU device)
    python bench/batched_env.py --device cuda --out DIR            # GPU host, defaults below
"""

from __future__ import annotations

import argparse
import csv
import os
import platform
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import pointcloud as pc  # noqa: E402  (sets MUJOCO_GL before MuJoCo is imported)
import torch  # noqa: E402

from clar_rl.envs.experts import BatchedScriptedExpert  # noqa: E402
from clar_rl.envs.warp import MetaWorldWarpEnv, shutdown_reset_workers  # noqa: E402


def _ratio_to(cloud_rows, cameras, column, reference):
    """Write each warp cloud row's speed-up over ``reference`` (same camera count) into ``column``."""
    for r in cloud_rows:
        if r["cameras"] == cameras:
            r[column] = r["clouds_per_s"] / reference["clouds_per_s"]


def _timed_steps(env, expert, td, warmup, steps, device):
    """Step ``warmup`` untimed then ``steps`` timed expert steps (auto-resetting); (last td, seconds)."""
    for _ in range(warmup):
        td = env.step_and_maybe_reset(expert(td))[1]
    pc.sync(device)
    t0 = time.perf_counter()
    for _ in range(steps):
        td = env.step_and_maybe_reset(expert(td))[1]
    pc.sync(device)
    return td, time.perf_counter() - t0


def bench_warp(task, n, device, steps, render_state, max_steps=200, warmup=3):
    """Env steps/s of n worlds over ``steps`` steps (resets included where the window crosses one)."""
    env = MetaWorldWarpEnv(task, n, device=device, seed=0, max_steps=max_steps, render_state=render_state)
    expert = BatchedScriptedExpert(task)
    t0 = time.perf_counter()
    td = env.reset()
    reset_s = time.perf_counter() - t0
    td, dt = _timed_steps(env, expert, td, warmup, steps, device)  # warm-up includes the CUDA graph capture
    resets_in_window = (warmup + steps) // max_steps
    row = {"stage": "warp", "worlds": n, "render_state": render_state, "steps": steps,
           "resets_in_window": resets_in_window, "steps_per_s": n * steps / dt,
           "first_reset_s": reset_s, "graph": env._graph is not None}
    if env.graph_error:
        row["graph_error"] = env.graph_error[:120]
    env.close()
    return row


def bench_warp_clouds(task, n, cams, size, device, num_points, fps_backend, steps, warmup=2):
    from torchrl.envs import TransformedEnv

    from clar_rl.transforms import point_cloud_transforms
    from clar_rl.transforms import CloudSpec

    base = MetaWorldWarpEnv(task, n, device=device, seed=0)
    env = TransformedEnv(base, point_cloud_transforms(task, CloudSpec(cameras=cams, height=size, width=size, num_points=num_points),
                                                      device=device, fps_backend=fps_backend))
    expert = BatchedScriptedExpert(task)
    td, dt = _timed_steps(env, expert, env.reset(), warmup, steps, device)
    pts = td["point_cloud"]
    env.close()
    return {"stage": "warp+clouds", "worlds": n, "cameras": len(cams), "px": size, "steps": steps,
            "clouds_per_s": n * steps / dt, "cloud_shape": "x".join(map(str, pts.shape))}


def write(out: Path | None, name: str, text: str, rows: list[dict]) -> None:
    if out is None:
        return
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{name}.md").write_text(text + "\n")
    fields = sorted({k for r in rows for k in r})
    with open(out / f"{name}.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        w.writerows(rows)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--task", default="assembly")
    p.add_argument("--worlds", default=None, help="comma list of world counts (no clouds)")
    p.add_argument("--cloud-worlds", default=None, help="comma list of world counts with clouds")
    p.add_argument("--cameras", default="1,3")
    p.add_argument("--size", type=int, default=128)
    p.add_argument("--num-points", type=int, default=1024)
    p.add_argument("--steps", type=int, default=None, help="timed steps without clouds (default 200: one reset)")
    p.add_argument("--cloud-steps", type=int, default=None)
    p.add_argument("--workers", type=int, default=None, help="ParallelEnv workers of the CPU pipeline")
    p.add_argument("--envs-per-worker", type=int, default=None)
    p.add_argument("--fps-backend", default="auto")
    p.add_argument("--skip-cpu", action="store_true")
    p.add_argument("--skip-baseline", action="store_true")
    p.add_argument("--out", default=None)
    a = p.parse_args(argv)
    device = a.device
    cuda = device.startswith("cuda")
    worlds = [int(x) for x in a.worlds.split(",")] if a.worlds else ([256, 1024, 4096, 8192] if cuda else [4])
    cloud_worlds = ([int(x) for x in a.cloud_worlds.split(",")] if a.cloud_worlds
                    else ([256, 1024, 4096] if cuda else worlds[:1]))
    cam_counts = [int(x) for x in a.cameras.split(",")]
    steps = a.steps or (200 if cuda else 5)
    cloud_steps = a.cloud_steps or (10 if cuda else 2)
    ncpu = os.cpu_count() or 1
    workers = a.workers or (min(16, ncpu) if cuda else min(2, ncpu))
    epw = a.envs_per_worker or (16 if cuda else 1)
    out = Path(a.out) if a.out else None
    name = f"batched_env_{'cuda' if cuda else 'cpu'}"
    hw = torch.cuda.get_device_name() if cuda else platform.processor() or platform.machine()
    print(f"# batched MetaWorld on mujoco-warp: {hw} ({ncpu} CPU cores), device={device}, task={a.task}", flush=True)

    warp_rows, cloud_rows, cpu_rows = [], [], []

    def guarded(what, fn):
        try:
            return fn()
        except Exception as err:  # noqa: BLE001 - one failing section must not lose the others
            print(f"  {what}: FAILED {type(err).__name__}: {err}", flush=True)
            if cuda:
                torch.cuda.empty_cache()
            return None

    def report():
        text = [
            "# batched MetaWorld on mujoco-warp",
            f"hardware: {hw}, {ncpu} CPU cores; device {device}; torch {torch.__version__}; "
            f"python {sys.version.split()[0]}; task {a.task}",
            "",
            "## warp env steps/s (batched expert, step_and_maybe_reset; resets of all worlds at step 200 inside "
            "the window when resets_in_window = 1)",
            pc.markdown(warp_rows, ["stage", "worlds", "render_state", "steps", "resets_in_window", "steps_per_s",
                                    "first_reset_s", "graph"]),
            "",
            f"## warp env + point_cloud_transforms ({a.num_points} points, {a.size} px): clouds/s",
            pc.markdown(cloud_rows, ["stage", "worlds", "cameras", "px", "steps", "clouds_per_s", "x_cpu_pipeline",
                                     "x_baseline"]),
            "",
            "## CPU pipelines, same run (bench/pointcloud.py functions)",
            pc.markdown(cpu_rows, ["stage", "cameras", "px", "workers", "envs", "steps_per_s", "clouds_per_s"]),
        ]
        report_text = "\n".join(text)
        write(out, name, report_text, warp_rows + cloud_rows + cpu_rows)
        return report_text

    for n in worlds:
        for rs in (False, True):
            r = guarded(f"warp N={n} render_state={rs}", lambda: bench_warp(a.task, n, device, steps, rs))
            if r:
                print(f"  warp N={n} render_state={rs}: {r['steps_per_s']:,.0f} env steps/s "
                      f"(first reset {r['first_reset_s']:.1f} s, graph={r['graph']})", flush=True)
                warp_rows.append(r)
        report()
    for nc in cam_counts:
        cams = pc.CAMERA_SETS[nc]
        for n in cloud_worlds:
            r = guarded(f"warp+clouds N={n} cams={nc}", lambda: bench_warp_clouds(
                a.task, n, cams, a.size, device, a.num_points, a.fps_backend, cloud_steps))
            if r:
                print(f"  warp+clouds N={n} cams={nc}: {r['clouds_per_s']:,.0f} clouds/s", flush=True)
                cloud_rows.append(r)
        report()

    shutdown_reset_workers()  # free the cores for the CPU pipelines
    if not a.skip_cpu:
        phys = guarded("cpu physics", lambda: pc.bench_cpu_physics(a.task, [workers], epw, steps=30))
        for r in phys or []:
            r["stage"] = "cpu physics"
            cpu_rows.append(r)
        report()
        for nc in cam_counts:
            cams = pc.CAMERA_SETS[nc]
            whole = guarded(f"cpu pipeline cams={nc}", lambda: pc.bench_whole(
                a.task, cams, a.size, workers, epw, device, a.num_points, a.fps_backend, steps=10))
            if whole:
                whole["stage"] = "cpu ParallelEnv pipeline"
                print(f"  cpu pipeline cams={nc} envs={whole['envs']}: {whole['clouds_per_s']:,.0f} clouds/s", flush=True)
                cpu_rows.append(whole)
                _ratio_to(cloud_rows, nc, "x_cpu_pipeline", whole)
            if not a.skip_baseline:
                base = guarded(f"baseline cams={nc}", lambda: pc.bench_baseline(a.task, cams, a.size, device, a.num_points))
                if base:
                    base["stage"] = "one-env baseline"
                    print(f"  one-env baseline cams={nc}: {base['clouds_per_s']:.1f} clouds/s", flush=True)
                    cpu_rows.append(base)
                    _ratio_to(cloud_rows, nc, "x_baseline", base)
            report()
    print(report())


if __name__ == "__main__":
    main()
