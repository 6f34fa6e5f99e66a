"""Benchmark: one behaviour-cloning evaluation (E rollouts x 200 steps per task) on each physics backend.

A benchmark, not a test. It runs the library's own evaluation, :func:`clar_rl.stages.bc.evaluate_policy`
over :func:`clar_rl.stages.bc.make_eval_pool`, with a frozen CLAR policy: the shipped checkpoint's encoder
and a fresh multi-head MLP. The weights don't change the cost, and an untrained policy never
succeeds, so no rollout stops early. It prints Markdown tables and writes MD/CSV under ``--out``
after every section.

For each backend (``--backends``), with all tasks in ONE pool (the way ``recipes/bc.py``
evaluates):

* ``build_s``: building the pool (envs, render scenes);
* ``first_s``: the first evaluation (Warp kernel loading, CUDA graph capture, the encoder's first
  calls);
* ``eval_s``: the next evaluations, median of ``--repeats``, and ``per_task_s = eval_s / tasks``.
  This is the issue's figure: "one evaluation of 25 rollouts x 200 steps ... per task".

Then one more evaluation with every stage timed (``torch.cuda.synchronize`` around each stage, so
the stages add up to more than ``eval_s``): physics step, each transform of the point-cloud chain,
the encoder, the head, the rest of the rollout loop.

    python bench/eval_speed.py --device cpu --tasks reach --episodes 2 --steps 5 --repeats 1   # smoke run
    python bench/eval_speed.py --device cuda --out DIR                                        # GPU host
"""

from __future__ import annotations

import argparse
import csv
import statistics
import sys
import time
from collections import defaultdict
from pathlib import Path

import torch

from clar_rl.envs import EVAL_TASKS
from clar_rl.stages.bc import BCConfig, EncoderConfig, build_policy, evaluate_policy, make_eval_pool

CHECKPOINT = str(Path(__file__).resolve().parents[1] / "assets/checkpoints/clar_small_metaworld35/step_001002")


def sync(device: str) -> None:
    if str(device).startswith("cuda"):
        torch.cuda.synchronize()


class StageTimer:
    """Wall time per stage, with the device synchronised before and after each timed call."""

    def __init__(self, device: str):
        self.device = device
        self.total: dict[str, float] = defaultdict(float)
        self.calls: dict[str, int] = defaultdict(int)
        self._t0: dict[str, float] = {}

    def start(self, name: str) -> None:
        sync(self.device)
        self._t0[name] = time.perf_counter()

    def stop(self, name: str) -> None:
        sync(self.device)
        self.total[name] += time.perf_counter() - self._t0.pop(name)
        self.calls[name] += 1

    def hook_module(self, module: torch.nn.Module, name: str) -> list:
        return [module.register_forward_pre_hook(lambda *_: self.start(name)),
                module.register_forward_hook(lambda *_: self.stop(name))]

    def wrap(self, obj, attr: str, name: str) -> None:
        fn = getattr(obj, attr)

        def timed(*args, **kwargs):
            self.start(name)
            try:
                return fn(*args, **kwargs)
            finally:
                self.stop(name)

        setattr(obj, attr, timed)


def bench_backend(backend: str, a, tasks: list[str]) -> tuple[dict, list[dict]]:
    cfg = BCConfig(tasks=tasks, encoder=EncoderConfig(checkpoint=a.checkpoint), eval_episodes=a.episodes,
                   eval_steps=a.steps, device=a.device, render_device=a.device, num_workers=a.workers,
                   backend=backend, progress=False, stop_when_all_succeeded=False)
    identity = {"steps": a.steps, "cameras": ["corner"], "height": a.size, "width": a.size,
                "num_points": a.points, "crop": None, "colors": False}
    policy = build_policy(cfg).to(a.device).eval()
    t0 = time.perf_counter()
    pool = make_eval_pool(cfg, identity, tasks)
    build_s = time.perf_counter() - t0
    row = {"backend": pool.backend, "tasks": len(tasks), "episodes_per_task": a.episodes, "steps": a.steps,
           "build_s": build_s}
    stages: list[dict] = []
    try:
        sync(a.device)
        t0 = time.perf_counter()
        evaluate_policy(policy, pool, cfg)
        sync(a.device)
        row["first_s"] = time.perf_counter() - t0
        times = []
        for _ in range(a.repeats):
            t0 = time.perf_counter()
            res = evaluate_policy(policy, pool, cfg)
            sync(a.device)
            times.append(time.perf_counter() - t0)
        row["eval_s"] = statistics.median(times)
        row["per_task_s"] = row["eval_s"] / len(tasks)
        row["env_steps_per_s"] = len(tasks) * a.episodes * a.steps / row["eval_s"]
        row["successes"] = sum(r["successes"] for r in res.values())
        if a.stages:
            stages = stage_breakdown(policy, pool, cfg, a)
        if a.profile and a.out:
            profile(policy, pool, cfg, a, Path(a.out) / f"profile_{pool.backend}.txt")
    finally:
        pool.close()
    return row, stages


