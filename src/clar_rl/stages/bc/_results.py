"""Behaviour-cloning results: best / final success per task from a run's evaluation history, 95 %
Wilson intervals, and the files a run writes (results.json / .csv / .md, history.csv, success.png):
pure functions of the history.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Any

from clar_rl.rollout import eval_seeds
from clar_rl.stages.bc._config import EncoderConfig
from clar_rl.storage.manifest import strict, to_json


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
    return [list(c) for c in dict.fromkeys(tuple(h["cameras"]) for h in history)]


#: what each reported checkpoint of a run is (the tables print these under their blocks)
MEASURES = {
    "best": "the plain maximum over the evaluations, per task (optimistic: chosen on the very rollouts it "
            "reports; the paper's and Lift3D's figure)",
    "final": "the last evaluation",
    "last3": "the mean of the last 3 evaluations (DP3 averages its top evaluations)",
    "selected": "the evaluation of each task's checkpoint chosen without the evaluation rollouts "
                "(select: val_mse, lowest MSE on the validation demos; val_rollouts, most successes in "
                "rollouts from validation seeds, disjoint from the evaluation's); deployable as selected/",
}


def selected_epochs(history: list[dict[str, Any]], tasks: list[str], select: str,
                    multitask: bool = False) -> dict[str, int]:
    """task -> the epoch of its ``selected`` checkpoint among the evaluations of ``history``:
    ``select="val_mse"``, the lowest validation MSE (a NaN MSE, no validation demos: the last
    evaluation); ``"val_rollouts"``, the most validation-rollout successes (ties: the lowest MSE);
    then the earliest. ``multitask``: one epoch for every task (MSEs averaged, successes summed).
    The choice over a prefix of ``history`` is the prefix's own or its last row: updatable."""
    if not history:
        return {}
    out: dict[str, int] = {}
    for group in ([list(tasks)] if multitask else [[t] for t in tasks]):
        def score(h: dict[str, Any]) -> tuple[float, ...]:
            rows = [h["tasks"][t] for t in group]
            mse = sum(r["val_mse"] for r in rows) / len(rows)
            if select == "val_rollouts":
                return (-float(sum(r["val_successes"] for r in rows)), mse)
            return (mse,)

        if select == "val_mse" and any(math.isnan(score(h)[0]) for h in history):
            pick = history[-1]
        else:
            pick = min(history, key=lambda h: (*score(h), h["epoch"]))
        for t in group:
            out[t] = int(pick["epoch"])
    return out


def summarize(cfg: Any, history: list[dict[str, Any]], identity: dict[str, Any], timings: dict[str, float]) -> dict[str, Any]:
    """best / final / last-3 / selected success per task from the evaluation history (see :data:`MEASURES`)."""
    tasks = {}
    picked = selected_epochs(history, list(cfg.tasks), cfg.select, multitask=cfg.multitask)
    for t in cfg.tasks:
        rows = [(h["epoch"], h["tasks"][t]) for h in history]
        if not rows:
            continue
        best_epoch, best = max(rows, key=lambda r: (r[1]["success_rate"], -r[0]))
        final_epoch, final = rows[-1]
        sel = dict(rows)[picked[t]]
        last3 = [r["success_rate"] for _, r in rows[-3:]]
        tasks[t] = {
            "best_success": best["success_rate"], "best_epoch": best_epoch,
            "best_ci95": wilson_interval(best["successes"], best["n"]),
            "final_success": final["success_rate"], "final_epoch": final_epoch,
            "final_ci95": wilson_interval(final["successes"], final["n"]),
            "last3_success": sum(last3) / len(last3),
            "selected_success": sel["success_rate"], "selected_epoch": picked[t],
            "selected_ci95": wilson_interval(sel["successes"], sel["n"]), "selected_val_mse": sel["val_mse"],
            "final_val_mse": final["val_mse"], "episodes": final["n"],
            "eval_seeds": [eval_seeds(t, final["n"])[0], eval_seeds(t, final["n"])[-1]],
        }
        if "val_successes" in sel:
            tasks[t]["selected_val_success"] = sel["val_successes"] / sel["val_n"]
    mean = lambda k: sum(v[k] for v in tasks.values()) / max(1, len(tasks))  # noqa: E731
    return {"config": cfg.to_dict(), "demos": identity, "seed": cfg.seed, "tasks": tasks,
            "protocol": cfg.protocol, "protocol_settings": cfg.protocol_settings(), "select": cfg.select,
            "eval_backend": eval_backend(history), "eval_cameras": eval_cameras(history),
            "mean_best_success": mean("best_success"), "mean_final_success": mean("final_success"),
            "mean_last3_success": mean("last3_success"), "mean_selected_success": mean("selected_success"),
            "timings": timings, "interval": "95 % Wilson score interval over the episodes of one evaluation",
            "measures": MEASURES}


