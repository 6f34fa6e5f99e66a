"""Benchmark of farthest point sampling backends (a script, not a test).

Times ``clar_rl.ops.farthest_point_sample`` backends and other installable FPS libraries on the
same clouds, in one process, and checks each one's indices against our torch reference:

    python bench/fps.py                 # CPU (+ CUDA if available), all shapes
    python bench/fps.py --quick         # CPU run in about 2 minutes on 2 cores
    python bench/fps.py --device cuda --out results/

Methods (each skipped with a note when its package is missing or the device does not fit):

* ``clar_rl/torch``, ``clar_rl/fpsample`` (CPU), ``clar_rl/triton`` (CUDA); ``clar_rl/auto`` is
  reported as the backend it resolves to
* ``fpsample.fps_sampling`` (raw, one row at a time, start 0) and
  ``fpsample.bucket_fps_kdline_sampling`` (raw, h=7; its start index is read in the KD-tree's
  reordered array, so it does not start at point 0: it is shown for speed only)
* ``torch_quickfps.sample_idx`` (bucket FPS, CPU and CUDA)
* ``torch_fps.farthest_point_sampling`` (Triton on CUDA; its CPU path JIT-compiles C++ for ~1 min
  on first use, so it is timed on CPU only with ``--torch-fps-cpu``)

Output: a Markdown table (ms per call, clouds/s, speed-up vs ``clar_rl/torch`` measured in the same
process on the same clouds), an agreement table (random float clouds and an integer grid full of
exact distance ties), and with ``--out DIR`` the CSV files ``fps_timings.csv`` and
``fps_agreement.csv``.
"""

from __future__ import annotations

import argparse
import csv
import os
import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))  # run from a checkout too

from clar_rl.ops import _fps as fps_mod  # noqa: E402
from clar_rl.ops import farthest_point_sample  # noqa: E402

Fn = Callable[[torch.Tensor, int], torch.Tensor]  # (points (B, M, 3), N) -> idx (B, N)


@dataclass
class Method:
    name: str
    fn: Fn
    devices: tuple[str, ...]


def note(msg: str) -> None:
    print(f"note: {msg}", flush=True)


# ---------------------------------------------------------------------------------------------
# methods


def clar_methods() -> list[Method]:
    def backend(name: str) -> Fn:
        return lambda p, n: farthest_point_sample(p, n, backend=name)

    methods = [Method("clar_rl/torch", backend("torch"), ("cpu", "cuda"))]
    if fps_mod.fpsample_available():
        methods.append(Method("clar_rl/fpsample", backend("fpsample"), ("cpu",)))
    else:
        note("fpsample not installed: skipping clar_rl/fpsample and raw fpsample")
    if fps_mod.triton_available():
        methods.append(Method("clar_rl/triton", backend("triton"), ("cuda",)))
    else:
        note("triton not importable: skipping clar_rl/triton")
    return methods


def auto_choice(device: str) -> str:
    """The method name that backend="auto" resolves to for float32 clouds on ``device``."""
    probe = torch.zeros(1, 4, 3, device=device)
    return f"clar_rl/{fps_mod._auto_backend(probe)}"


def fpsample_methods() -> list[Method]:
    try:
        import fpsample
        import numpy as np
    except ImportError:
        return []

    def rows(call: Callable) -> Fn:
        def fn(p: torch.Tensor, n: int) -> torch.Tensor:
            arr = p.numpy()
            return torch.from_numpy(np.stack([call(arr[b], n).astype(np.int64) for b in range(arr.shape[0])]))

        return fn

    return [
        # vanilla FPS; breaks distance ties towards the highest index
        Method("fpsample.fps_sampling", rows(lambda a, n: fpsample.fps_sampling(a, n, start_idx=0)), ("cpu",)),
        # QuickFPS; start_idx indexes the reordered KD-tree array, so it starts elsewhere
        Method("fpsample.bucket_kdline(h=7)",
               rows(lambda a, n: fpsample.bucket_fps_kdline_sampling(a, n, 7, start_idx=0)), ("cpu",)),
    ]


