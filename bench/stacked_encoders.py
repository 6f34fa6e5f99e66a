"""Benchmark of trained encoders stacked over tasks (a script, not a test).

One behaviour-cloning training step of T tasks' encoders + heads (``clar_rl.policies.StackedEncoder``,
one ``vmap`` call) against the same T tasks stepped one after the other as T one-task policies (what
one task per process costs, minus the processes), on the same batches, in one process; plus a check
that on this device the stacked gradients equal the one-task ones (float32, relative error) and the
cost of the FPS + KNN grouping that the demo cache saves:

    python bench/stacked_encoders.py                       # CPU, small sizes
    python bench/stacked_encoders.py --device cuda --tasks 15 --kinds clar,clar_scratch,pointnet,dp3
    python bench/stacked_encoders.py --device cuda --tasks 15 --bf16      # the timed steps under bf16 autocast

Prints a Markdown table: ms per step (stacked, loop of one-task steps), the ratio, and the grouping
time per 1,000 clouds, and what the stacked step makes of one main-table row's training (150 epochs
of 25 demos x 200 frames per task at this batch size; evaluations not included).
"""

from __future__ import annotations

import argparse
import contextlib
import statistics
import time

import torch
from tensordict import TensorDict

from clar_rl.core import keys
from clar_rl.envs import ALL_TASKS
from clar_rl.stages.bc import BCConfig, EncoderConfig, build_policy, train_step
from clar_rl.stages.bc._training import _param_groups

CHECKPOINT = "assets/checkpoints/clar_small_metaworld35/step_001002"


def _encoder(kind: str, preset: str) -> EncoderConfig:
    if kind == "clar":
        return EncoderConfig(kind="clar", checkpoint=CHECKPOINT, frozen=False, lr=1e-4)
    return EncoderConfig(kind=kind, preset=preset, checkpoint=None)


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def _batch(policy, T: int, B: int, N: int, device: torch.device, g: torch.Generator) -> TensorDict:
    pts = (torch.rand(T, B, N, 3, generator=g) - 0.5).to(device)
    b = TensorDict({keys.POINT_CLOUD: pts, keys.ROBOT_STATE: torch.rand(T, B, 4, generator=g).to(device),
                    "action": (torch.rand(T, B, 4, generator=g) * 2 - 1).to(device)}, batch_size=[T, B], device=device)
    index = policy.encoder.group_index(pts.reshape(T * B, N, 3))
    for k, v in (index or {}).items():
        b.set(k, v.to(torch.int16).reshape(T, B, *v.shape[1:]))
    return b


