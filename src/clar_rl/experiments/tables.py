"""The paper's MetaWorld tables, measured with clar_rl's behaviour-cloning harness.

Each function collects what is missing (resumable), trains, evaluates and writes a Markdown + CSV
table laid out like the paper's, the paper's numbers beside ours, with 95 % Wilson intervals
pooled over every rollout of a cell. :class:`TablesConfig` + :func:`run` make one table from a
config (``recipes/experiments/tables.py`` is their Hydra wrapper).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import time
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

from clar_rl.core import Config, check_bool, check_int
from clar_rl.data.demos import DemoConfig, collect_demos, read_identity, summary_table
from clar_rl.envs import EVAL_TASKS_BY_DIFFICULTY
from clar_rl.envs.backend import Backend
from clar_rl.rollout import eval_seeds
from clar_rl.stages.bc import (
    MAX_SEED, MEASURES, PROTOCOL_FIELDS, PROTOCOLS, RUN_FILES, RUN_MANIFEST_KINDS, BCConfig, EncoderConfig,
    evaluate_run, make_eval_pool, rollout_episodes, stacked_step_compiles, train_bc, wilson_interval,
)
from clar_rl.storage.manifest import MANIFEST_NAME, atomic_file, atomic_write_text, read_manifest, to_json, write_manifest
from clar_rl.storage.store import owned_dir

#: numbers from shared/paper/clar.tex (EXPERIMENT section), success in %
PAPER = {
    "main": {  # Table 1, MetaWorld columns
        "CLAR": {"easy": 96.0, "medium": 80.8, "hard": 71.2, "mean": 82.6},
        "Lift3D": {"easy": 89.2, "medium": 80.4, "hard": 60.8, "mean": 76.8},
        "DP3": {"easy": 79.2, "medium": 51.2, "hard": 50.5, "mean": 60.3},
        "PointNet": {"easy": 70.4, "medium": 52.4, "hard": 44.0, "mean": 55.6},
        "PointNet++": {"easy": 82.0, "medium": 60.8, "hard": 57.6, "mean": 66.8},
    },
    "multitask": {"CLAR": {"button-press": 60.0, "reach": 60.0, "lever-pull": 100.0, "mean": 73.3},
                  "PointNet": {"button-press": 60.0, "reach": 40.0, "lever-pull": 60.0, "mean": 53.3},
                  "Lift3D": {"button-press": 60.0, "reach": 40.0, "lever-pull": 80.0, "mean": 60.0}},
    # perspective: (train corner, test corner2) and in brackets the same camera
    "perspective": {"CLAR": {"button-press": (100.0, 100.0), "reach": (80.0, 88.0), "box-close": (72.0, 96.0),
                             "mean": (84.0, 94.6)}},
    "ablation": {"full": 83.0, "no_mae": 73.0, "no_local": 77.0, "no_local_no_contrastive": 70.0, "no_pretraining": 65.0},
}

SETTING_NOTE = (
    "Setting vs. the paper: pre-trained on MetaWorld's 35 non-evaluation tasks rendered here (no RH20T / "
    "RLBench), with a jointly trained image tower and MiniLM text features (no pretrained CLIP teacher); the "
    "shipped encoder had a small budget (1,002 steps on 2,100 samples, `small` preset: 192-d, 6 blocks); "
    "clouds from clar_rl's calibrated cameras in the world frame (Lift3D/DP3 use hand-tuned matrices); "
    "best = best of the periodic evaluations (optimistic, as in the paper), final = the last one, selected = each "
    "task's checkpoint chosen without the evaluation rollouts."
)

DEFAULT_CHECKPOINT = "assets/checkpoints/clar_small_metaworld35/step_001002"


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.1f}"


def interval_text(successes: int, n: int) -> str:
    """``31-83``: the 95 % Wilson interval of ``successes`` in ``n`` rollouts, in whole percent."""
    lo, hi = wilson_interval(successes, n)
    return f"{100 * lo:.0f}-{100 * hi:.0f}"


def markdown_table(head: Sequence[str], rows: Iterable[Sequence[str]]) -> list[str]:
    """The lines of a Markdown table: ``head``, the rule, one line per row of cells."""
    return [f"| {' | '.join(head)} |", "|" + "---|" * len(head), *(f"| {' | '.join(r)} |" for r in rows)]


def write_csv(path: Path, head: Sequence[str], rows: Iterable[Sequence[Any]]) -> None:
    with atomic_file(path) as tmp, open(tmp, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(head)
        w.writerows(rows)


def _collect(demo: DemoConfig, timings: dict[str, float], **changes: Any) -> DemoConfig:
    demo = dataclasses.replace(demo, **changes)
    t = time.perf_counter()
    stats = collect_demos(demo)
    timings["collect_s"] = timings.get("collect_s", 0.0) + time.perf_counter() - t
    print(summary_table(stats))
    return demo


def _wall(timings: dict[str, float]) -> str:
    return ", ".join(f"{k} {v:.1f}" for k, v in timings.items())


def _runs_by_seed(base: BCConfig, seeds: Sequence[int], out: Path, name: str, timings: dict[str, float]) -> list[dict[str, Any]]:
    results = []
    for seed in seeds:
        r = train_bc(dataclasses.replace(base, seed=int(seed), run_dir=str(out / f"{name}_seed{seed}"), resume="auto"))
        for k, v in r["timings"].items():
            timings[f"{name}.{k}"] = timings.get(f"{name}.{k}", 0.0) + v
        results.append(r)
    return results


#: the measures of a run every table prints (:data:`clar_rl.stages.bc.MEASURES` says what each is)
TABLE_MEASURES = ("best", "final", "last3", "selected")
_MEASURE_NAMES = {"best": "best", "final": "final", "last3": "last-3 mean", "selected": "selected"}
_MEASURE_NOTES = [f"- {m}: {MEASURES[m]}." for m in TABLE_MEASURES]
#: a row's measures where it was not measured
_NOT_MEASURED = {k: v for m in TABLE_MEASURES for k, v in ((m, None), (f"{m}_ci", ""))}


def pooled_success(results: list[dict[str, Any]], tasks: Sequence[str] | None, which: str) -> tuple[float, int, int] | None:
    """(mean success, successes, rollouts) over the runs ``results`` and ``tasks`` of measure ``which``
    (best|final|last3|selected); ``tasks=None``: every task of each run; ``None``: a run lacks it."""
    rows = [r["tasks"][t] for r in results for t in (r["tasks"] if tasks is None else tasks)]
    if not all(f"{which}_success" in tr for tr in rows):
        return None
    succ = sum(round(tr[f"{which}_success"] * tr["episodes"]) for tr in rows)
    return (sum(tr[f"{which}_success"] for tr in rows) / max(1, len(rows)), succ, sum(tr["episodes"] for tr in rows))


def _mean_success(results: list[dict[str, Any]], task: str, which: str) -> float | None:
    pooled = pooled_success(results, [task], which)
    return None if pooled is None else pooled[0]


def _pooled_evaluations(evals: list[dict[str, Any]]) -> tuple[float, str, int]:
    """(mean success rate, interval of the pooled rollouts, rollouts) of ``{n, successes, success_rate}``s."""
    s, n = sum(e["successes"] for e in evals), sum(e["n"] for e in evals)
    return sum(e["success_rate"] for e in evals) / len(evals), interval_text(s, n), n


def _measures(results: list[dict[str, Any]], tasks: Sequence[str] | None) -> dict[str, Any]:
    """``{m: mean, m_ci: interval}`` of every :data:`TABLE_MEASURES` ``m`` (``None`` and ``""`` for one
    a run lacks), and ``rollouts``: one evaluation's pooled rollouts."""
    out: dict[str, Any] = {}
    for m in TABLE_MEASURES:
        pooled = pooled_success(results, tasks, m)
        out.update({m: None, f"{m}_ci": ""} if pooled is None else
                   {m: pooled[0], f"{m}_ci": interval_text(*pooled[1:]), "rollouts": pooled[2]})
    return out