def quickfps_methods() -> list[Method]:
    try:
        import torch_quickfps
    except Exception as e:  # ImportError, or a binary built for another torch
        note(f"torch_quickfps not usable ({type(e).__name__}: {e}): skipping")
        return []
    return [Method("torch_quickfps.sample_idx", lambda p, n: torch_quickfps.sample_idx(p, n, start_idx=0),
                   ("cpu", "cuda"))]


def torch_fps_methods(cpu: bool) -> list[Method]:
    try:
        import torch_fps
    except ImportError:
        note("torch_fps not installed: skipping")
        return []

    def fn(p: torch.Tensor, n: int) -> torch.Tensor:
        mask = torch.ones(p.shape[:2], dtype=torch.bool, device=p.device)
        return torch_fps.farthest_point_sampling(p, mask, n, random_start=False)

    devices = ("cpu", "cuda") if cpu else ("cuda",)
    if not cpu:
        note("torch_fps on CPU needs a ~1 min JIT C++ build: pass --torch-fps-cpu to time it")
    return [Method("torch_fps", fn, devices)]


# ---------------------------------------------------------------------------------------------
# timing


def sync(device: str) -> None:
    if device == "cuda":
        torch.cuda.synchronize()


def time_methods(methods: list[Method], points: torch.Tensor, n: int, repeats: int, device: str) -> dict:
    """Median seconds per call of each method, after one warm-up call each.

    Repeats are interleaved across methods (round robin), so that load from other processes on a
    shared machine hits every method alike.
    """
    live = []
    for m in methods:
        try:
            m.fn(points, n)
            sync(device)
            live.append(m)
        except Exception as e:  # a library refusing a shape must not end the benchmark
            note(f"{m.name} failed at B={points.shape[0]} M={points.shape[1]}: {type(e).__name__}: {e}")
    times: dict[str, list[float]] = {m.name: [] for m in live}
    for _ in range(repeats):
        for m in live:
            t0 = time.perf_counter()
            m.fn(points, n)
            sync(device)
            times[m.name].append(time.perf_counter() - t0)
    return {name: statistics.median(t) for name, t in times.items()}


def make_points(B: int, M: int, device: str, seed: int = 0) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    return torch.rand(B, M, 3, generator=gen).to(device)


def shapes_for(device: str, quick: bool) -> list[tuple[int, int]]:
    batches = [1, 16, 64, 256] + ([1024, 4096] if device == "cuda" else [])
    if quick and device == "cpu":
        batches = [1, 16, 64]
    return [(B, M) for M in (4096, 16384) for B in batches]


