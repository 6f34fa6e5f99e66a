"""Behaviour-cloning results: best / final success per task from a run's evaluation history, 95 %
Wilson intervals, and the files a run writes (results.json / .csv / .md, history.csv, success.png).

Pure functions of the history (no training, no envs): :mod:`clar_rl.stages.bc` calls them at the end of a
run, the tables (:mod:`clar_rl.experiments.tables`) read what they wrote.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Any

from clar_rl.rollout import eval_seeds
from clar_rl.stages.bc._config import EncoderConfig
from clar_rl.storage.manifest import strict, to_json

__all__ = ["wilson_interval", "eval_backend", "eval_cameras", "summarize", "results_table", "write_results",
           "plot_history"]


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """95 % Wilson score interval of a binomial proportion."""
    if n == 0:
        return (0.0, 1.0)
    p = successes / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return (max(0.0, centre - half), min(1.0, centre + half))


def eval_backend(history: list[dict[str, Any]]) -> str:
    """The physics the evaluations of ``history`` ran on (``"cpu"``, ``"warp"``; ``"cpu+warp"`` for a
    run resumed on the other backend)."""
    return "+".join(dict.fromkeys(h["backend"] for h in history)) or "none"


def eval_cameras(history: list[dict[str, Any]]) -> list[list[str]]:
    """The distinct camera sets the evaluations of ``history`` rendered, in order (more than one only
    for a run resumed with ``resume_allow_changes=[eval_cameras]``)."""
    out: list[list[str]] = []
    for h in history:
        if h["cameras"] not in out:
            out.append(list(h["cameras"]))
    return out


def summarize(cfg: Any, history: list[dict[str, Any]], identity: dict[str, Any], timings: dict[str, float]) -> dict[str, Any]:
    """best / final success per task from the evaluation history."""
    tasks = {}
    for t in cfg.tasks:
        rows = [(h["epoch"], h["tasks"][t]) for h in history]
        if not rows:
            continue
        best_epoch, best = max(rows, key=lambda r: (r[1]["success_rate"], -r[0]))
        final_epoch, final = rows[-1]
        tasks[t] = {
            "best_success": best["success_rate"], "best_epoch": best_epoch,
            "best_ci95": wilson_interval(best["successes"], best["n"]),
            "final_success": final["success_rate"], "final_epoch": final_epoch,
            "final_ci95": wilson_interval(final["successes"], final["n"]),
            "final_val_mse": final["val_mse"], "episodes": final["n"],
            "eval_seeds": [eval_seeds(t, final["n"])[0], eval_seeds(t, final["n"])[-1]],
        }
    mean = lambda k: sum(v[k] for v in tasks.values()) / max(1, len(tasks))  # noqa: E731
    return {
        "config": cfg.to_dict(), "demos": identity, "seed": cfg.seed, "tasks": tasks,
        "eval_backend": eval_backend(history),
        "eval_cameras": eval_cameras(history),
        "mean_best_success": mean("best_success"), "mean_final_success": mean("final_success"),
        "timings": timings, "interval": "95 % Wilson score interval over the episodes of one evaluation",
    }


def results_table(results: dict[str, Any]) -> str:
    lines = [
        "| task | best success | (95 % CI) | best epoch | final success | (95 % CI) | val MSE | episodes |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for t, r in results["tasks"].items():
        lines.append(
            f"| {t} | {100 * r['best_success']:.0f} % | {100 * r['best_ci95'][0]:.0f}-{100 * r['best_ci95'][1]:.0f} | "
            f"{r['best_epoch']} | {100 * r['final_success']:.0f} % | {100 * r['final_ci95'][0]:.0f}-"
            f"{100 * r['final_ci95'][1]:.0f} | {_mse(r['final_val_mse'])} | {r['episodes']} |"
        )
    lines.append(f"| **mean** | **{100 * results['mean_best_success']:.1f} %** | | | "
                 f"**{100 * results['mean_final_success']:.1f} %** | | | |")
    return "\n".join(lines)


def _mse(v: float | None) -> str:
    """A validation MSE for the table: ``-`` where there is none (no validation demos: null in results.json)."""
    return "-" if v is None or not math.isfinite(v) else f"{v:.4f}"


def write_results(run_dir: Path, results: dict[str, Any], history: list[dict[str, Any]]) -> dict[str, Any]:
    """results.json / .csv / .md, history.csv and success.png; returns the results as results.json
    holds them (strict JSON: a validation MSE without validation demos is ``null``, not NaN)."""
    run_dir = Path(run_dir)
    results = strict(results)
    (run_dir / "results.json").write_text(to_json(results, indent=2))
    with open(run_dir / "results.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["task", "best_success", "best_ci_low", "best_ci_high", "best_epoch", "final_success",
                    "final_ci_low", "final_ci_high", "final_val_mse", "episodes", "seed"])
        for t, r in results["tasks"].items():
            w.writerow([t, r["best_success"], *r["best_ci95"], r["best_epoch"], r["final_success"], *r["final_ci95"],
                        r["final_val_mse"], r["episodes"], results["seed"]])
    with open(run_dir / "history.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["epoch", "task", "success_rate", "successes", "n", "val_mse", "train_loss"])
        for h in history:
            for t, r in h["tasks"].items():
                w.writerow([h["epoch"], t, r["success_rate"], r["successes"], r["n"], r["val_mse"], h["train_loss"]])
    cfg = results["config"]
    enc = cfg["encoder"]
    frozen = EncoderConfig.from_stored(enc).is_frozen
    md = [f"# behaviour cloning: {', '.join(results['tasks'])}", "",
          f"encoder {enc['kind']} ({'frozen' if frozen else 'trained'}"
          f"{', ' + str(enc['checkpoint']) if enc['kind'] == 'clar' else ''}); {cfg['num_train']} train + {cfg['num_val']} val "
          f"demos; {cfg['epochs']} epochs, batch {cfg['batch_size']}, Adam {cfg['lr']}; evaluation every "
          f"{cfg['eval_every']} epochs, {cfg['eval_episodes']} rollouts, success at any step, "
          f"{results.get('eval_backend', 'cpu')} physics, cameras "
          f"{' then '.join('+'.join(c) for c in results.get('eval_cameras') or []) or '-'}; seed {results['seed']}; "
          f"{results['interval']}.", "", results_table(results), "",
          "timings (s): " + ", ".join(f"{k} {v:.1f}" for k, v in results["timings"].items())]
    (run_dir / "results.md").write_text("\n".join(md) + "\n")
    plot_history(history, run_dir / "success.png")
    return results


def plot_history(history: list[dict[str, Any]], path: Path) -> Path | None:
    if not history:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    tasks = list(history[0]["tasks"])
    epochs = [h["epoch"] for h in history]
    for t in tasks:
        ax.plot(epochs, [100 * h["tasks"][t]["success_rate"] for h in history], marker="o", label=t, alpha=0.7)
    if len(tasks) > 1:
        ax.plot(epochs, [100 * h["mean_success"] for h in history], color="k", lw=2, label="mean")
    ax.set_xlabel("epoch")
    ax.set_ylabel("success (%)")
    ax.set_ylim(-5, 105)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