def _measure_md(title: str, first: str, extra: list[str], rows: list[tuple[str, dict[str, Any], list[str]]],
                base: BCConfig, text: str, seeds: Sequence[int], timings: dict[str, float]) -> list[str]:
    """A Markdown table of :data:`TABLE_MEASURES` per row (``rows``: first cell, measures, ``extra``
    cells) and its notes (``text`` before the seeds and wall clock)."""
    head = [first, *(c for m in TABLE_MEASURES for c in (f"ours {_MEASURE_NAMES[m]}", "(95 % CI)")), *extra]
    cells = [[name, *(c for m in TABLE_MEASURES for c in (_pct(r[m]), r[m + "_ci"])), *more] for name, r, more in rows]
    return [f"# {title}", "", *markdown_table(head, cells), "", *_MEASURE_NOTES, f"- {_protocol_note(base)}.", "",
            f"{text}Seeds {list(seeds)}. Wall clock (s): " + _wall(timings), "", SETTING_NOTE]


def _write(out: Path, name: str, md: list[str], rows: list[dict[str, Any]], extra: dict[str, Any]) -> dict[str, Any]:
    atomic_write_text(out / f"{name}.md", "\n".join(md) + "\n")
    if rows:
        write_csv(out / f"{name}.csv", list(rows[0]), ([r.get(k, "") for k in rows[0]] for r in rows))
    atomic_write_text(out / f"{name}.json", to_json({"rows": rows, **extra}, indent=2))
    print("\n".join(md))
    return {"rows": rows, "timings": extra["timings"]}


