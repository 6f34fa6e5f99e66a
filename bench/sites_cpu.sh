#!/usr/bin/env bash
# Issue 14 at CPU scale, task by task: a policy trained on clouds with MuJoCo's sites drawn (the
# default) against one on geoms-only clouds (sitegroup=[0,0,0,0,0,0]), the same evaluation seeds.
# Frozen shipped CLAR, Lift3D's MLP head, one seed, 20 train + 5 val expert demos, 30 epochs, 3
# evaluations of 25 rollouts (the protocol of bench/results/sites_reach_cpu.md). The two trainings of
# a task run side by side. Resumable: rerun to finish; a finished task is skipped.
#   TASKS="hand-insert shelf-place" STEPS=200 bash bench/sites_cpu.sh      (outputs under outputs/sites_cpu_tasks/)
#   A task whose run_on/ exists from an earlier run of the same protocol (copied in) is not retrained.
#   MULTITASK=1: one multi-task head with language over all TASKS (the paper's multi-task table), on
#   against off, outputs under $O/multitask/:
#   MULTITASK=1 TASKS="button-press reach lever-pull" O=outputs/sites_cpu_multitask bash bench/sites_cpu.sh
set -euo pipefail
O=${O:-outputs/sites_cpu_tasks}
TASKS=${TASKS:-hand-insert shelf-place sweep-into dial-turn}
STEPS=${STEPS:-200}
pair() {  # pair DIR TASK[,TASK...] [EXTRA]: collect on/off demos into DIR, then train on and off side by side
  local d=$1 list=$2 extra=${3:-}
  local COLLECT="tasks=[$list] episodes=25 steps=$STEPS num_workers=1 backend=cpu"
  local COMMON="tasks=[$list] $extra collect=false collect_steps=$STEPS eval_steps=$STEPS num_train=20 num_val=5 eval_episodes=25 epochs=30 eval_every=10 progress=false rerun_episodes=0 num_workers=1 backend=cpu"
  mkdir -p $d
  [ -f $d/demos_on/.done ] || { python recipes/collect.py $COLLECT out_dir=$d/demos_on && touch $d/demos_on/.done; }
  [ -f $d/demos_off/.done ] || { python recipes/collect.py $COLLECT out_dir=$d/demos_off "sitegroup=[0,0,0,0,0,0]" && touch $d/demos_off/.done; }
  for s in on off; do
    [ -f $d/run_$s/.done ] || { python recipes/bc.py --config-name quickstart $COMMON demos=$d/demos_$s run_dir=$d/run_$s resume=auto \
      > $d/run_$s.log 2>&1 && touch $d/run_$s/.done; } &
  done
  wait
}
# the table, sites on against off (95 % Wilson intervals of one evaluation): MULTITASK=1 the tasks of
# $O/multitask's one run, else every finished task under $O
table() {  # table multitask|tasks
  python - "$O" "$1" <<'PY'
import json, sys
from pathlib import Path
root, mode = Path(sys.argv[1]), sys.argv[2]
load = lambda d, s: json.loads((d / f"run_{s}/results.json").read_text())
rows = []  # (task, episode steps, on, off)
if mode == "multitask":
    on, off = (load(root / "multitask", s)["tasks"] for s in ("on", "off"))
    rows = [(task, None, on[task], off[task]) for task in on]
    out = root / "multitask" / "sites_cpu_multitask.md"
else:
    for d in sorted(p for p in root.iterdir() if (p / "run_on/results.json").exists() and (p / "run_off/results.json").exists()):
        on, off = load(d, "on"), load(d, "off")
        rows.append((d.name, on["config"]["eval_steps"], on["tasks"][d.name], off["tasks"][d.name]))
    out = root / "sites_cpu.md"
steps = mode != "multitask"  # a steps column: the tasks' runs may differ in episode length
pct = lambda x: f"{100 * x:.0f} %"
ci = lambda c: f"{100 * c[0]:.0f}-{100 * c[1]:.0f}"
# selected (issue 34: chosen without the evaluation rollouts); runs made before it was recorded: "-"
sel = lambda r: f"{pct(r['selected_success'])} ({ci(r['selected_ci95'])})" if "selected_success" in r else "-"
signed = lambda x: f"{round(x, 1) + 0.0:+.1f}"  # + 0.0: no "-0.0"
cols = ["task"] + (["steps"] if steps else []) + ["best on", "best off", "final on", "final off", "selected on",
                                                   "selected off", "Δ best", "Δ final"]
lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
for task, n_steps, a, b in rows:
    lines.append(f"| {task} | " + (f"{n_steps} | " if steps else "") + f"{pct(a['best_success'])} ({ci(a['best_ci95'])}) "
                 f"| {pct(b['best_success'])} ({ci(b['best_ci95'])}) | {pct(a['final_success'])} ({ci(a['final_ci95'])}) "
                 f"| {pct(b['final_success'])} ({ci(b['final_ci95'])}) | {sel(a)} | {sel(b)} "
                 f"| {100 * (a['best_success'] - b['best_success']):+.0f} | {100 * (a['final_success'] - b['final_success']):+.0f} |")
if rows:
    m = lambda i, k: 100 * sum(r[i][k] for r in rows) / len(rows)
    ms = lambda i: f"{m(i, 'selected_success'):.1f} %" if all("selected_success" in r[i] for r in rows) else "-"
    label = f"mean ({len(rows)} tasks) |" if steps else "mean"
    lines.append(f"| {label} | {m(2, 'best_success'):.1f} % | {m(3, 'best_success'):.1f} % | {m(2, 'final_success'):.1f} % "
                 f"| {m(3, 'final_success'):.1f} % | {ms(2)} | {ms(3)} | {signed(m(2, 'best_success') - m(3, 'best_success'))} "
                 f"| {signed(m(2, 'final_success') - m(3, 'final_success'))} |")
text = "\n".join(lines) + "\n"
out.write_text(text)
print(text)
PY
}
if [ "${MULTITASK:-0}" = 1 ]; then
  pair $O/multitask "$(echo $TASKS | tr ' ' ',')" multitask=true
  table multitask
else
  for task in $TASKS; do
    pair $O/$task $task
  done
  table tasks
fi
