"""GPU host: ``bc.compile``'s path (``StackedEncoder.compile_forward``, inductor) against the eager
stacked step on CUDA: the output and every gradient of one step, and a few timed steps of each.

    python bench/device/compile_check.py [--tasks 5] [--kind clar_scratch] [--bf16]

Exit status 1 when the compiled step fails or differs beyond rounding.
"""

from __future__ import annotations

import argparse
import sys
import time

import torch

from clar_rl.stages.bc import BCConfig, EncoderConfig, build_policy


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--tasks", type=int, default=5)
    ap.add_argument("--kind", default="clar_scratch")
    ap.add_argument("--preset", default="small")
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--points", type=int, default=1024)
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--bf16", action="store_true")
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--backend", default="inductor", help="torch.compile backend (eager: a CPU smoke run of the trace)")
    args = ap.parse_args()
    tasks = ["reach", "handle-pull", "assembly", "shelf-place", "hand-insert", "hammer", "lever-pull"][: args.tasks]
    enc = EncoderConfig(kind=args.kind, preset=args.preset, checkpoint=None) if args.kind == "clar_scratch" else \
        EncoderConfig(kind=args.kind, frozen=False)
    cfg = BCConfig(tasks=tasks, encoder=enc, run_dir="x", compile=True)
    g = torch.Generator().manual_seed(0)
    dev = torch.device(args.device)
    pts = (torch.rand(args.tasks, args.batch, args.points, 3, generator=g) * 0.6 - 0.3).to(dev)
    sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)
    out, grads, ms = {}, {}, {}
    for compiled in (False, True):
        torch.manual_seed(0)
        policy = build_policy(cfg).to(dev).train()
        for m in policy.modules():  # drop-path draws differ between the eager and the compiled call
            if type(m).__name__ == "DropPath":
                m.p = 0.0
        if compiled:
            policy.encoder.compile_forward(backend=args.backend)
        prepared = policy.encoder.prepare(pts)
        times = []
        for step in range(args.steps + 1):
            policy.zero_grad(set_to_none=True)
            sync()
            t = time.perf_counter()
            with torch.autocast(dev.type, dtype=torch.bfloat16, enabled=args.bf16):
                y = policy.encoder(*prepared)
            y.float().square().mean().backward()
            sync()
            times.append(time.perf_counter() - t)
            if step == 0:
                out[compiled] = y.detach().float()
                grads[compiled] = {n: p.grad.detach().clone() for n, p in policy.encoder.named_parameters()
                                   if p.grad is not None}
        ms[compiled] = 1000 * sorted(times[1:])[len(times[1:]) // 2]
    rel = lambda a, b: float((a - b).norm() / b.norm().clamp_min(1e-12))  # noqa: E731
    out_err = rel(out[True], out[False])
    # the whole encoder's gradient, as bench/device/stacked_check.py reads it: a parameter whose true
    # gradient is zero (a bias before a norm) has a rounding-noise gradient with a relative error ~1
    names = sorted(grads[False])
    flat = {c: torch.cat([grads[c][n].flatten().float() for n in names]) for c in (False, True)}
    grad_err = rel(flat[True], flat[False])
    worst = max(names, key=lambda n: rel(grads[True][n], grads[False][n]))
    share = float(grads[False][worst].norm() / flat[False].norm())
    tol = 5e-2 if args.bf16 else 1e-3
    ok = grads[True].keys() == grads[False].keys() and out_err < tol and grad_err < tol
    where = torch.cuda.get_device_name() if dev.type == "cuda" else "cpu"
    print(f"# compile_forward ({args.backend}) on {where}, {args.kind}, T={args.tasks}, batch {args.batch}, "
          f"{args.points} points, {'bf16 autocast' if args.bf16 else 'float32'}, torch {torch.__version__}\n")
    print("| step | eager (ms) | compiled (ms) | eager / compiled | output error (rel.) | gradient error (rel., whole "
          "encoder) | worst parameter: error (its share of the gradient norm) |")
    print("|---|---|---|---|---|---|---|")
    print(f"| encoder forward + backward | {ms[False]:.1f} | {ms[True]:.1f} | {ms[False] / ms[True]:.2f}x | "
          f"{out_err:.1e} | {grad_err:.1e} | {worst}: {rel(grads[True][worst], grads[False][worst]):.1e} ({share:.1e}) |")
    print("\nPASSED" if ok else f"\nFAILED (tolerance {tol})")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