# -- main table: 15 tasks, one row per encoder, every task's head (and trained encoder) in one run
#: rows of the main table: name -> (label, encoder settings, the paper's row of PAPER["main"]);
#: ``lr: "finetune"`` is the table's ``finetune_lr``
MAIN_ROWS: dict[str, tuple[str, dict[str, Any], str | None]] = {
    "clar_frozen": ("CLAR (ours), frozen", {"kind": "clar", "frozen": True}, "CLAR"),
    "clar_finetuned": ("CLAR (ours), fine-tuned", {"kind": "clar", "frozen": False, "lr": "finetune"}, "CLAR"),
    "clar_scratch": ("CLAR from random init, trained end to end", {"kind": "clar_scratch", "frozen": False}, None),
    "pointnet": ("PointNet, trained end to end", {"kind": "pointnet"}, "PointNet"),
    "dp3": ("DP3 encoder, trained end to end", {"kind": "dp3"}, "DP3"),
    "state": ("state (hand, gripper, object poses, goal)", {"kind": "state"}, None),
    "pointnet_lift3d": ("PointNet, Lift3D-normalised clouds", {"kind": "pointnet", "normalize": "lift3d"}, "PointNet"),
    "dp3_lift3d": ("DP3 encoder, Lift3D-normalised clouds", {"kind": "dp3", "normalize": "lift3d"}, "DP3"),
}
#: the paper's rows printed above ours (Table 1, MetaWorld)
PAPER_MAIN_ROWS = ("CLAR", "Lift3D", "DP3", "PointNet")


def row_encoder(row: str, base: EncoderConfig, *, checkpoint: str | None = None, preset: str | None = None,
                finetune_lr: float = 1e-4) -> EncoderConfig:
    """The encoder config of main-table row ``row`` (see :data:`MAIN_ROWS`)."""
    if row not in MAIN_ROWS:
        raise ValueError(f"unknown main-table row {row!r}; choices: {list(MAIN_ROWS)}")
    spec = MAIN_ROWS[row][1]
    kind = spec["kind"]
    return EncoderConfig(
        kind=kind, checkpoint=(checkpoint or base.checkpoint or DEFAULT_CHECKPOINT) if kind == "clar" else None,
        preset=preset or base.preset, frozen=spec.get("frozen"), normalize=spec.get("normalize", "none"),
        lr=float(finetune_lr) if spec.get("lr") == "finetune" else spec.get("lr"),
    )


def expert_success(base: BCConfig, tasks: Sequence[str], cache: Path) -> dict[str, dict[str, Any]]:
    """The scripted expert's own success on the evaluation seeds and steps of ``base`` (as a policy's
    evaluation): task -> {n, successes, success_rate}, kept in ``cache`` for a later call with the
    same tasks, rollouts, steps, physics setting and demo set."""
    identity = read_identity(base.demos)
    steps = base.eval_steps or identity["steps"]
    key = json.loads(json.dumps({"tasks": list(tasks), "episodes": base.eval_episodes, "steps": steps,
                                 "backend": base.backend, "identity": identity}, default=str))
    if cache.exists():
        done = json.loads(cache.read_text())
        if done.get("key") == key:
            return done["tasks"]
    with make_eval_pool(base, identity, list(tasks), Backend.parse(base.backend, list(tasks), base.render_device),
                        render=False) as pool:  # the expert reads the state
        expert = pool.expert()
        # episode i of task t starts from eval_seeds(t, n)[i], as in evaluate_policy (rounds with eval_slots)
        success = rollout_episodes(pool, expert, {t: eval_seeds(t, base.eval_episodes) for t in pool.task_names}, steps)
        physics = pool.backend
    out = {t: {"n": len(success[t]), "successes": sum(success[t]), "success_rate": sum(success[t]) / len(success[t])}
           for t in tasks}
    atomic_write_text(cache, to_json({"key": key, "physics": physics, "tasks": out}, indent=2))
    return out


def _encoder_note(enc: EncoderConfig, head_lr: float) -> str:
    parts = [f"kind={enc.kind}"]
    if enc.kind == "clar":
        parts.append(f"checkpoint {enc.checkpoint}")
    elif enc.kind == "clar_scratch":
        parts.append(f"preset {enc.preset}, random init")
    if enc.kind != "state":
        parts += ["frozen (features cached)" if enc.is_frozen else f"trained at lr {enc.lr or head_lr}",
                  "Lift3D-normalised clouds" if enc.normalize == "lift3d" else "world-frame clouds"]
    else:
        parts.append("no weights, no cloud")
    return ", ".join(parts)


def _protocol_config(base: BCConfig, protocol: str) -> BCConfig:
    """``base`` under ``protocol``: as it is for its own protocol (settings given with it kept), else
    with the protocol's own settings (:data:`clar_rl.stages.bc.PROTOCOLS`)."""
    if protocol == base.protocol:
        return base
    return dataclasses.replace(base, protocol=protocol, **{k: None for k in PROTOCOL_FIELDS})


def _protocol_note(cfg: BCConfig) -> str:
    settings = ", ".join(f"{k}={v}" for k, v in cfg.protocol_settings().items())
    return f"protocol `{cfg.protocol}` (Adam lr {cfg.lr}, batch {cfg.batch_size}, {settings}), selected by `{cfg.select}`"


