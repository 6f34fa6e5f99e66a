"""Build Warp's CUDA kernel cache here, on a machine without a GPU, for the next GPU host.

A fresh GPU host spends ~3 minutes of its device time compiling Warp kernels. Warp's bundled NVRTC
compiles CUDA without a GPU, so this script runs the recipes' own rollout helper (``TaskPool``:
C MuJoCo physics, clouds rendered by mujoco-warp) on Warp's CPU device for each task, which
registers every Warp module that path loads (the render megakernel is specialised per task), then
compiles each loaded module ahead of time for the GPU's architecture into a kernel-cache directory
laid out as Warp's runtime looks it up (``<cache>/<module id>/<module id>.sm90.cubin`` + ``.meta``).
Module ids are content hashes, the same on every device. Packed as ``.wc/warpcache.tar.gz.*``
(15 MB parts), it is restored by ``bench/device/env.sh`` when ``.wc`` is carried.

    python bench/device/warp_aot.py                      # the main table's 15 tasks, sm_90 (H100/H200)
    python bench/device/warp_aot.py --tasks reach --out /tmp/wc --no-pack
    python bench/device/warp_aot.py --stream 35 --out .wc_stream   # also the pre-training stream's physics

What it cannot know: kernels built only on a CUDA device (mujoco-warp's physics picks CUDA-only
variants; ``--physics warp`` covers the CPU ones only) and launches whose block size differs on the
CPU. Those still compile on the host; Warp's log (``load on device 'cuda:0' ... (compiled)``) shows them.
Warp on the host picks CUBIN when its driver is older than Warp's toolkit (driver 580 = CUDA 13.0,
Warp 1.19 = 13.4: CUBIN), else PTX at ``min(arch, default PTX arch)``: ``--ptx`` adds those too.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import time
from pathlib import Path

MAIN_TASKS = ("reach", "lever-pull", "handle-pull", "peg-unplug-side", "dial-turn", "hammer", "sweep-into",
              "bin-picking", "push-wall", "box-close", "assembly", "hand-insert", "shelf-place",
              "pick-place-wall", "disassemble", "button-press")


def exercise(tasks: list[str], physics: str, steps: int) -> None:
    """Run each task's rollout path on Warp's CPU device, so that its modules are registered and loaded."""
    import torch

    from clar_rl.envs.backend import Backend
    from clar_rl.rollout import TaskPool

    for task in tasks:
        t0 = time.perf_counter()
        with TaskPool([task] * 2, backend=Backend.parse(physics, [task], "cpu"), num_workers=1, max_steps=steps + 1, device="cpu") as pool:
            pool.reset([0, 1])
            for _ in range(steps):
                pool.step(torch.zeros(2, 4))
        print(f"  {task}: {time.perf_counter() - t0:.1f} s", flush=True)


def exercise_stream(num_tasks: int, image_size: int, num_points: int) -> None:
    """One chunk per task of the streaming pre-training source (warp physics, moved cameras)."""
    from clar_rl.data import StreamConfig
    from clar_rl.data import StreamingPretrainSource
    from clar_rl.envs import PRETRAIN_TASKS

    cfg = StreamConfig(tasks=PRETRAIN_TASKS[:num_tasks], worlds=2, steps_per_episode=8, frame_stride=4,
                       image_size=image_size, num_points=num_points, backend="warp")
    chunks = StreamingPretrainSource(cfg, device="cpu").chunks()
    for task in cfg.tasks:
        t0 = time.perf_counter()
        next(chunks)
        print(f"  stream {task}: {time.perf_counter() - t0:.1f} s", flush=True)


def loaded_modules() -> list:
    """Warp modules loaded in this process (on any device), in registration order."""
    from warp._src.context import user_modules

    return [m for m in user_modules.values() if getattr(m, "execs", None)]


def compile_all(cache: Path, arch: int, ptx: bool, modules: list | None = None) -> tuple[int, list[str]]:
    """Compile ``modules`` (default: every loaded module) for ``arch`` into ``cache``; returns
    (count, failures)."""
    import warp as wp
    from warp._src.context import runtime

    targets = [(arch, False)] + ([(min(arch, runtime.default_ptx_arch), True)] if ptx else [])
    n, failed = 0, []
    for m in loaded_modules() if modules is None else modules:
        for a, use_ptx in targets:
            try:
                wp.compile_aot_module(m, arch=a, module_dir=cache / m.get_module_identifier(), use_ptx=use_ptx)
                n += 1
            except Exception as e:  # a module that cannot be built ahead of time compiles on the host
                failed.append(f"{m.name} (sm{a}{' ptx' if use_ptx else ''}): {type(e).__name__}: {e}")
    return n, failed


def pack(cache: Path, out: Path, part_mb: int = 15) -> list[Path]:
    """``out/warpcache.tar.gz.aa, ab, ...``: ``cache`` as ``warpcache/`` (the name env.sh restores),
    split as ``save_warp_cache`` in env.sh splits the cache a host sends back."""
    out.mkdir(parents=True, exist_ok=True)
    for old in out.glob("warpcache.tar.gz.*"):
        old.unlink()
    subprocess.run(f"tar czf - -C '{cache.parent}' --transform 's,^{cache.name},warpcache,' '{cache.name}'"
                   f" | split -b {part_mb}M - '{out}/warpcache.tar.gz.'", shell=True, check=True)
    return sorted(out.glob("warpcache.tar.gz.*"))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", nargs="*", default=list(MAIN_TASKS), help="MetaWorld tasks to exercise (default: the main table's 15 and button-press)")
    ap.add_argument("--arch", type=int, default=90, help="CUDA compute capability (90: H100/H200)")
    ap.add_argument("--ptx", action="store_true", help="also build the PTX variant Warp uses when the host driver is new")
    ap.add_argument("--physics", choices=("cpu", "warp"), default="cpu", help="the rollout physics to exercise (the tables' default: cpu)")
    ap.add_argument("--steps", type=int, default=2, help="env steps per task")
    ap.add_argument("--stream", type=int, default=0, metavar="N",
                    help="also exercise the streaming pre-training source over the first N of its 35 tasks")
    ap.add_argument("--stream-image-size", type=int, default=128)
    ap.add_argument("--stream-points", type=int, default=1024)
    ap.add_argument("--out", type=Path, default=Path(".wc"), help="where the 15 MB parts go (carry it)")
    ap.add_argument("--cache", type=Path, default=Path("/tmp/warp_aot/warpcache"), help="the kernel-cache directory built")
    ap.add_argument("--no-pack", action="store_true", help="build the cache directory only")
    args = ap.parse_args(argv)

    import warp as wp

    wp.config.quiet = True
    wp.init()
    t0 = time.perf_counter()
    if args.tasks:
        print(f"exercising {len(args.tasks)} task(s) on Warp's CPU device ({args.physics} physics)", flush=True)
        exercise(args.tasks, args.physics, args.steps)
    if args.stream:
        exercise_stream(args.stream, args.stream_image_size, args.stream_points)
    shutil.rmtree(args.cache, ignore_errors=True)
    args.cache.mkdir(parents=True)
    n, failed = compile_all(args.cache, args.arch, args.ptx)
    mb = sum(f.stat().st_size for f in args.cache.rglob("*") if f.is_file()) / 1e6
    print(f"compiled {n} module build(s) of {len(loaded_modules())} loaded modules for sm_{args.arch} "
          f"in {time.perf_counter() - t0:.0f} s: {mb:.1f} MB in {args.cache}")
    for f in failed:
        print("  not built:", f)
    if not args.no_pack:
        parts = pack(args.cache, args.out)
        print(f"packed {len(parts)} part(s) into {args.out}/: " + ", ".join(f"{p.name} {p.stat().st_size / 1e6:.1f} MB" for p in parts))
    return 0


if __name__ == "__main__":
    sys.exit(main())
