"""Benchmark: CLAR pre-training samples per second and model FLOP utilisation.

A benchmark, not a test. In one process it times full training steps (forward with all four losses,
backward, AdamW) of the same model and batch:

* ``eager fp32``: the baseline, plain eager PyTorch in float32 (TF32 off);
* ``bf16``: bf16 autocast (fused scaled-dot-product attention kernels);
* ``bf16 + compile``: the same under ``torch.compile`` (skipped with ``--no-compile``); other
  ``torch.compile`` modes with ``--compile-modes default,max-autotune,reduce-overhead`` (CUDA graphs);
* every bf16 variant at each batch of ``--batch 256,512`` (eager fp32 at the first only).

Every configuration uses the recipe's optimizer (``clar_rl.training.build_optimizer``: fused AdamW on
CUDA). ``--group outside`` (default) computes the patch grouping (FPS + KNN, which sync with the host)
eagerly inside each timed step, then runs the (compiled) forward on the batch's precomputed indices,
as the pre-training driver does (``CLARPretrainer.add_group_indices``); ``--group inside`` leaves
it in the forward, where each host sync breaks the compiled graph. The table's ``graph breaks`` column
is ``torch._dynamo.explain``'s count for the forward of each compiled configuration.

``--profile N``: ``torch.profiler`` over N steps of bf16 and of bf16 + compile at the first batch; the kernels with the most
GPU time and the fraction of the step the GPU is busy (a launch-bound step leaves it idle) go into
``pretrain_profile.md`` beside the table.

Model FLOPs per step are counted by ``torch.utils.flop_counter.FlopCounterMode`` (matrix products,
convolutions, attention; forward + backward) and divided by the step time; MFU is that rate over the
bf16 matrix-product rate measured on this card in the same process (8192^3 bf16 matmul).

    python bench/pretrain.py                       # GPU host: base preset, batch 256
    python bench/pretrain.py --preset tiny --batch 8 --steps 3 --device cpu   # smoke run
    python bench/pretrain.py --batch 256,512 --compile-modes default,max-autotune --profile 3 --out OUT
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import torch
from tensordict import TensorDict

from clar_rl.core import keys
from clar_rl.models import build_pretrainer
from clar_rl.models import LOCAL_NEGATIVES
from clar_rl.ops import fovy_intrinsics
from clar_rl.training import COMPILE_MODES, build_optimizer


def synthetic_batch(b: int, n: int, views: int, size: int, num_tasks: int, device: str, seed: int = 0) -> TensorDict:
    """A batch shaped like real pre-training samples: a blob of points in front of two cameras that
    look at it, so projections land in the images and the local loss has valid patches."""
    g = torch.Generator().manual_seed(seed)
    pts = torch.randn(b, n, 3, generator=g) * torch.tensor([0.2, 0.15, 0.1]) + torch.tensor([0.0, 0.6, 0.15])
    extr = torch.eye(4).repeat(b, views, 1, 1)
    for v in range(views):
        # camera 1.2 m in front of the blob (-y side), looking at +y: camera z axis = -y (world)
        extr[:, v, :3, :3] = torch.tensor([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])
        extr[:, v, :3, 3] = torch.tensor([0.1 * v, -0.6, 0.15])
    batch = TensorDict(
        {
            keys.POINT_CLOUD: pts,
            keys.VIEWS: {
                keys.RGB: torch.randint(0, 256, (b, views, size, size, 3), generator=g, dtype=torch.uint8),
                keys.DEPTH: torch.zeros(b, views, size, size),  # all misses: every in-image patch counts
                keys.INTRINSICS: fovy_intrinsics(45.0, size, size).expand(b, views, 3, 3).clone(),
                keys.EXTRINSICS: extr,
            },
            keys.TASK_ID: torch.randint(0, num_tasks, (b,), generator=g),
        },
        batch_size=[b],
    )
    return batch.to(device)


def build(preset: str, device: str, num_tasks: int, text_dim: int = 384, local_negatives: str = "batch"):
    model = build_pretrainer({"encoder": {"preset": preset}, "image_teacher": {"kind": "scratch"}, "text_teacher": {"kind": "none"},
                              "pretrain": {"local_negatives": local_negatives}})
    # a task-text table as the recipe builds from a text teacher (precomputed, so no text model runs here)
    model.text_dim = text_dim
    model.text_head = torch.nn.Linear(model.encoder.out_dim, text_dim)
    model.set_task_text_features(torch.randn(num_tasks, text_dim, generator=torch.Generator().manual_seed(1)))
    return model.to(device)


GROUPING = ("outside", "inside", "producer")
GROUPING_WORDS = {"outside": "in each step outside the compiled forward", "inside": "inside the compiled forward",
                  "producer": "by the data producer"}
_INDEX_KEYS = (keys.PATCH_CENTER_INDEX, keys.PATCH_INDEX)


def step_fn(model, batch, opt, *, bf16: bool, device: str, group: str = "outside", grouper=None):
    """One training step. ``group="outside"``: ``grouper`` (the uncompiled pre-trainer) writes the
    grouping into the batch eagerly first, so the step pays for it but ``model`` (maybe compiled)
    does not run it; ``"inside"``: ``model`` groups the cloud itself; ``"producer"``: the batch
    arrives grouped (the stream's producer thread groups it, ``StreamData.set_group``), so the
    step holds no grouping at all (the grouping is written here once, and timed on its own)."""
    grouper = grouper or model
    if group == "producer":
        grouper.add_group_indices(batch)
    if group == "inside":
        for k in _INDEX_KEYS:
            if k in batch.keys():
                del batch[k]

    def step():
        opt.zero_grad(set_to_none=True)
        if group == "outside":
            grouper.add_group_indices(batch)
        with autocast(device, bf16):
            out = model(batch)
        out["loss"].backward()
        opt.step()
        return out

    return step


def autocast(device: str, bf16: bool):
    return torch.autocast(device_type="cuda" if device.startswith("cuda") else "cpu", dtype=torch.bfloat16, enabled=bf16)


def graph_breaks(model, batch, *, bf16: bool, device: str) -> int:
    """``torch._dynamo.explain``'s graph-break count of ``model(batch)`` (forward only; tracing, no
    code generation: cheap next to a compile)."""
    import torch._dynamo

    torch._dynamo.reset()
    with autocast(device, bf16):
        n = torch._dynamo.explain(model)(batch).graph_break_count
    torch._dynamo.reset()
    return n


def count_flops(fn) -> int:
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as fc:
        fn()
    return fc.get_total_flops()


def time_steps(fn, device: str, steps: int, warmup: int) -> float:
    for _ in range(warmup):
        fn()
    if device.startswith("cuda"):
        torch.cuda.synchronize()
    times = []
    for _ in range(steps):
        t0 = time.perf_counter()
        fn()
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def profile_steps(fn, device: str, steps: int, top: int = 15) -> list[str]:
    """``steps`` profiled calls of ``fn``: Markdown lines with the wall time, the GPU-busy fraction
    (summed kernel time / wall time) and the ``top`` kernels by GPU time."""
    from torch.autograd import DeviceType
    from torch.profiler import ProfilerActivity, profile

    cuda = device.startswith("cuda")
    acts = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if cuda else [])
    fn()
    if cuda:
        torch.cuda.synchronize()
    with profile(activities=acts) as prof:
        t0 = time.perf_counter()
        for _ in range(steps):
            fn()
        if cuda:
            torch.cuda.synchronize()
        wall = time.perf_counter() - t0
    attr = "self_device_time_total" if cuda else "self_cpu_time_total"
    # on CUDA the kernels themselves (an op's own entry repeats its kernels' time)
    events = [e for e in prof.key_averages() if getattr(e, attr) > 0 and (not cuda or e.device_type == DeviceType.CUDA)]
    busy = sum(getattr(e, attr) for e in events) / 1e6 if cuda else float("nan")
    lines = [f"{steps} steps, {wall / steps * 1e3:.1f} ms/step wall; GPU kernels {busy / steps * 1e3:.1f} ms/step "
             f"({busy / wall:.0%} of the wall time busy); {sum(e.count for e in events) // max(steps, 1)} kernels per step",
             "", "| kernel | calls per step | ms per step | share of kernel time |", "|---|---|---|---|"]
    total = sum(getattr(e, attr) for e in events) or 1.0
    for e in sorted(events, key=lambda e: -getattr(e, attr))[:top]:
        name = e.key.replace("|", "/")[:90]
        lines.append(f"| `{name}` | {e.count / steps:.0f} | {getattr(e, attr) / steps / 1e3:.2f} | {getattr(e, attr) / total:.0%} |")
    return lines


def matmul_rate(device: str) -> float:
    """Measured bf16 matrix-product FLOP/s of this card (8192^3)."""
    n = 8192 if device.startswith("cuda") else 1024
    a = torch.randn(n, n, device=device, dtype=torch.bfloat16)
    b = torch.randn(n, n, device=device, dtype=torch.bfloat16)
    sec = time_steps(lambda: a @ b, device, steps=20 if device.startswith("cuda") else 3, warmup=3)
    return 2 * n**3 / sec


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--preset", default="base")
    p.add_argument("--batch", default="256", help="one batch size or several, comma-separated")
    p.add_argument("--points", type=int, default=1024)
    p.add_argument("--views", type=int, default=2)
    p.add_argument("--image-size", type=int, default=128)
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--no-compile", action="store_true")
    p.add_argument("--compile-modes", default="default", help=f"torch.compile modes, comma-separated, of {list(COMPILE_MODES)}")
    p.add_argument("--local-negatives", default="batch", choices=list(LOCAL_NEGATIVES),
                   help="the local InfoNCE's negatives (CLARPretrainConfig.local_negatives)")
    p.add_argument("--group", default="outside", choices=list(GROUPING),
                   help="patch grouping (FPS + KNN): eagerly in each step outside the compiled forward, inside it, "
                        "or by the data producer (not in the step; timed alone)")
    p.add_argument("--profile", type=int, default=0, help="profile this many bf16 steps at the first batch")
    p.add_argument("--out", default=None)
    a = p.parse_args(argv)
    dev = a.device
    cuda = dev.startswith("cuda")
    hw = torch.cuda.get_device_name() if cuda else "CPU"
    num_tasks = 35
    batches = [int(b) for b in str(a.batch).split(",")]
    modes = [m.strip() for m in a.compile_modes.split(",") if m.strip()]
    bad = [m for m in modes if m not in COMPILE_MODES]
    if bad:
        p.error(f"unknown --compile-modes {bad}; valid: {list(COMPILE_MODES)}")
    peak = matmul_rate(dev)
    print(f"# CLAR pre-training benchmark: {hw}, preset {a.preset}, batch {a.batch}, {a.points} points, grouping {a.group}, "
          f"{a.views} views {a.image_size} px; measured bf16 matmul {peak / 1e12:.0f} TFLOP/s", flush=True)
    rows = []
    configs = [(batches[0], "eager fp32", False, None)]
    for b in batches:
        configs.append((b, "bf16", True, None))
        if not a.no_compile:
            configs += [(b, "bf16 + compile" + ("" if m == "default" else f" ({m})"), True, m) for m in modes]
    flops: dict[int, int] = {}
    profile_lines: list[str] = []
    group_ms = None  # --group producer: the grouping's own time, at the first configuration
    for b, name, bf16, mode in configs:
        torch.manual_seed(0)
        if cuda:
            torch.backends.cuda.matmul.allow_tf32 = False
            torch.backends.cudnn.allow_tf32 = False
        batch = synthetic_batch(b, a.points, a.views, a.image_size, num_tasks, dev)
        model = build(a.preset, dev, num_tasks, local_negatives=a.local_negatives)
        # dynamic=False: each batch size its own graph (a second size otherwise makes the batch
        # dimension symbolic, which the MAE mask's torch.rand cannot trace)
        run_model = torch.compile(model, mode=mode, dynamic=False) if mode else model
        opt = build_optimizer(model, lr=1e-4, weight_decay=0.05)  # the recipe's: fused AdamW on CUDA
        fn = step_fn(run_model, batch, opt, bf16=bf16, device=dev, group=a.group, grouper=model)
        if b not in flops:  # the same ops in either grouping (the step groups the cloud itself)
            flops[b] = count_flops(step_fn(model, batch, opt, bf16=False, device=dev, group=a.group))
        breaks = None
        if mode:
            if a.group == "outside":  # "producer": step_fn has grouped the batch already
                model.add_group_indices(batch)
            breaks = graph_breaks(model, batch, bf16=bf16, device=dev)
        try:
            sec = time_steps(fn, dev, a.steps, a.warmup + (2 if mode else 0))
            out = fn()
        except Exception as err:  # noqa: BLE001 - a failing variant is reported, not fatal
            print(f"  {name}, batch {b}: failed: {type(err).__name__}: {str(err)[:300]}", flush=True)
            continue
        rows.append({"batch": b, "config": name, "graph_breaks": breaks, "ms_per_step": sec * 1e3, "samples_per_s": b / sec,
                     "model_tflops": flops[b] / sec / 1e12, "mfu": flops[b] / sec / peak, "loss": float(out["loss"].detach())})
        print(f"  {name}, batch {b}: {b / sec:,.0f} samples/s, {sec * 1e3:.1f} ms/step, "
              + ("" if breaks is None else f"{breaks} graph breaks, ")
              + f"{flops[b] / sec / 1e12:.1f} TFLOP/s, MFU {flops[b] / sec / peak:.1%}", flush=True)
        if a.group == "producer" and group_ms is None:  # the producer thread's share of a batch: FPS + KNN alone
            group_ms = time_steps(lambda: model.add_group_indices(batch), dev, a.steps, a.warmup) * 1e3
            print(f"  grouping (FPS + KNN) alone, batch {b}: {group_ms:.1f} ms (in the producer thread)", flush=True)
        if a.profile and b == batches[0] and (name == "bf16" or name.startswith("bf16 + compile")):  # before and after compile
            profile_lines += ["", f"## profile: {name}, batch {b}", ""] + profile_steps(fn, dev, a.profile)
        del model, run_model, opt, batch
        if cuda:
            torch.cuda.empty_cache()
    base = rows[0]["samples_per_s"] / rows[0]["batch"] if rows and rows[0]["config"] == "eager fp32" else None
    lines = [
        f"# CLAR pre-training benchmark ({hw})",
        f"preset {a.preset}, local negatives per {a.local_negatives}, grouping {GROUPING_WORDS[a.group]}, {a.points} points, {a.views} views at {a.image_size} px, model FLOPs/sample "
        f"{flops[batches[0]] / batches[0] / 1e9:.1f} GFLOP (fwd+bwd, FlopCounterMode), bf16 matmul peak measured {peak / 1e12:.0f} TFLOP/s",
        "",
        "| config | batch | graph breaks | ms/step | samples/s | x eager fp32 | model TFLOP/s | MFU |",
        "|---|---|---|---|---|---|---|---|",
    ]
    if group_ms is not None:
        lines[1] += (f"; grouping (FPS + KNN) {group_ms:.1f} ms per batch of {batches[0]}, done by the stream's producer "
                     "thread and not in these step times")
    for r in rows:
        ratio = f"{r['samples_per_s'] / r['batch'] / base:.2f}" if base else ""
        gb = "" if r["graph_breaks"] is None else r["graph_breaks"]
        lines.append(f"| {r['config']} | {r['batch']} | {gb} | {r['ms_per_step']:.1f} | {r['samples_per_s']:,.0f} | {ratio} | "
                     f"{r['model_tflops']:.1f} | {r['mfu']:.1%} |")
    text = "\n".join(lines)
    print(text)
    if a.out:
        Path(a.out).mkdir(parents=True, exist_ok=True)
        (Path(a.out) / "pretrain_bench.md").write_text(text + "\n")
        if profile_lines:
            (Path(a.out) / "pretrain_profile.md").write_text("\n".join(["# CLAR pre-training step profile (" + hw + ")"] + profile_lines) + "\n")
    if profile_lines:
        print("\n".join(profile_lines))


if __name__ == "__main__":
    main()
