"""The table of bench/bc_protocol_cpu.sh: per config (runs ``<O>/<config>_seed<s>``), over its seeds,
best / final / last-3 / selected success, what each selection rule would have chosen, and the
best a policy that never changed would report (so the best-final gap splits into decay and
best-of-K luck). Usage: ``python bench/bc_protocol_table.py OUT_DIR`` (writes OUT_DIR/bc_protocol.md).
"""

from __future__ import annotations

import csv
import json
import math
import sys
from collections import defaultdict
from pathlib import Path

from clar_rl.stages.bc import selected_epochs, wilson_interval


def history(run: Path) -> list[dict]:
    rows: dict[int, dict] = {}
    with open(run / "history.csv", newline="") as f:
        for r in csv.DictReader(f):
            h = rows.setdefault(int(r["epoch"]), {"epoch": int(r["epoch"]), "tasks": {}})
            t = {"success_rate": float(r["success_rate"]), "successes": int(r["successes"]), "n": int(r["n"]),
                 "val_mse": float(r["val_mse"])}
            if r.get("val_successes"):
                t.update(val_successes=int(r["val_successes"]), val_n=int(r["val_n"]))
            h["tasks"][r["task"]] = t
    return [rows[e] for e in sorted(rows)]


def stationary_best(p: float, n: int, k: int) -> float:
    """E[max of k independent Binomial(n, p) / n]: the best of k evaluations of a policy that never changes."""
    cdf, acc = [], 0.0
    for i in range(n + 1):
        acc += math.comb(n, i) * p**i * (1 - p) ** (n - i)
        cdf.append(min(1.0, acc))
    return sum((1 - (cdf[i - 1] ** k if i else 0.0)) for i in range(1, n + 1)) / n


def main(root: Path) -> str:
    runs = defaultdict(list)
    for d in sorted(root.iterdir()):
        if d.is_dir() and (d / "results.json").exists() and "_seed" in d.name:
            runs[d.name.rsplit("_seed", 1)[0]].append(d)
    lines = ["| config | settings | seeds | best | final | last-3 | selected (val rollouts) | selected (val MSE) | "
             "best - final | stationary best | train s | eval s | val eval s |",
             "|" + "---|" * 13]
    per_task = []
    for name, ds in runs.items():
        res = [json.loads((d / "results.json").read_text()) for d in ds]
        hist = [history(d) for d in ds]
        tasks = list(res[0]["tasks"])
        acc = defaultdict(lambda: [0.0, 0, 0])  # measure -> [sum of rates, successes, rollouts]
        stat = []
        for r, h in zip(res, hist):
            by = {e["epoch"]: e for e in h}
            picks = {"val_mse": selected_epochs(h, tasks, "val_mse")}
            if all("val_successes" in h[0]["tasks"][t] for t in tasks):
                picks["val_rollouts"] = selected_epochs(h, tasks, "val_rollouts")
            for t in tasks:
                tr = r["tasks"][t]
                n = tr["episodes"]
                for m in ("best", "final", "last3"):
                    acc[m][0] += tr[f"{m}_success"]
                    acc[m][1] += round(tr[f"{m}_success"] * n)
                    acc[m][2] += n
                for rule, pick in picks.items():
                    e = by[pick[t]]["tasks"][t]
                    acc[rule][0] += e["success_rate"]
                    acc[rule][1] += e["successes"]
                    acc[rule][2] += e["n"]
                stat.append(stationary_best(tr["final_success"], n, len(h)))
                per_task.append((name, r["seed"], t, tr["best_success"], tr["final_success"],
                                 by[picks["val_mse"][t]]["tasks"][t]["success_rate"],
                                 by[picks["val_rollouts"][t]]["tasks"][t]["success_rate"] if "val_rollouts" in picks else None))
        k = len(res) * len(tasks)

        def cell(m: str) -> str:
            if m not in acc:
                return "-"
            s, succ, n = acc[m]
            lo, hi = wilson_interval(succ, n)
            return f"{100 * s / k:.1f} ({100 * lo:.0f}-{100 * hi:.0f})"

        settings = ", ".join(f"{a}={b}" for a, b in res[0]["protocol_settings"].items()
                             if b not in (0.0, "constant"))
        t = lambda key: sum(r["timings"].get(key, 0.0) for r in res) / len(res)  # noqa: E731
        lines.append(f"| {name} | {res[0]['protocol']}{': ' + settings if settings else ''} | "
                     f"{','.join(str(r['seed']) for r in res)} | {cell('best')} | {cell('final')} | {cell('last3')} | "
                     f"{cell('val_rollouts')} | {cell('val_mse')} | "
                     f"{100 * (acc['best'][0] - acc['final'][0]) / k:+.1f} | {100 * sum(stat) / len(stat):.1f} | "
                     f"{t('train_s'):.0f} | {t('eval_s'):.0f} | {t('val_eval_s'):.0f} |")
    lines += ["", "Success in % (mean over tasks and seeds; 95 % Wilson interval over the pooled rollouts). "
              "Stationary best: E[best of the run's evaluations] for a policy whose success never changed from its final "
              "one (the part of best - final that is selection luck, not decay).", "",
              "| config | seed | task | best | final | selected (val MSE) | selected (val rollouts) |", "|---|---|---|---|---|---|---|"]
    pct = lambda x: "-" if x is None else f"{100 * x:.0f}"  # noqa: E731
    lines += [f"| {c} | {s} | {t} | {pct(b)} | {pct(f)} | {pct(m)} | {pct(v)} |" for c, s, t, b, f, m, v in per_task]
    text = "\n".join(lines) + "\n"
    (root / "bc_protocol.md").write_text(text)
    return text


if __name__ == "__main__":
    print(main(Path(sys.argv[1])))