def run_timings(methods: list[Method], device: str, args) -> list[dict]:
    rows = []
    for B, M in shapes_for(device, args.quick):
        points = make_points(B, M, device)
        here = [m for m in methods if device in m.devices]
        repeats = args.repeats if B * M <= 64 * 4096 else max(1, args.repeats // 2)
        secs = time_methods(here, points, args.num_samples, repeats, device)
        ref_s = secs.get("clar_rl/torch")
        auto = auto_choice(device)
        if auto in secs:  # same code path: reported, not timed twice
            secs[f"clar_rl/auto (= {auto})"] = secs[auto]
        for name, s in secs.items():
            rows.append(dict(device=device, method=name, B=B, M=M, N=args.num_samples, ms=s * 1e3,
                             clouds_per_s=B / s, speedup_vs_torch=(ref_s / s) if ref_s else float("nan")))
            print(f"  {device} {name:30s} B={B:5d} M={M:6d}  {s * 1e3:10.2f} ms", flush=True)
    return rows


# ---------------------------------------------------------------------------------------------
# agreement


def agreement(methods: list[Method], device: str, n: int) -> list[dict]:
    """Each method's indices vs clar_rl/torch on random float clouds and on a tie-heavy grid."""
    cases = {
        "random B=16 M=4096": make_points(16, 4096, device, seed=1),
        "int grid B=16 M=4096 (ties)": torch.randint(
            0, 20, (16, 4096, 3), generator=torch.Generator().manual_seed(2)).float().to(device),
    }
    rows = []
    for case, pts in cases.items():
        ref = farthest_point_sample(pts, n, backend="torch")
        for m in methods:
            if device not in m.devices or m.name == "clar_rl/torch":
                continue
            try:
                idx = m.fn(pts, n).to(ref.device).long()
            except Exception as e:
                note(f"{m.name} failed on {case}: {type(e).__name__}: {e}")
                continue
            bad = (idx != ref).any(1)
            first = int(bad.nonzero()[0]) if bad.any() else -1
            detail = ""
            if first >= 0:
                k = int((idx[first] != ref[first]).nonzero()[0])
                detail = f"row {first} first differs at pick {k}"
            rows.append(dict(device=device, case=case, method=m.name, rows_equal=int((~bad).sum()),
                             rows=len(bad), agrees=not bool(bad.any()), detail=detail))
    return rows


# ---------------------------------------------------------------------------------------------
# output


def print_tables(timings: list[dict], agree: list[dict]) -> None:
    print("\n| device | method | B | M | N | ms/call | clouds/s | speed-up vs clar_rl/torch |")
    print("|---|---|---:|---:|---:|---:|---:|---:|")
    for r in timings:
        print(f"| {r['device']} | {r['method']} | {r['B']} | {r['M']} | {r['N']} | {r['ms']:.2f} | "
              f"{r['clouds_per_s']:.1f} | {r['speedup_vs_torch']:.2f} |")
    print("\n| device | case | method | rows equal to clar_rl/torch | agrees | detail |")
    print("|---|---|---|---:|---|---|")
    for r in agree:
        print(f"| {r['device']} | {r['case']} | {r['method']} | {r['rows_equal']}/{r['rows']} | "
              f"{'yes' if r['agrees'] else 'NO'} | {r['detail']} |")


def write_csv(path: Path, rows: list[dict]) -> None:
    if not rows:
        return
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--device", choices=["cpu", "cuda", "all"], default="all",
                   help="all = CPU, plus CUDA when available")
    p.add_argument("--quick", action="store_true", help="CPU: B in 1,16,64 only, fewer repeats")
    p.add_argument("--num-samples", type=int, default=1024)
    p.add_argument("--repeats", type=int, default=None, help="timed calls per shape (median)")
    p.add_argument("--out", type=Path, default=None, help="folder for the CSV files")
    p.add_argument("--torch-fps-cpu", action="store_true", help="also time torch_fps on CPU (JIT build)")
    args = p.parse_args(argv)
    if args.repeats is None:
        args.repeats = 2 if args.quick else 5
    return args


def main(argv=None) -> None:
    args = parse_args(argv)
    devices = ["cpu", "cuda"] if args.device == "all" else [args.device]
    if "cuda" in devices and not torch.cuda.is_available():
        note("CUDA not available: CPU only")
        devices = [d for d in devices if d != "cuda"]
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, cpu count {os.cpu_count()}, "
          f"cuda {torch.cuda.get_device_name() if torch.cuda.is_available() else 'none'}")
    methods = clar_methods() + fpsample_methods() + quickfps_methods() + torch_fps_methods(args.torch_fps_cpu)
    timings, agree = [], []
    for device in devices:
        agree += agreement(methods, device, args.num_samples)
        timings += run_timings(methods, device, args)
    print_tables(timings, agree)
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
        write_csv(args.out / "fps_timings.csv", timings)
        write_csv(args.out / "fps_agreement.csv", agree)
        print(f"\nwrote {args.out / 'fps_timings.csv'} and {args.out / 'fps_agreement.csv'}")


if __name__ == "__main__":
    main()