def main_table(demo: DemoConfig, base: BCConfig, seeds: Sequence[int], out: Path,
               groups: dict[str, Sequence[str]] | None = None, rows: Sequence[str] | None = None, *,
               checkpoint: str | None = None, preset: str | None = None, finetune_lr: float = 1e-4,
               protocols: Sequence[str] | None = None, compile: bool = False) -> dict[str, Any]:
    """Collect -> per row, protocol and seed one run of every task at once -> the table: every row's
    :data:`TABLE_MEASURES` pooled over tasks and seeds (95 % Wilson intervals), beside the expert's
    success on the same evaluation seeds. Everything resumes.

    ``rows``: names of :data:`MAIN_ROWS` (default all); ``checkpoint`` / ``preset``: the CLAR rows'
    checkpoint and the scratch row's size (default ``base.encoder``'s); ``finetune_lr``: the
    fine-tuned row's encoder lr; ``protocols``: those every row runs under (default
    ``[base.protocol]``; runs ``<row>_seed<s>`` for ``paper``, else ``<row>_<protocol>_seed<s>``);
    ``compile``: ``BCConfig.compile`` for the rows whose stacked step compiles (trained clar /
    clar_scratch over 2+ tasks, not multitask), the others eager.
    A demo set without clouds (``demo.clouds=false``) serves the state row only.
    """
    groups = dict(groups or EVAL_TASKS_BY_DIFFICULTY)
    tasks = [t for g in groups.values() for t in g]
    rows = list(MAIN_ROWS if rows is None else rows)
    unknown = sorted(set(rows) - set(MAIN_ROWS))
    if unknown or not rows:
        raise ValueError(f"main-table rows must be a non-empty list of {list(MAIN_ROWS)}; unknown: {unknown}")
    protocols = list(protocols or [base.protocol])
    bad = sorted(set(protocols) - set(PROTOCOLS))
    if bad or len(set(protocols)) != len(protocols):
        raise ValueError(f"main-table protocols must be distinct names of {list(PROTOCOLS)}; got {protocols}")
    encoders = {row: row_encoder(row, base.encoder, checkpoint=checkpoint, preset=preset, finetune_lr=finetune_lr)
                for row in rows}
    clouds = [r for r, enc in encoders.items() if enc.reads_clouds]
    if not demo.clouds and clouds:
        raise ValueError(f"demo.clouds=false collects no point clouds, but rows {clouds} read them: keep demo.clouds=true, "
                         "or run main_rows=[state] only")
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    _collect(demo, timings, tasks=tasks)
    base = dataclasses.replace(base, tasks=tasks, demos=demo.out_dir)
    t = time.perf_counter()
    expert = expert_success(base, tasks, out / "expert.json")
    timings["expert_eval_s"] = time.perf_counter() - t
    configs = {p: _protocol_config(base, p) for p in protocols}
    entries = [(row, p, row if p == "paper" else f"{row}_{p}") for row in rows for p in protocols]
    results: dict[str, list[dict[str, Any]]] = {}
    for row, p, key in entries:
        enc = encoders[row]
        run = dataclasses.replace(configs[p], encoder=enc,
                                  compile=compile and stacked_step_compiles(enc, len(tasks), base.multitask))
        results[key] = _runs_by_seed(run, seeds, out, key, timings)
    timings["total_s"] = time.perf_counter() - t0
    all_groups = {**groups, "mean": tasks}
    labels = {key: MAIN_ROWS[row][0] + (f", {p} protocol" if len(protocols) > 1 or p != "paper" else "")
              for row, p, key in entries}
    table = [{"row": row, "protocol": p, "run": key, "label": labels[key], "group": g, **_measures(results[key], ts),
              "seeds": len(results[key])} for row, p, key in entries for g, ts in all_groups.items()]
    expert_rows = []
    for g, ts in all_groups.items():
        success, ci, n = _pooled_evaluations([expert[t] for t in ts])
        expert_rows.append({"group": g, "success": success, "ci": ci, "rollouts": n})
    expert_cells = ["expert (same evaluation seeds)", *(f"{_pct(e['success'])} ({e['ci']})" for e in expert_rows)]

    def block(which: str) -> list[str]:
        paper = [[f"paper {p}", *(f"{PAPER['main'][p][g]:.1f}" if g in PAPER["main"][p] else "-" for g in all_groups)]
                 for p in PAPER_MAIN_ROWS] if which == "best" else []
        ours = [[labels[key], *(f"{_pct(c[which])} ({c[which + '_ci']})" for c in table if c["run"] == key)]
                for _, _, key in entries]
        return markdown_table(["row", *all_groups], [*paper, expert_cells, *ours])

    task_rows, task_cells = [], []
    for g, ts in groups.items():
        for t in ts:
            cells, rec = [g, t, _pct(expert[t]["success_rate"])], {"group": g, "task": t, "expert": expert[t]["success_rate"]}
            for _, _, key in entries:
                rs = results[key]
                m = {w: _mean_success(rs, t, w) for w in TABLE_MEASURES}
                cells.append(" / ".join(_pct(m[w]) for w in ("best", "final", "selected")))
                mse = [r["tasks"][t]["final_val_mse"] for r in rs if r["tasks"][t]["final_val_mse"] is not None]
                rec[key] = {**m, "val_mse": sum(mse) / len(mse) if mse else None}
            task_cells.append(cells)
            task_rows.append(rec)
    enc_lines = [f"- {MAIN_ROWS[row][0]} (`{row}`): {_encoder_note(encoders[row], base.lr)}" for row in rows]
    md = [f"# MetaWorld main table: {len(rows)} rows", "",
          f"{len(tasks)} tasks, {base.num_train} train + {base.num_val} val demos, {base.epochs} epochs, evaluation every "
          f"{base.eval_every} epochs of {base.eval_episodes} rollouts x {base.eval_steps or demo.steps} steps, seeds "
          f"{list(seeds)}; success in %, (95 % Wilson interval over the pooled rollouts of the cell: tasks x seeds; "
          "for the last-3 mean, counted as one evaluation's rollouts, since the three share their seeds).", "",
          "Best (the plain maximum over evaluations, as the paper and Lift3D report):", "", *block("best"), "",
          "Final (the last evaluation):", "", *block("final"), "",
          "Mean of the last 3 evaluations:", "", *block("last3"), "",
          "Selected (each task's checkpoint chosen without the evaluation rollouts, then evaluated on them):", "",
          *block("selected"), "",
          "Measures:", "", *_MEASURE_NOTES, "",
          "Protocols:", "", *[f"- {_protocol_note(c)}" for c in configs.values()], "",
          "Rows:", "", *enc_lines, "",
          "The paper's CLAR w/o pre-training row (its ablation, a 4-task mean) is "
          f"{PAPER['ablation']['no_pretraining']:.0f} %.", "",
          "Per task (best / final / selected, mean over seeds):", "",
          *markdown_table(["group", "task", "expert", *(key for _, _, key in entries)], task_cells), "",
          "Wall clock per stage (s): " + _wall(timings), "", SETTING_NOTE]
    _write(out, "main_table", md, table, {"expert": expert_rows, "tasks": task_rows, "timings": timings,
                                          "seeds": list(seeds), "paper": PAPER["main"],
                                          "protocols": {p: c.protocol_settings() for p, c in configs.items()}})
    atomic_write_text(out / "timings.json", to_json(timings, indent=2))
    return {"rows": table, "expert": expert_rows, "tasks": task_rows, "timings": timings}


