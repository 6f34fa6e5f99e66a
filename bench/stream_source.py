"""Benchmark: samples/s the streaming pre-training source produces vs samples/s training consumes.

A benchmark, not a test. In one process, on one device:

1. **produced**: ``StreamingPretrainSource.chunks()`` alone (``--chunks`` chunks of ``worlds``
   episodes), after a warm-up that builds every task's physics and scene (one pass over the tasks),
   reported separately (``setup``);
2. **consumed**: CLAR training steps alone (forward with all four losses, backward, AdamW; the model
   of ``bench/pretrain.py``) on a streamed batch;
3. **together**: the training loop fed by ``StreamData`` with the producer in a background thread
   (``PrefetchQueue``), as ``data.source=stream`` runs it, for at least three shuffled pools' worth
   of batches: samples/s and the share of the wall time the trainer waited for a batch (the issue's
   target: 0 %).

``ratio`` = produced / consumed; above 1 the source can keep the trainer busy. Every timed region
ends with a device synchronisation.

    python bench/stream_source.py --device cpu --tasks 2 --worlds 4 --image-size 32 --points 256 \\
        --preset tiny --batch 8 --chunks 2 --steps 3         # CPU smoke run (minutes)
    python bench/stream_source.py                                # GPU: 35 tasks, 16 worlds, 128 px, base, batch 128
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import math
import time
from pathlib import Path

import torch

from clar_rl.data import StreamConfig
from clar_rl.data import StreamData, StreamingPretrainSource
from clar_rl.envs import PRETRAIN_TASKS


def _bench_pretrain():
    spec = importlib.util.spec_from_file_location("bench_pretrain", Path(__file__).with_name("pretrain.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--tasks", type=int, default=len(PRETRAIN_TASKS), help="the first N of the 35 PRETRAIN_TASKS")
    p.add_argument("--worlds", type=int, default=16)
    p.add_argument("--steps-per-episode", type=int, default=60)
    p.add_argument("--frame-stride", type=int, default=4)
    p.add_argument("--views-per-episode", type=int, default=1)
    p.add_argument("--image-size", type=int, default=128)
    p.add_argument("--points", type=int, default=1024)
    p.add_argument("--backend", default="auto")
    p.add_argument("--preset", default="base")
    p.add_argument("--batch", type=int, default=128)
    p.add_argument("--chunks", type=int, default=8, help="chunks (one task's worlds x episode) timed for production")
    p.add_argument("--batches", type=int, default=20, help="at least this many batches timed together")
    p.add_argument("--steps", type=int, default=10, help="training steps timed alone")
    p.add_argument("--no-bf16", action="store_true")
    p.add_argument("--out", default=None, help="also write the results as JSON here")
    args = p.parse_args(argv)
    device, bf16 = args.device, args.device.startswith("cuda") and not args.no_bf16
    if device.startswith("cuda"):
        torch.backends.cuda.matmul.allow_tf32 = True
    cfg = StreamConfig(tasks=PRETRAIN_TASKS[: args.tasks], worlds=args.worlds, steps_per_episode=args.steps_per_episode,
                       frame_stride=args.frame_stride, views_per_episode=args.views_per_episode,
                       image_size=args.image_size, num_points=args.points, backend=args.backend)
    render_device = "cuda" if device.startswith("cuda") else "cpu"

    # 1. production alone (one pass over the tasks first: their physics and scenes are built then)
    source = StreamingPretrainSource(cfg, device=render_device)
    chunk_samples = cfg.worlds * cfg.samples_per_episode
    t0 = time.perf_counter()
    chunks = source.chunks()
    for _ in range(len(cfg.tasks)):
        next(chunks)
    _sync(device)
    setup_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in range(args.chunks):
        batch = next(chunks)[: args.batch]
    _sync(device)
    produced = args.chunks * chunk_samples / (time.perf_counter() - t0)

    # 2. consumption alone, on a streamed batch
    bp = _bench_pretrain()
    model = bp.build(args.preset, device, len(cfg.tasks))
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4, fused=device.startswith("cuda"))
    batch = batch.to(device)
    step_s = bp.time_steps(bp.step_fn(model, batch, opt, bf16=bf16, device=device), device, args.steps, warmup=2)
    consumed = args.batch / step_s

    # 3. together: the trainer's loop fed by the background producer
    data = StreamData(source, args.batch, prefetch=2)
    # long enough that shuffled pools already made (and the queue) cannot hide the producer's rate
    together_batches = max(args.batches, math.ceil(3 * cfg.mix_chunks * chunk_samples / args.batch))
    step = None
    try:
        for _ in range(2):  # warm: the queue fills, the step's kernels are cached
            b = data.get_batch(torch.arange(args.batch)).to(device, non_blocking=True)
            step = bp.step_fn(model, b, opt, bf16=bf16, device=device)
            step()
        _sync(device)
        q = data.prefetcher
        wait0 = q.consumer_wait_s
        t0 = time.perf_counter()
        for _ in range(together_batches):
            b = data.get_batch(torch.arange(args.batch)).to(device, non_blocking=True)
            bp.step_fn(model, b, opt, bf16=bf16, device=device)()
        _sync(device)
        wall = time.perf_counter() - t0
        waited = q.consumer_wait_s - wait0
    finally:
        data.close()
    together = together_batches * args.batch / wall

    gpu = torch.cuda.get_device_name() if device.startswith("cuda") else "cpu"
    rows = [
        ("device", gpu), ("physics backend", source.backend),
        ("tasks x worlds", f"{len(cfg.tasks)} x {cfg.worlds} ({chunk_samples} samples a chunk)"),
        ("views x px x points", f"{cfg.num_views} x {cfg.image_size} x {cfg.num_points}"),
        ("model / batch", f"{args.preset} / {args.batch} ({'bf16' if bf16 else 'fp32'})"),
        ("setup (first pass over the tasks)", f"{setup_s:.1f} s"),
        ("produced alone", f"{produced:,.1f} samples/s"),
        ("consumed alone (training step)", f"{consumed:,.1f} samples/s ({step_s * 1e3:.1f} ms/step)"),
        ("ratio produced / consumed", f"{produced / consumed:.2f}"),
        ("together (background producer)", f"{together:,.1f} samples/s"),
        ("trainer waited for data", f"{waited:.2f} s of {wall:.2f} s ({100 * waited / wall:.0f} %)"),
    ]
    print("| quantity | value |\n|---|---|\n" + "\n".join(f"| {k} | {v} |" for k, v in rows))
    if args.out:
        Path(args.out).write_text(json.dumps({
            "device": gpu, "backend": source.backend, "tasks": len(cfg.tasks), "worlds": cfg.worlds,
            "image_size": cfg.image_size, "points": cfg.num_points, "preset": args.preset, "batch": args.batch,
            "setup_s": setup_s, "produced_per_s": produced, "consumed_per_s": consumed, "ratio": produced / consumed,
            "together_per_s": together, "trainer_wait_s": waited, "wall_s": wall,
        }, indent=2))


if __name__ == "__main__":
    main()
