"""Expert success rates, MetaWorld on C MuJoCo vs batched on mujoco-warp, per task.

For each task, ``--episodes`` episodes of ``--max-steps`` steps with seeds ``seed .. seed + E - 1``:

* C MuJoCo: :class:`~clar_rl.envs.MetaWorldEnv` + MetaWorld's expert (:class:`~clar_rl.envs.experts.ScriptedExpert`),
  one episode per seed, spread over ``--procs`` processes;
* warp: one :class:`~clar_rl.envs.warp.MetaWorldWarpEnv` of E worlds (world i seeded
  ``seed + i``, so the same initial states) + the batched expert.

An episode succeeds if ``success`` is True at any step (the paper's protocol). Writes a per-task
Markdown/CSV table under ``--out`` after every task (a run cut short keeps its rows) and flags tasks
whose rates differ by more than 10 points.

    python bench/expert_parity.py --device cpu --tasks reach --episodes 4 --max-steps 60
    python bench/expert_parity.py --device cuda --out DIR          # 15 tasks x 100 episodes
"""

from __future__ import annotations

import argparse
import csv
import multiprocessing as mp
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import torch


def cpu_episodes(task: str, seeds: list[int], max_steps: int) -> list[bool]:
    """Success of MetaWorld's expert on C MuJoCo, one episode per seed."""
    torch.set_num_threads(1)
    from clar_rl.core import keys
    from clar_rl.envs import make_metaworld_env
    from clar_rl.envs.experts import ScriptedExpert

    expert = ScriptedExpert(task)
    out = []
    for s in seeds:
        env = make_metaworld_env(task, seed=s, max_steps=max_steps)
        td = env.reset()
        ok = False
        for _ in range(max_steps):
            td = env.step(expert(td))["next"]
            ok |= bool(td[keys.SUCCESS])
        out.append(ok)
        env.close()
    return out


def warp_episodes(task: str, n: int, seed: int, max_steps: int, device: str) -> tuple[list[bool], float]:
    from clar_rl.core import keys
    from clar_rl.envs.experts import BatchedScriptedExpert
    from clar_rl.envs.warp import MetaWorldWarpEnv

    t0 = time.perf_counter()
    env = MetaWorldWarpEnv(task, n, device=device, seed=seed, max_steps=max_steps, render_state=False,
                           reset_workers=0)  # one reset of n worlds: cheaper than spawning workers
    expert = BatchedScriptedExpert(task)
    td = env.reset()
    ever = torch.zeros(n, dtype=torch.bool, device=env.device)
    for _ in range(max_steps):
        td = env.step(expert(td))["next"]
        ever |= td[keys.SUCCESS][:, 0]
    env.close()
    return ever.cpu().tolist(), time.perf_counter() - t0


def main(argv=None):
    from clar_rl.envs import EVAL_TASKS

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--tasks", default=",".join(EVAL_TASKS))
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--max-steps", type=int, default=200)
    p.add_argument("--seed", type=int, default=1000)
    p.add_argument("--procs", type=int, default=max(1, (os.cpu_count() or 2) - 1))
    p.add_argument("--time-budget", type=float, default=None, help="seconds; tasks not started by then are skipped")
    p.add_argument("--out", default=None)
    a = p.parse_args(argv)
    tasks = [t.strip() for t in a.tasks.split(",") if t.strip()]
    seeds = list(range(a.seed, a.seed + a.episodes))
    out = Path(a.out) if a.out else None
    start = time.perf_counter()
    rows = []
    pool = ProcessPoolExecutor(a.procs, mp_context=mp.get_context("spawn"))
    print(f"# expert parity: {a.episodes} episodes x {a.max_steps} steps, device {a.device}, {a.procs} CPU procs",
          flush=True)
    try:
        for task in tasks:
            if a.time_budget is not None and time.perf_counter() - start > a.time_budget:
                print(f"  {task}: skipped (time budget)", flush=True)
                continue
            k = min(a.procs, len(seeds))
            chunks = [seeds[round(i * len(seeds) / k): round((i + 1) * len(seeds) / k)] for i in range(k)]
            futures = [pool.submit(cpu_episodes, task, c, a.max_steps) for c in chunks]  # run beside the GPU
            try:
                warp, warp_s = warp_episodes(task, a.episodes, a.seed, a.max_steps, a.device)
            except Exception as err:  # noqa: BLE001 - keep the other tasks
                print(f"  {task}: warp FAILED {type(err).__name__}: {err}", flush=True)
                warp, warp_s = None, float("nan")
            t0 = time.perf_counter()
            cpu = [ok for f in futures for ok in f.result()]
            cpu_rate = 100.0 * sum(cpu) / len(cpu)
            row = {"task": task, "episodes": a.episodes, "cpu_success_pct": cpu_rate}
            if warp is not None:
                warp_rate = 100.0 * sum(warp) / len(warp)
                both = sum(x == y for x, y in zip(cpu, warp))
                row.update(warp_success_pct=warp_rate, diff_pts=warp_rate - cpu_rate,
                           within_10=abs(warp_rate - cpu_rate) <= 10.0, same_outcome_pct=100.0 * both / len(cpu),
                           warp_s=warp_s)
            rows.append(row)
            print(f"  {task}: C {cpu_rate:.0f}%  warp {row.get('warp_success_pct', float('nan')):.0f}%  "
                  f"(warp {warp_s:.1f} s, C waited {time.perf_counter() - t0:.1f} s)", flush=True)
            write(out, rows, a)
    finally:
        pool.shutdown(wait=False, cancel_futures=True)
    print(table(rows, a))


def table(rows, a) -> str:
    cols = ["task", "episodes", "cpu_success_pct", "warp_success_pct", "diff_pts", "within_10", "same_outcome_pct",
            "warp_s"]
    lines = [f"# expert success, C MuJoCo vs mujoco-warp ({a.episodes} episodes x {a.max_steps} steps, "
             f"seeds {a.seed}..{a.seed + a.episodes - 1}, device {a.device})", "",
             "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in rows:
        lines.append("| " + " | ".join(f"{r[c]:.1f}" if isinstance(r.get(c), float) else str(r.get(c, ""))
                                       for c in cols) + " |")
    return "\n".join(lines)


def write(out, rows, a) -> None:
    if out is None:
        return
    out.mkdir(parents=True, exist_ok=True)
    (out / "expert_parity.md").write_text(table(rows, a) + "\n")
    fields = sorted({k for r in rows for k in r})
    with open(out / "expert_parity.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        w.writerows(rows)


if __name__ == "__main__":
    sys.exit(main())