def _cell(r: dict[str, Any], which: str) -> str:
    lo, hi = r[f"{which}_ci95"]
    return f"{100 * r[f'{which}_success']:.0f} % | {100 * lo:.0f}-{100 * hi:.0f} | {r[f'{which}_epoch']}"


def results_table(results: dict[str, Any]) -> str:
    lines = [
        "| task | best success | (95 % CI) | best epoch | final success | (95 % CI) | final epoch | selected success "
        "| (95 % CI) | selected epoch | last-3 mean | val MSE | episodes |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for t, r in results["tasks"].items():
        lines.append(f"| {t} | {_cell(r, 'best')} | {_cell(r, 'final')} | {_cell(r, 'selected')} | "
                     f"{100 * r['last3_success']:.0f} % | {_mse(r['final_val_mse'])} | {r['episodes']} |")
    m = {k: f"**{100 * results[f'mean_{k}_success']:.1f} %**" for k in ("best", "final", "selected", "last3")}
    lines.append(f"| **mean** | {m['best']} | | | {m['final']} | | | {m['selected']} | | | {m['last3']} | | |")
    return "\n".join(lines)


def _mse(v: float | None) -> str:
    """``-`` where there is no validation MSE (no validation demos: null in results.json)."""
    return "-" if v is None or not math.isfinite(v) else f"{v:.4f}"


def write_results(run_dir: Path, results: dict[str, Any], history: list[dict[str, Any]]) -> dict[str, Any]:
    """results.json / .csv / .md, history.csv and success.png; returns the results as results.json
    holds them (strict JSON: NaN as ``null``)."""
    run_dir = Path(run_dir)
    results = strict(results)
    (run_dir / "results.json").write_text(to_json(results, indent=2))
    with open(run_dir / "results.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["task", "best_success", "best_ci_low", "best_ci_high", "best_epoch", "final_success",
                    "final_ci_low", "final_ci_high", "selected_success", "selected_ci_low", "selected_ci_high",
                    "selected_epoch", "last3_success", "final_val_mse", "episodes", "seed", "protocol", "select"])
        for t, r in results["tasks"].items():
            w.writerow([t, r["best_success"], *r["best_ci95"], r["best_epoch"], r["final_success"], *r["final_ci95"],
                        r["selected_success"], *r["selected_ci95"], r["selected_epoch"], r["last3_success"],
                        r["final_val_mse"], r["episodes"], results["seed"], results["protocol"], results["select"]])
    with open(run_dir / "history.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["epoch", "task", "success_rate", "successes", "n", "val_mse", "train_loss", "val_successes", "val_n"])
        for h in history:
            for t, r in h["tasks"].items():
                w.writerow([h["epoch"], t, r["success_rate"], r["successes"], r["n"], r["val_mse"], h["train_loss"],
                            r.get("val_successes", ""), r.get("val_n", "")])
    cfg, enc = results["config"], results["config"]["encoder"]
    md = [f"# behaviour cloning: {', '.join(results['tasks'])}", "",
          f"encoder {enc['kind']} ({'frozen' if EncoderConfig(**enc).is_frozen else 'trained'}"
          f"{', ' + str(enc['checkpoint']) if enc['kind'] == 'clar' else ''}); {cfg['num_train']} train + {cfg['num_val']} val "
          f"demos; {cfg['epochs']} epochs, batch {cfg['batch_size']}, Adam {cfg['lr']}; evaluation every "
          f"{cfg['eval_every']} epochs, {cfg['eval_episodes']} rollouts, success at any step, "
          f"protocol {results['protocol']} ({', '.join(f'{k}={v}' for k, v in results['protocol_settings'].items())}), "
          f"selected by {results['select']}, "
          f"{results.get('eval_backend', 'cpu')} physics, cameras "
          f"{' then '.join('+'.join(c) for c in results.get('eval_cameras') or []) or '-'}; seed {results['seed']}; "
          f"{results['interval']}.", "", results_table(results), "",
          "timings (s): " + ", ".join(f"{k} {v:.1f}" for k, v in results["timings"].items())]
    md += [f"\n{r['note']}: not bit-identical to an uninterrupted run." for r in results.get("travel_resumes", [])]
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