# -- perspective change: train on one camera, evaluate on another (and the reverse)
def _cross_eval(run: Path, test_cam: str, base: BCConfig, which: str = "best") -> tuple[dict[str, Any] | None, float]:
    """The ``which`` checkpoint (best | selected) of ``run`` evaluated on ``test_cam`` (``None``: no such
    checkpoint), and the seconds spent; a finished evaluation of the same checkpoint, camera, rollout
    count and physics backend (any, for ``auto``) is read back."""
    if not (run / which).is_dir():
        return None, 0.0
    out_dir = run / f"eval_{which}_{test_cam}"
    done = out_dir / "eval.json"
    best = [p.stat().st_mtime for p in (run / which).rglob("*") if p.is_file()]
    if done.exists() and best and done.stat().st_mtime > max(best):  # evaluated after the checkpoint was saved
        ev = json.loads(done.read_text())
        same_physics = base.backend == "auto" or ev.get("backend", "cpu") == base.backend
        if ev.get("cameras") == [test_cam] and same_physics and all(r["n"] == base.eval_episodes for r in ev["tasks"].values()):
            return ev, 0.0
    t = time.perf_counter()
    ev = evaluate_run(run, which=which, cameras=[test_cam], num_workers=base.num_workers, out_dir=out_dir,
                      render_device=base.render_device, device=base.device, backend=base.backend,
                      progress=base.progress)
    return ev, time.perf_counter() - t