def stage_breakdown(policy, pool, cfg, a) -> list[dict]:
    timer = StageTimer(a.device)
    hooks = []
    for task, chain in pool.chains.items():
        for t in chain.transforms:
            hooks += timer.hook_module(t, f"cloud: {type(t).__name__}")
    hooks += timer.hook_module(policy.encoder, "policy: encoder")
    hooks += timer.hook_module(policy.head, "policy: head")
    timer.wrap(pool.physics, "step", "physics step")
    timer.wrap(pool.physics, "reset", "physics reset")
    try:
        sync(a.device)
        t0 = time.perf_counter()
        evaluate_policy(policy, pool, cfg)
        sync(a.device)
        total = time.perf_counter() - t0
    finally:
        for h in hooks:
            h.remove()
        del pool.physics.step, pool.physics.reset  # back to the class's methods
    steps = a.steps
    rows = [{"stage": k, "s_total": v, "ms_per_step": 1e3 * v / steps, "calls": timer.calls[k]}
            for k, v in sorted(timer.total.items(), key=lambda kv: -kv[1])]
    timed = sum(timer.total.values())
    rows.append({"stage": "rest of the loop (observe glue, policy glue, success)", "s_total": total - timed,
                 "ms_per_step": 1e3 * (total - timed) / steps, "calls": steps})
    rows.append({"stage": "TOTAL (synchronised)", "s_total": total, "ms_per_step": 1e3 * total / steps, "calls": steps})
    return rows


def profile(policy, pool, cfg, a, path: Path) -> None:
    """torch.profiler tables (by self CPU time, by call count) of one evaluation of ``--profile-steps`` steps."""
    from dataclasses import replace

    from torch.profiler import ProfilerActivity
    from torch.profiler import profile as torch_profile

    acts = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if a.device.startswith("cuda") else [])
    short = replace(cfg, eval_steps=a.profile_steps)
    with torch_profile(activities=acts) as prof:
        evaluate_policy(policy, pool, short)
        sync(a.device)
    avg = prof.key_averages()
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(
        f"# {a.profile_steps} steps, {len(pool.task_names)} tasks\n\n## by self CPU time\n"
        + avg.table(sort_by="self_cpu_time_total", row_limit=45)
        + "\n\n## by count\n" + avg.table(sort_by="count", row_limit=30)
        + ("\n\n## by CUDA time\n" + avg.table(sort_by="self_device_time_total", row_limit=30) if len(acts) > 1 else "")
    )


def md_table(rows: list[dict], cols: list[str]) -> str:
    def fmt(v):
        return f"{v:.3f}" if isinstance(v, float) else str(v)

    out = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    out += ["| " + " | ".join(fmt(r.get(c, "")) for c in cols) + " |" for r in rows]
    return "\n".join(out)


def write(out: Path | None, name: str, rows: list[dict], cols: list[str], header: str) -> None:
    text = f"{header}\n\n{md_table(rows, cols)}\n"
    print(text, flush=True)
    if out is None:
        return
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{name}.md").write_text(text)
    with open(out / f"{name}.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--tasks", default=",".join(EVAL_TASKS))
    p.add_argument("--episodes", type=int, default=25)
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--backends", default="warp,cpu")
    p.add_argument("--workers", type=int, default=16, help="cpu backend: ParallelEnv workers")
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--size", type=int, default=128)
    p.add_argument("--points", type=int, default=1024)
    p.add_argument("--checkpoint", default=CHECKPOINT)
    p.add_argument("--no-stages", dest="stages", action="store_false")
    p.add_argument("--profile", action="store_true", help="write torch.profiler tables under --out")
    p.add_argument("--profile-steps", type=int, default=10)
    p.add_argument("--out", default=None)
    a = p.parse_args(argv)
    tasks = [t.strip() for t in a.tasks.split(",") if t.strip()]
    out = Path(a.out) if a.out else None
    gpu = torch.cuda.get_device_name() if a.device.startswith("cuda") else "cpu"
    header = (f"# one evaluation: {len(tasks)} tasks x {a.episodes} rollouts x {a.steps} steps, 1 camera "
              f"{a.size} px, {a.points} points, frozen CLAR + MLP heads ({gpu})")
    rows = []
    for backend in [b.strip() for b in a.backends.split(",") if b.strip()]:
        row, stages = bench_backend(backend, a, tasks)
        rows.append(row)
        write(out, "eval_speed", rows, ["backend", "tasks", "episodes_per_task", "steps", "build_s", "first_s",
                                         "eval_s", "per_task_s", "env_steps_per_s", "successes"], header)
        if stages:
            write(out, f"eval_stages_{row['backend']}", stages, ["stage", "s_total", "ms_per_step", "calls"],
                  f"# stages of one evaluation, {row['backend']} backend, synchronised ({gpu})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
