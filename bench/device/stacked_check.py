"""GPU check (run it first whenever a machine comes): the stacked trained encoders train on CUDA.

For every trained row's encoder (``clar`` fine-tuned from the shipped checkpoint, ``clar_scratch``,
``pointnet``, ``dp3``), T tasks stacked (:class:`clar_rl.policies.StackedEncoder`, one ``vmap``
call) take the first ``--steps`` behaviour-cloning steps on random batches, and T one-task policies
take the same steps on their own slices of the same batches. Printed per (kind, T, precision): the
largest parameter difference between stacked encoder t and one-task encoder t after the steps
(and the largest change), their ratio over the whole encoder (norm of the difference / norm of the
change), the first step's whole-encoder gradient error, the milliseconds of a stacked step, and the
noise floor: the same ratio between two one-task runs on the same kernels whose start differs by
1e-7 (relative) in every trainable encoder weight. Drop-path is off (its draws differ by construction).

    python bench/device/stacked_check.py                      # CUDA, T = 1, 2, 5, 15, fp32 + bf16
    python bench/device/stacked_check.py --device cpu --tasks 1,2 --steps 3 --points 256

Exit status 1 when a step fails or a difference is not finite (a crash is the bug this checks for).
The first step's fp32 gradients agree to rounding; over 20 Adam steps any rounding-sized difference
grows (Adam turns near-zero gradients into +-lr steps), which the noise floor measures: compare the
ratio with it, not with zero. bf16 (autocast) differences are rounding-sized by nature.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
import traceback
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # bench/ on the path
from stacked_encoders import _batch, _encoder, _sync  # noqa: E402  (the benchmark's batches and configs)

from clar_rl.envs import ALL_TASKS  # noqa: E402
from clar_rl.stages.bc import BCConfig, build_policy, train_step  # noqa: E402
from clar_rl.stages.bc._training import _param_groups  # noqa: E402


def _no_drop_path(policy) -> None:
    for m in policy.modules():
        if type(m).__name__ == "DropPath":
            m.p = 0.0


def check(kind: str, T: int, precision: str, args, device: torch.device) -> dict:
    cfg = BCConfig(tasks=list(ALL_TASKS[:T]), encoder=_encoder(kind, args.preset), batch_size=args.batch)
    stacked = build_policy(cfg).to(device).train()
    alone = [build_policy(dataclasses.replace(cfg, tasks=[cfg.tasks[t]])).to(device).train() for t in range(T)]
    for t, one in enumerate(alone):
        one.head.load_state_dict({k: v[t:t + 1] if v.ndim else v for k, v in stacked.head.state_dict().items()})
    for p in [stacked, *alone]:
        _no_drop_path(p)
    g = torch.Generator().manual_seed(0)
    batches = [_batch(stacked, T, args.batch, args.points, device, g) for _ in range(args.steps)]
    opt = torch.optim.Adam(_param_groups(cfg, stacked))
    opts = [torch.optim.Adam(_param_groups(dataclasses.replace(cfg, tasks=[cfg.tasks[t]]), one)) for t, one in enumerate(alone)]
    if hasattr(stacked.encoder, "net"):  # a StackedEncoder: (T, ...) parameters
        params = dict(stacked.encoder.net.m.named_parameters())
    else:  # T = 1 builds a plain one-task encoder: view its parameters as (1, ...)
        params = {n: _Leading(p) for n, p in stacked.encoder.named_parameters()}
    init = {n: p.detach().clone() for n, p in params.items()}
    autocast = torch.autocast(device.type, dtype=torch.bfloat16, enabled=precision == "bf16")
    grad_err = 0.0
    times = []
    for i, batch in enumerate(batches):
        _sync(device)
        t0 = time.perf_counter()
        with autocast:
            train_step(stacked, opt, batch)
        _sync(device)
        times.append(time.perf_counter() - t0)
        for t, one in enumerate(alone):
            with autocast:
                train_step(one, opts[t], batch[t:t + 1])
            if i == 0:
                diff = torch.cat([(params[n].grad[t] - p.grad).flatten() for n, p in one.encoder.named_parameters()])
                ref = torch.cat([p.grad.flatten() for _, p in one.encoder.named_parameters()])
                grad_err = max(grad_err, float(diff.norm() / ref.norm().clamp_min(1e-30)))
    worst = moved = rel = 0.0
    for t, one in enumerate(alone):
        d = torch.cat([(params[n][t].detach() - p.detach()).flatten() for n, p in one.encoder.named_parameters()])
        c = torch.cat([(params[n][t].detach() - init[n][t]).flatten() for n, _ in one.encoder.named_parameters()])
        worst, moved = max(worst, float(d.abs().max())), max(moved, float(c.abs().max()))
        # whole-encoder: Adam turns a zero-gradient parameter's rounding noise into +-lr steps, so one
        # element's difference can reach the lr times the steps; the norm ratio says how far apart they are
        rel = max(rel, float(d.norm() / c.norm().clamp_min(1e-30)))
    step_ms = 1000 * (sorted(times[1:])[len(times[1:]) // 2] if len(times) > 1 else times[0])
    return {"max_param_diff": worst, "max_param_change": moved, "rel_diff": rel, "grad_rel_err": grad_err,
            "step_ms": step_ms}


def noise_floor(kind: str, precision: str, args, device: torch.device) -> float:
    """diff / change (whole encoder) between two one-task runs of the same steps on the same kernels,
    the second started 1e-7 (relative) away in every trainable encoder weight."""
    cfg = BCConfig(tasks=[ALL_TASKS[0]], encoder=_encoder(kind, args.preset), batch_size=args.batch)
    a, b = build_policy(cfg).to(device).train(), build_policy(cfg).to(device).train()
    b.load_state_dict(a.state_dict())
    for p in (a, b):
        _no_drop_path(p)
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for p in b.encoder.parameters():
            if p.requires_grad:
                p.mul_(1 + 1e-7 * torch.randn(p.shape, generator=g).to(device))
    init = {n: p.detach().clone() for n, p in a.encoder.named_parameters()}
    opts = [torch.optim.Adam(_param_groups(cfg, a)), torch.optim.Adam(_param_groups(cfg, b))]
    gen = torch.Generator().manual_seed(0)
    autocast = torch.autocast(device.type, dtype=torch.bfloat16, enabled=precision == "bf16")
    for _ in range(args.steps):
        batch = _batch(a, 1, args.batch, args.points, device, gen)
        with autocast:
            train_step(a, opts[0], batch)
            train_step(b, opts[1], batch)
    pa = dict(a.encoder.named_parameters())
    d = torch.cat([(pa[n] - p).detach().flatten() for n, p in b.encoder.named_parameters()])
    c = torch.cat([(pa[n] - init[n]).detach().flatten() for n in pa])
    return float(d.norm() / c.norm().clamp_min(1e-30))


class _Leading:
    """A one-task encoder's parameter indexed like a stacked one: ``x[0]`` is the parameter."""

    def __init__(self, p: torch.Tensor):
        self.p = p

    def __getitem__(self, t: int) -> torch.Tensor:
        assert t == 0
        return self.p

    @property
    def grad(self):
        return None if self.p.grad is None else self.p.grad.unsqueeze(0)

    def detach(self):
        return self.p.detach().unsqueeze(0)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--kinds", default="clar,clar_scratch,pointnet,dp3")
    ap.add_argument("--tasks", default="1,2,5,15", help="T values, comma-separated")
    ap.add_argument("--precisions", default="fp32,bf16")
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--points", type=int, default=1024)
    ap.add_argument("--preset", default="small", help="clar_scratch's size")
    args = ap.parse_args()
    device = torch.device(args.device)
    kinds = args.kinds.split(",")
    Ts = [int(x) for x in args.tasks.split(",")]
    precisions = args.precisions.split(",")
    for p in precisions:
        if p not in ("fp32", "bf16"):
            raise SystemExit(f"unknown precision {p!r}; choices: fp32, bf16")
    if any(not 1 <= T <= len(ALL_TASKS) for T in Ts):
        raise SystemExit(f"--tasks values must lie in 1..{len(ALL_TASKS)}, got {Ts}")
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else f"CPU ({torch.get_num_threads()} threads)"
    print(f"# stacked encoders, {args.steps} steps: stacked vs one-task runs, batch {args.batch}, "
          f"{args.points} points, {name}, torch {torch.__version__}\n")
    print("| encoder | T | precision | max param diff | max param change | diff / change (whole encoder) | "
          "grad error (1st step, rel.) | stacked step (ms) | noise floor (diff / change) |")
    print("|---|---|---|---|---|---|---|---|---|")
    failed = 0
    floors: dict[tuple[str, str], float] = {}
    for kind in kinds:
        for T in Ts:
            for prec in precisions:
                try:
                    if (kind, prec) not in floors:
                        floors[kind, prec] = noise_floor(kind, prec, args, device)
                    r = check(kind, T, prec, args, device)
                except Exception as err:  # noqa: BLE001 (the crash is the finding: report it and go on)
                    failed += 1
                    msg = str(err).splitlines()[0][:120]
                    print(f"| {kind} | {T} | {prec} | FAILED: {type(err).__name__}: {msg} | | | | | |", flush=True)
                    traceback.print_exc(file=sys.stderr)
                    continue
                ok = all(map(lambda v: v == v and v != float("inf"), r.values()))
                failed += not ok
                print(f"| {kind} | {T} | {prec} | {r['max_param_diff']:.2e} | {r['max_param_change']:.2e} | "
                      f"{r['rel_diff']:.1e} | {r['grad_rel_err']:.1e} | {r['step_ms']:.1f} | {floors[kind, prec]:.1e} |",
                      flush=True)
    print(f"\n{'ALL PASSED' if not failed else f'{failed} FAILED'}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