def perspective_table(demo: DemoConfig, base: BCConfig, seeds: Sequence[int], out: Path,
                      tasks: Sequence[str], directions: Sequence[str] = ("forward", "reverse")) -> dict[str, Any]:
    """Train on one camera, evaluate the best and the selected checkpoints on the other. ``directions``:
    ``forward`` (the paper's ``corner -> corner2``) and/or ``reverse``, each resuming on its own (separate
    processes; a last call with both writes the whole table)."""
    unknown = sorted(set(directions) - {"forward", "reverse"})
    if unknown or not directions:
        raise ValueError(f"perspective directions must be a non-empty subset of ['forward', 'reverse'], got {list(directions)}")
    timings: dict[str, float] = {}
    rows = []
    pairs = [p for p, name in ((("corner", "corner2"), "forward"), (("corner2", "corner"), "reverse")) if name in directions]
    for train_cam, test_cam in pairs:
        d = _collect(demo, timings, tasks=list(tasks), cameras=[train_cam], out_dir=f"{demo.out_dir}_{train_cam}")
        b = dataclasses.replace(base, tasks=list(tasks), demos=d.out_dir)
        results = _runs_by_seed(b, seeds, out, f"train_{train_cam}", timings)
        for r in results:
            for which, key in (("best", "cross"), ("selected", "cross_selected")):
                r[key], dt = _cross_eval(Path(r["config"]["run_dir"]), test_cam, base, which)
                timings["cross_eval_s"] = timings.get("cross_eval_s", 0.0) + dt
        for t in tasks:
            row = {"train": train_cam, "test": test_cam, "task": t}
            for key in ("cross", "cross_selected"):
                cross = (_pooled_evaluations([r[key]["tasks"][t] for r in results])
                         if all(r[key] is not None for r in results) else (None, ""))
                row.update({key: cross[0], f"{key}_ci": cross[1]})
            row.update({f"same_{which}": _mean_success(results, t, which) for which in ("best", "selected")})
            rows.append(row)
    paper = PAPER["perspective"]["CLAR"]
    head = ["train -> test", "task", "ours cross (best)", "(95 % CI)", "ours cross (selected)", "(95 % CI)",
            "ours same camera (best)", "ours same camera (selected)", "paper cross (same), corner -> corner2"]
    cells = [[f"{r['train']} -> {r['test']}", r["task"], _pct(r["cross"]), r["cross_ci"], _pct(r["cross_selected"]),
              r["cross_selected_ci"], _pct(r["same_best"]), _pct(r["same_selected"]),
              f"{p[0]:.0f} ({p[1]:.0f})" if (p := paper.get(r["task"])) and r["train"] == "corner" else "-"] for r in rows]
    md = ["# Perspective change (the best and the selected checkpoint of the same-camera run, evaluated on the other camera)",
          "", *markdown_table(head, cells)]

    def mean(rs: list[dict[str, Any]], key: str) -> float | None:
        return None if any(r[key] is None for r in rs) else sum(r[key] for r in rs) / len(rs)

    for train_cam, _ in pairs:
        rs = [r for r in rows if r["train"] == train_cam]
        md.append(f"| {train_cam} -> other | **mean** | {_pct(mean(rs, 'cross'))} | | {_pct(mean(rs, 'cross_selected'))} | | "
                  f"{_pct(mean(rs, 'same_best'))} | {_pct(mean(rs, 'same_selected'))} | "
                  f"{'84 (94.6)' if train_cam == 'corner' else '-'} |")
    rand = demo.camera_randomization
    robust = {"augment": base.augment.to_dict() if base.augment.enabled else None,
              "camera_randomization": rand.to_dict() if rand else None}
    md += ["", f"Selected: {MEASURES['selected']}; {_protocol_note(base)}.", "",
           f"Training clouds: augmentation {robust['augment'] or 'off'}; demo cameras "
           f"{'randomised ' + str(robust['camera_randomization']) if rand else 'as named'} (evaluation: the named camera).",
           "", f"Seeds {list(seeds)}. Wall clock (s): " + _wall(timings), "", SETTING_NOTE]
    return _write(out, "perspective_table", md, rows, {"timings": timings, "training": robust})


# -- multi-task with language: one head, three tasks, instruction features
def multitask_table(demo: DemoConfig, base: BCConfig, seeds: Sequence[int], out: Path, tasks: Sequence[str]) -> dict[str, Any]:
    from clar_rl.envs import task_instructions

    timings: dict[str, float] = {}
    d = _collect(demo, timings, tasks=list(tasks))
    b = dataclasses.replace(base, tasks=list(tasks), demos=d.out_dir, multitask=True)
    results = _runs_by_seed(b, seeds, out, "multitask", timings)
    paper = PAPER["multitask"]["CLAR"]
    rows = [{"task": t, **_measures(results, list(tasks) if t == "mean" else [t]), "paper": paper.get(t)}
            for t in [*tasks, "mean"]]
    k = {t: len(task_instructions(t)) for t in tasks}
    md = _measure_md("Multi-task with language (one policy, per-task success)", "task", ["paper CLAR"],
                     [(r["task"], r, [str(r["paper"])]) for r in rows], b,
                     f"Instructions per task: {k} (the paper uses 6; `clar_rl.envs.task_instructions`), text features "
                     "from the precomputed MiniLM teacher (assets/minilm_task_descriptions.pt), projected to the "
                     "visual width. ", seeds, timings)
    return _write(out, "multitask_table", md, rows, {"timings": timings})


# -- ablation: one row per pre-training checkpoint
ABLATION_ROWS = ("full", "no_mae", "no_local", "no_local_no_contrastive", "no_pretraining_frozen", "no_pretraining")


def ablation_table(demo: DemoConfig, base: BCConfig, seeds: Sequence[int], out: Path, checkpoints: dict[str, str | None],
                   tasks: Sequence[str], rows: Sequence[str] = ABLATION_ROWS) -> dict[str, Any]:
    """One row per pre-training variant, each a frozen encoder under one head per task.

    ``checkpoints``: row -> checkpoint of the pre-trained rows (``full``, ``no_mae``, ``no_local``,
    ``no_local_no_contrastive``). ``no_pretraining_frozen``: CLAR of ``encoder.preset``, randomly
    initialised and frozen (what pre-training adds to the features); ``no_pretraining``: that
    encoder trained with the head (the paper's 'w/o Pre.'). ``rows``: which rows run; the others,
    and a row without a checkpoint, are printed as 'not run'.
    """
    unknown = sorted(set(rows) - set(ABLATION_ROWS))
    if unknown:
        raise ValueError(f"unknown ablation rows {unknown}; choices: {list(ABLATION_ROWS)}")
    timings: dict[str, float] = {}
    d = _collect(demo, timings, tasks=list(tasks))
    table = []
    for row in ABLATION_ROWS:
        ck, enc = checkpoints.get(row), None
        if row in rows and row in ("no_pretraining", "no_pretraining_frozen"):
            enc = EncoderConfig(kind="clar_scratch", preset=base.encoder.preset, checkpoint=None,
                                frozen=row == "no_pretraining_frozen")
        elif row in rows and ck:
            enc = dataclasses.replace(base.encoder, kind="clar", checkpoint=ck)
        if enc is None:
            table.append({"row": row, **_NOT_MEASURED, "rollouts": 0, "paper": PAPER["ablation"].get(row),
                          "note": "not run (no checkpoint)" if row in rows else "not run"})
            continue
        # every task's head (and trained encoder, stacked) in one run
        per_task = _runs_by_seed(dataclasses.replace(base, tasks=list(tasks), demos=d.out_dir, encoder=enc),
                                 seeds, out / row, "all", timings)
        note = enc.checkpoint or ("random init, frozen" if enc.is_frozen else "random init, trained with the head")
        table.append({"row": row, **_measures(per_task, None), "paper": PAPER["ablation"].get(row), "note": note})
    md = _measure_md(f"Ablation (mean over {', '.join(tasks)})", "row", ["paper", "encoder"],
                     [(r["row"], r, ["-" if r["paper"] is None else f"{r['paper']:.0f}", str(r["note"])]) for r in table], base, "", seeds, timings)
    return _write(out, "ablation_table", md, table, {"timings": timings})


