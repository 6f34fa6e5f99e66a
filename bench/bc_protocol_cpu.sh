#!/usr/bin/env bash
# Issue 34 at CPU scale: which training settings keep behaviour cloning's final checkpoint near its
# best, measured on the state row (encoder.kind=state: no encoder, demos collected without rendering,
# evaluations without rendering). Every config names all five protocol settings (clar_rl.stages.bc.PROTOCOLS)
# so that it means the same whatever `ours` becomes. Resumable: rerun to finish; a finished run is read back.
#   CONFIGS="paper ema cosine ours" SEEDS="0 1" bash bench/bc_protocol_cpu.sh          (the proxy: 4 tasks)
#   TASKS=main CONFIGS="paper ours" SEEDS="0 1 2" O=outputs/bc_protocol_main bash bench/bc_protocol_cpu.sh
#   JOBS: runs side by side (default 2); SELECT: val_rollouts (default; history keeps the val MSE too,
#   so the table also shows what val_mse would have selected) or val_mse; EPOCHS, EVERY, EPISODES;
#   SLOTS: eval_slots, the evaluation pool's slots per task (default null: one per episode; a C MuJoCo env
#   holds ~32 MB, so 15 tasks x 25 episodes need 12 GB at once: SLOTS=5 runs them in 5 rounds, 2.4 GB).
# The table: python bench/bc_protocol_table.py $O  (writes $O/bc_protocol.md)
set -euo pipefail
O=${O:-outputs/bc_protocol}
DEMOS=${DEMOS:-outputs/state/demos}
TASKS=${TASKS:-reach,peg-unplug-side,shelf-place,disassemble}
CONFIGS=${CONFIGS:-paper ema cosine ours}
SEEDS=${SEEDS:-0}
EPOCHS=${EPOCHS:-150}
EVERY=${EVERY:-10}
EPISODES=${EPISODES:-25}
SELECT=${SELECT:-val_rollouts}
SLOTS=${SLOTS:-null}
JOBS=${JOBS:-2}
off="ema=0 lr_schedule=constant weight_decay=0 grad_clip=0 obs_noise=0"
declare -A ARGS=(
  [paper]="protocol=paper"
  [ema]="protocol=ours $off ema=0.999"
  [ema9999]="protocol=ours $off ema=0.9999"
  [cosine]="protocol=ours $off lr_schedule=cosine"
  [wd]="protocol=ours $off weight_decay=0.05"
  [clip]="protocol=ours $off grad_clip=0.1"
  [noise]="protocol=ours $off obs_noise=0.1"
  [ours]="protocol=ours $off ema=0.999 lr_schedule=cosine"
  [ours_noise]="protocol=ours $off ema=0.999 lr_schedule=cosine obs_noise=0.1"
  [ours_wd]="protocol=ours $off ema=0.999 lr_schedule=cosine weight_decay=0.05"
  [ours_clip]="protocol=ours $off ema=0.999 lr_schedule=cosine grad_clip=0.1"
  [ema_noise02]="protocol=ours $off ema=0.999 obs_noise=0.02"
  [ema_lr3e-4]="protocol=ours $off ema=0.999 lr=3e-4"
)
[ "$TASKS" = main ] && list=main || list="[$TASKS]"
python recipes/collect.py "tasks=$list" out_dir=$DEMOS episodes=30 steps=200 num_workers=1 backend=cpu device=cpu clouds=false \
  > $O.collect.log 2>&1 || { mkdir -p $O; tail -5 $O.collect.log; exit 1; }
mkdir -p $O
run() {  # run NAME SEED
  local d=$O/$1_seed$2
  [ -f $d/results.json ] && [ -f $d/.done ] && return 0
  python recipes/bc.py "tasks=$list" demos=$DEMOS encoder.kind=state epochs=$EPOCHS eval_every=$EVERY \
    eval_episodes=$EPISODES val_episodes=$EPISODES eval_slots=$SLOTS select=$SELECT seed=$2 device=cpu render_device=cpu backend=cpu \
    num_workers=1 progress=false run_dir=$d resume=auto ${ARGS[$1]} > $d.log 2>&1 && touch $d/.done
}
for s in $SEEDS; do
  for c in $CONFIGS; do
    [ -n "${ARGS[$c]+x}" ] || { echo "unknown config $c; choices: ${!ARGS[*]}"; exit 1; }
    while [ "$(jobs -rp | wc -l)" -ge "$JOBS" ]; do wait -n || true; done
    run $c $s &
  done
done
wait
python bench/bc_protocol_table.py $O