def bench_kind(kind: str, args, device: torch.device) -> dict:
    if not 1 <= args.tasks <= len(ALL_TASKS):
        raise SystemExit(f"--tasks must be in 1..{len(ALL_TASKS)}, got {args.tasks}")
    tasks = list(ALL_TASKS[:args.tasks])  # distinct names (a config refuses repeats); they only label the heads here
    enc = _encoder(kind, args.preset)
    cfg = BCConfig(tasks=tasks, encoder=enc, batch_size=args.batch)
    stacked = build_policy(cfg).to(device).train()
    if args.compile:  # the stacked encoder's vmap call compiled (the grouping stays outside it)
        stacked.encoder._run = torch.compile(stacked.encoder._run, mode=None if args.compile == "default" else args.compile)
    alone = [build_policy(_one_task(cfg)).to(device).train() for _ in range(args.tasks)]
    for t, one in enumerate(alone):
        one.head.load_state_dict({k: v[t:t + 1] if v.ndim else v for k, v in stacked.head.state_dict().items()})
    g = torch.Generator().manual_seed(0)
    batches = [_batch(stacked, args.tasks, args.batch, args.points, device, g) for _ in range(args.steps + 2)]
    # correctness on this device: the first step's gradients, stacked vs alone (float32: relative error)
    opt = torch.optim.Adam(_param_groups(cfg, stacked))
    opts = [torch.optim.Adam(_param_groups(_one_task(cfg), one)) for one in alone]
    for m in [stacked, *alone]:  # drop-path draws differ between the two by construction
        for mod in m.modules():
            if type(mod).__name__ == "DropPath":
                mod.p = 0.0
    train_step(stacked, opt, batches[0])
    worst = 0.0
    grads = dict(stacked.encoder.net.m.named_parameters())
    for t, one in enumerate(alone):
        train_step(one, opts[t], batches[0][t:t + 1])
        # over the whole encoder's gradient (a parameter whose true gradient is 0, e.g. a bias before
        # a BatchNorm, holds only rounding noise: its own relative error means nothing)
        diff = torch.cat([(grads[n].grad[t] - p.grad).flatten() for n, p in one.encoder.named_parameters()])
        ref = torch.cat([p.grad.flatten() for _, p in one.encoder.named_parameters()])
        worst = max(worst, float(diff.norm() / ref.norm().clamp_min(1e-30)))
    times_s, times_a = [], []
    autocast = (lambda: torch.autocast(device.type, dtype=torch.bfloat16)) if args.bf16 else contextlib.nullcontext
    for i in range(1, args.steps + 2):
        _sync(device)
        t0 = time.perf_counter()
        with autocast():
            train_step(stacked, opt, batches[i])
        _sync(device)
        t1 = time.perf_counter()
        for t, one in enumerate(alone):
            with autocast():
                train_step(one, opts[t], batches[i][t:t + 1])
        _sync(device)
        t2 = time.perf_counter()
        if i > 1:  # the first is a warm-up
            times_s.append(t1 - t0)
            times_a.append(t2 - t1)
    group_ms = None
    pts = torch.rand(1000, args.points, 3, device=device) - 0.5
    if stacked.encoder.grouping_key() is not None:
        stacked.encoder.group_index(pts[:10])
        _sync(device)
        t0 = time.perf_counter()
        stacked.encoder.group_index(pts)
        _sync(device)
        group_ms = 1000 * (time.perf_counter() - t0)
    s, a = statistics.median(times_s), statistics.median(times_a)
    return {"kind": kind, "stacked_ms": 1000 * s, "alone_ms": 1000 * a, "ratio": a / s, "grad_rel_err": worst,
            "group_ms_per_1000": group_ms}


def _one_task(cfg: BCConfig) -> BCConfig:
    import dataclasses

    return dataclasses.replace(cfg, tasks=cfg.tasks[:1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--tasks", type=int, default=3)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--points", type=int, default=1024)
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--preset", default="small", help="clar_scratch's size")
    ap.add_argument("--kinds", default="clar,clar_scratch,pointnet,dp3")
    ap.add_argument("--compile", default=None, help="torch.compile the stacked encoder: default | reduce-overhead | max-autotune")
    ap.add_argument("--bf16", action="store_true", help="time the steps under bf16 autocast (the gradient check stays float32)")
    args = ap.parse_args()
    device = torch.device(args.device)
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else f"CPU ({torch.get_num_threads()} threads)"
    precision = ("bf16 autocast" if args.bf16 else "float32") + (f", compiled ({args.compile})" if args.compile else "")
    print(f"# stacked trained encoders: {args.tasks} tasks, batch {args.batch}, {args.points} points, {precision}, {name}, "
          f"torch {torch.__version__}\n")
    print("| encoder | stacked step (ms) | one-task steps in a loop (ms) | loop / stacked | gradient error (relative, whole encoder) "
          "| grouping (ms / 1,000 clouds) | one row's training, stacked (min) |")
    print("|---|---|---|---|---|---|---|")
    steps_per_row = 150 * -(-25 * 200 // args.batch)  # 150 epochs over 25 demos x 200 frames per task
    for kind in args.kinds.split(","):
        r = bench_kind(kind, args, device)
        gm = "-" if r["group_ms_per_1000"] is None else f"{r['group_ms_per_1000']:.1f}"
        print(f"| {kind} | {r['stacked_ms']:.1f} | {r['alone_ms']:.1f} | {r['ratio']:.2f}x | {r['grad_rel_err']:.1e} | {gm} "
              f"| {r['stacked_ms'] * steps_per_row / 60000:.1f} |", flush=True)


if __name__ == "__main__":
    main()