# -- baselines in the same harness
def baselines_table(demo: DemoConfig, base: BCConfig, seeds: Sequence[int], out: Path, tasks: Sequence[str],
                    kinds: Sequence[str] = ("clar", "clar_scratch", "pointnet", "dp3")) -> dict[str, Any]:
    """One row per encoder kind (default settings: ``clar`` frozen, the others trained with the
    head; ``state`` too), every task of a kind in one run."""
    timings: dict[str, float] = {}
    d = _collect(demo, timings, tasks=list(tasks))
    rows = []
    paper_name = {"clar": "CLAR", "pointnet": "PointNet", "dp3": "DP3", "clar_scratch": None, "state": None}
    for kind in kinds:
        enc = dataclasses.replace(base.encoder, kind=kind, frozen=None, normalize="none")
        results = _runs_by_seed(dataclasses.replace(base, tasks=list(tasks), demos=d.out_dir, encoder=enc), seeds,
                                out / kind, "all", timings)
        p = paper_name[kind]
        rows.append({"encoder": kind, **_measures(results, None),
                     "paper_mean_15_tasks": PAPER["main"][p]["mean"] if p else None})
    md = _measure_md(f"Baselines in the same harness ({', '.join(tasks)})", "encoder", ["paper (15-task mean)"],
                     [(r["encoder"], r, [str(r["paper_mean_15_tasks"] or "-")]) for r in rows], base,
                     "clar = frozen pre-trained CLAR; clar_scratch = the same architecture randomly initialised and "
                     "trained with the head (the paper's 'w/o Pre.'); pointnet / dp3 trained with the head. Paper "
                     "numbers are 15-task means, ours are over the tasks listed. ", seeds, timings)
    return _write(out, "baselines_table", md, rows, {"timings": timings})


# -- one config and one entry point (recipes/experiments/tables.py is its Hydra wrapper)
TABLES = ("main", "perspective", "multitask", "ablation", "baselines")


