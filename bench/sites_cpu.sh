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
if [ "${MULTITASK:-0}" = 1 ]; then
  d=$O/multitask
  pair $d "$(echo $TASKS | tr ' ' ',')" multitask=true
  python - "$d" <<'PY'
import json, sys
from pathlib import Path
d = Path(sys.argv[1])
on, off = (json.loads((d / f"run_{s}/results.json").read_text())["tasks"] for s in ("on", "off"))
pct = lambda x: f"{100 * x:.0f} %"
ci = lambda c: f"{100 * c[0]:.0f}-{100 * c[1]:.0f}"
lines = ["| task | best on | best off | final on | final off | Δ best | Δ final |", "|---|---|---|---|---|---|---|"]
for task in on:
    a, b = on[task], off[task]
    lines.append(f"| {task} | {pct(a['best_success'])} ({ci(a['best_ci95'])}) | {pct(b['best_success'])} ({ci(b['best_ci95'])}) "
                 f"| {pct(a['final_success'])} ({ci(a['final_ci95'])}) | {pct(b['final_success'])} ({ci(b['final_ci95'])}) "
                 f"| {100 * (a['best_success'] - b['best_success']):+.0f} | {100 * (a['final_success'] - b['final_success']):+.0f} |")
m = lambda r, k: 100 * sum(v[k] for v in r.values()) / len(r)
signed = lambda x: f"{round(x, 1) + 0.0:+.1f}"  # + 0.0: no "-0.0"
lines.append(f"| mean | {m(on, 'best_success'):.1f} % | {m(off, 'best_success'):.1f} % | {m(on, 'final_success'):.1f} % "
             f"| {m(off, 'final_success'):.1f} % | {signed(m(on, 'best_success') - m(off, 'best_success'))} "
             f"| {signed(m(on, 'final_success') - m(off, 'final_success'))} |")
text = "\n".join(lines) + "\n"
(d / "sites_cpu_multitask.md").write_text(text)
print(text)
PY
  exit 0
fi
for task in $TASKS; do
  pair $O/$task $task
done
# the table: every finished task under $O, sites on against off (95 % Wilson intervals of one evaluation)
python - "$O" <<'PY'
import json, sys
from pathlib import Path
root = Path(sys.argv[1])
pct = lambda x: f"{100 * x:.0f} %"
ci = lambda c: f"{100 * c[0]:.0f}-{100 * c[1]:.0f}"
lines = ["| task | steps | best on | best off | final on | final off | Δ best | Δ final |", "|---|---|---|---|---|---|---|---|"]
sums = [0.0, 0.0, 0.0, 0.0, 0]
for d in sorted(p for p in root.iterdir() if (p / "run_on/results.json").exists() and (p / "run_off/results.json").exists()):
    on, off = (json.loads((d / f"run_{s}/results.json").read_text()) for s in ("on", "off"))
    t_on, t_off = on["tasks"][d.name], off["tasks"][d.name]
    lines.append(f"| {d.name} | {on['config']['eval_steps']} | {pct(t_on['best_success'])} ({ci(t_on['best_ci95'])}) "
                 f"| {pct(t_off['best_success'])} ({ci(t_off['best_ci95'])}) | {pct(t_on['final_success'])} ({ci(t_on['final_ci95'])}) "
                 f"| {pct(t_off['final_success'])} ({ci(t_off['final_ci95'])}) "
                 f"| {100 * (t_on['best_success'] - t_off['best_success']):+.0f} | {100 * (t_on['final_success'] - t_off['final_success']):+.0f} |")
    for i, v in enumerate((t_on["best_success"], t_off["best_success"], t_on["final_success"], t_off["final_success"])):
        sums[i] += v
    sums[4] += 1
if sums[4]:
    n = sums[4]
    lines.append(f"| mean ({n} tasks) | | {100 * sums[0] / n:.1f} % | {100 * sums[1] / n:.1f} % | {100 * sums[2] / n:.1f} % "
                 f"| {100 * sums[3] / n:.1f} % | {100 * (sums[0] - sums[1]) / n:+.1f} | {100 * (sums[2] - sums[3]) / n:+.1f} |")
text = "\n".join(lines) + "\n"
(root / "sites_cpu.md").write_text(text)
print(text)
PY