@dataclasses.dataclass
class TablesConfig(Config):
    """Which table to make and how (``recipes/config/experiments.yaml``). ``demo`` / ``bc``: the demo
    collection and BC runs every cell shares (tasks, folders and run dirs set per table).
    ``collect_only``: only collect the table's demos."""

    NAME = "experiments"

    demo: DemoConfig
    bc: BCConfig
    table: str = "main"
    out_dir: str = "outputs/experiments/main"
    seeds: list[int] = dataclasses.field(default_factory=lambda: [0, 1, 2])
    collect_only: bool = False
    groups: dict[str, list[str]] | None = None      # main table; None: the paper's easy / medium / hard split
    main_rows: list[str] = dataclasses.field(default_factory=lambda: list(MAIN_ROWS))
    protocols: list[str] | None = None              # main table; None: [bc.protocol]
    clar_checkpoint: str | None = DEFAULT_CHECKPOINT
    scratch_preset: str | None = "small"
    finetune_lr: float = 1e-4
    perspective_tasks: list[str] = dataclasses.field(default_factory=lambda: ["button-press", "reach", "box-close"])
    perspective_directions: list[str] = dataclasses.field(default_factory=lambda: ["forward", "reverse"])
    multitask_tasks: list[str] = dataclasses.field(default_factory=lambda: ["button-press", "reach", "lever-pull"])
    ablation_tasks: list[str] = dataclasses.field(default_factory=lambda: ["hammer", "bin-picking", "assembly", "shelf-place"])
    ablation_rows: list[str] = dataclasses.field(default_factory=lambda: list(ABLATION_ROWS))
    ablation_checkpoints: dict[str, str | None] = dataclasses.field(default_factory=lambda: {
        "full": DEFAULT_CHECKPOINT, "no_mae": None, "no_local": None, "no_local_no_contrastive": None})
    baseline_tasks: list[str] = dataclasses.field(default_factory=lambda: ["reach", "lever-pull", "hammer", "assembly"])
    # main table: torch.compile the stacked step of the rows that train a clar / clar_scratch encoder
    # (BCConfig.compile); the frozen, state, pointnet and dp3 rows run eager
    compile: bool = False

    def __post_init__(self) -> None:
        if self.table not in TABLES:
            raise ValueError(f"unknown table {self.table!r}; choices: {', '.join(TABLES)}")
        self.collect_only = check_bool("collect_only", self.collect_only)
        self.compile = check_bool("compile", self.compile)
        if not isinstance(self.seeds, (list, tuple)):
            raise ValueError(f"seeds must be a list of BC seeds, e.g. seeds=[0,1,2]; got {self.seeds!r}")
        self.seeds = [check_int("seeds", s, low=0, high=MAX_SEED) for s in self.seeds]
        repeated = sorted({s for s in self.seeds if self.seeds.count(s) > 1})
        if repeated:
            raise ValueError(f"seeds lists {repeated} more than once: a cell would pool one run twice (and its "
                             f"interval would narrow); give distinct seeds, e.g. seeds={sorted(set(self.seeds))}")
        if not isinstance(self.out_dir, str) or not self.out_dir.strip():
            raise ValueError(f"out_dir must name the tables' folder; got {self.out_dir!r}")
        if self.collect_only and self.table == "perspective":
            raise ValueError("collect_only supports tables main, multitask, ablation, baselines; got 'perspective' "
                             "(its two cameras collect two demo sets: run the table itself, it resumes)")
        if not self.seeds:
            raise ValueError("seeds is empty: give the BC seeds of every cell, e.g. seeds=[0,1,2]")

    @classmethod
    def _fill(cls, d: dict[str, Any]) -> dict[str, Any]:
        """``demo`` / ``bc`` with placeholder tasks and folders: every table sets its own
        (``tasks=['reach']`` only makes them valid)."""
        if (d.get("bc") or {}).get("compile") not in (None, False):
            raise ValueError("bc.compile is chosen per row by the tables (frozen, state, pointnet and dp3 rows do not "
                             "compile): set the tables' compile=true instead, which compiles the trained clar / "
                             "clar_scratch rows")
        demo = {"tasks": ["reach"], **(d.get("demo") or {})}
        out = str(d.get("out_dir", "outputs/experiments/main"))
        bc = {"tasks": ["reach"], "demos": demo.get("out_dir", "data/demos"), "run_dir": str(Path(out) / "run"),
              **(d.get("bc") or {})}
        return {**d, "demo": demo, "bc": bc}

    def collect_tasks(self) -> list[str]:
        """The tasks whose demos the table trains on (``collect_only``)."""
        return {"main": [t for g in (self.groups or EVAL_TASKS_BY_DIFFICULTY).values() for t in g],
                "multitask": self.multitask_tasks, "ablation": self.ablation_tasks,
                "baselines": self.baseline_tasks}[self.table]


#: the marker of a tables' out_dir, and every path the tables write there: table files, the expert's
#: evaluation, and the runs of every cell (``<row>_seed<k>/``, ``<row>/all_seed<k>/``, ... with their evaluations)
TABLES_KIND = "clar_rl.tables"
TABLES_FILES = (MANIFEST_NAME, "*_table.md", "*_table.csv", "*_table.json", "expert.json", "timings.json", ".hydra_run/*",
                *(f"*_seed*/{f}" for f in RUN_FILES))


def _is_tables(folder: Path) -> bool:
    try:
        return read_manifest(folder).get("kind") == TABLES_KIND
    except (OSError, ValueError):
        return False


def run(cfg: TablesConfig) -> dict[str, Any]:
    """Make ``cfg.table`` (every stage resumes); returns the table function's result, or the
    collection's statistics with ``collect_only``. ``out_dir`` must be empty or hold tables' outputs
    alone (``ForeignFolder`` else); one process writes it at a time."""
    demo, bc, seeds, out = cfg.demo, cfg.bc, list(cfg.seeds), Path(cfg.out_dir)
    if cfg.collect_only:
        return collect_demos(dataclasses.replace(demo, tasks=cfg.collect_tasks()))
    with owned_dir(out, files=TABLES_FILES, kinds=[TABLES_KIND, *RUN_MANIFEST_KINDS], what="tables' folder",
                   marker=_is_tables, doing="write tables into it", purpose="making tables in"):
        write_manifest(out, kind=TABLES_KIND, format_version=1, config={"table": cfg.table, "seeds": seeds})
        if cfg.table == "main":
            return main_table(demo, bc, seeds, out, groups=cfg.groups, rows=cfg.main_rows, checkpoint=cfg.clar_checkpoint,
                              preset=cfg.scratch_preset, finetune_lr=float(cfg.finetune_lr or 1e-4),
                              protocols=cfg.protocols, compile=cfg.compile)
        if cfg.table == "perspective":
            return perspective_table(demo, bc, seeds, out, tasks=cfg.perspective_tasks,
                                     directions=cfg.perspective_directions or ("forward", "reverse"))
        if cfg.table == "multitask":
            return multitask_table(demo, bc, seeds, out, tasks=cfg.multitask_tasks)
        if cfg.table == "ablation":
            return ablation_table(demo, bc, seeds, out, cfg.ablation_checkpoints, tasks=cfg.ablation_tasks,
                                  rows=cfg.ablation_rows or ABLATION_ROWS)
        return baselines_table(demo, bc, seeds, out, tasks=cfg.baseline_tasks)
