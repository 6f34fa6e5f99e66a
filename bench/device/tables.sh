#!/usr/bin/env bash
# GPU host: the paper's multi-task, perspective and ablation tables plus the issue-9 benchmarks, in
# phases of one call (at most ~590 s) each, back to back on one warm machine. Every stage resumes
# (demos, pre-training, BC runs, cross evaluations), so a phase cut short by its deadline is
# continued by the next. State lives under /tmp (kept while the machine stays warm).
#
#   PHASE=A  unpack the carried stack; in parallel: build the pre-training data set (the shipped
#            checkpoint's settings), pre-train the four ablation encoders (full and the three
#            ablations) at the shipped checkpoint's budget (step 1002 of a 2000-step schedule), each
#            followed by its ablation row (one process per row); the ablation demos, then the
#            random-init row; the multi-task table; the perspective table (one process per
#            direction); a Warp kernel warm-up for PHASE=C.
#   PHASE=B  finish what A left, then the merged ablation and perspective tables.
#   PHASE=C  bench/batched_env.py, bench/expert_parity.py (15 tasks x 100 episodes) and the
#            recipes' stages on the warp backend (before/after).
# CALL_S: this call's budget in seconds. Results: $OUT/tables_<phase>.tar.gz.
set -uo pipefail
T0=$(date +%s)
CALL_S=${CALL_S:-585}
PHASE=${PHASE:-A}
if [ ! -f /tmp/site_gpu/.ok ]; then
  bash bench/device/setup.sh 2>&1 | tail -3 && touch /tmp/site_gpu/.ok
fi
source bench/device/env.sh
export WARP_CACHE_PATH=/tmp/warpcache OMP_NUM_THREADS=2 MKL_NUM_THREADS=2
L=/tmp/logs; E=/tmp/exp; mkdir -p $L $E
export L E TXT=$PWD/assets/minilm_task_descriptions.pt
# every python process gets its own timeout to the phase's DEADLINE (SIGINT: trainers checkpoint;
# -k: killed 15 s later whatever it does), so no job outlives the call
export DEADLINE=$(( T0 + CALL_S - 45 ))
tl() { local t=$(( DEADLINE - $(date +%s) )); [ $t -gt 5 ] && echo $t || echo 5; }
py() { timeout -k 15 -s INT "$(tl)" python "$@"; }
export -f tl py
# job NAME cmd...: in the background, output to $L/NAME.log, exit status to $L/NAME.rc
job() { local n=$1; shift; ( "$@" > "$L/$n.log" 2>&1; echo $? > "$L/$n.rc" ) & }
TAB="recipes/experiments/tables.py seeds=[0] bc.progress=false bc.eval_every=25 bc.backend=cpu"
export TAB
CK="ablation_checkpoints.full=/tmp/pre_full ablation_checkpoints.no_mae=/tmp/pre_no_mae"
CK="$CK ablation_checkpoints.no_local=/tmp/pre_no_local ablation_checkpoints.no_local_no_contrastive=/tmp/pre_no_local_no_contrastive"
export CK
pretrain() {  # $1 = ablation: one encoder at the shipped checkpoint's budget (resumes)
  local r=""
  [ -d /tmp/pre_$1/checkpoints ] && r="resume=true"
  py recipes/pretrain.py data.path=/tmp/data model=small ablation=$1 teacher.text=precomputed \
    teacher.text_checkpoint=$TXT optim.batch_size=256 optim.total_steps=2000 optim.warmup_steps=100 \
    optim.stop_at_step=1002 checkpoint.every_n_steps=250 run_dir=/tmp/pre_$1 progress=false $r
}
abl_row() {  # $1 = ablation row: one frozen encoder, the 4 tasks' heads in one run (resumes)
  py $TAB table=ablation ablation_rows=[$1] $CK out_dir=$E/ablation/row_$1 demo.out_dir=/tmp/demos_abl \
    demo.backend=cpu bc.num_workers=3
}
demos_ready() { until [ -f /tmp/demos_abl/.done ]; do sleep 5; [ "$(tl)" -le 10 ] && return 1; done; }
pretrain_then_row() { pretrain $1 > $L/pretrain_$1.log 2>&1; echo $? > $L/pretrain_$1.rc; demos_ready && abl_row $1; }
pretrain_all() {
  if [ ! -f /tmp/data/.done ]; then
    py recipes/build_pretrain_data.py out_dir=/tmp/data episodes_per_task=2 steps_per_episode=60 frame_stride=2 \
      image_size=128 shard_size=512 num_envs=16 num_threads=4 device=cuda progress=false && mkdir -p /tmp/data && touch /tmp/data/.done || return 1
  fi
  for a in full no_mae no_local no_local_no_contrastive; do
    ( pretrain_then_row $a > $L/row_$a.log 2>&1; echo $? > $L/row_$a.rc ) &
  done
  wait
}
ablation_demos_then_row() {
  py $TAB table=ablation collect_only=true demo.out_dir=/tmp/demos_abl demo.backend=cpu demo.num_workers=3 \
    && mkdir -p /tmp/demos_abl && touch /tmp/demos_abl/.done && abl_row no_pretraining_frozen
}
warmup() {  # the warp env's kernels (physics of the 15 tasks, render, clouds) into $WARP_CACHE_PATH
  py bench/expert_parity.py --device cuda --episodes 2 --max-steps 3 --procs 1
  py bench/batched_env.py --device cuda --worlds 8 --cloud-worlds 8 --cameras 1,3 --steps 3 --cloud-steps 2 --skip-cpu
}
export -f pretrain abl_row demos_ready pretrain_then_row pretrain_all ablation_demos_then_row warmup

if [ "$PHASE" = A ] || [ "$PHASE" = B ]; then
  [ "$PHASE" = B ] && export DEADLINE=$(( T0 + CALL_S - 80 ))   # room for the merges below
  job pretrain_chain pretrain_all
  job abl_frozen ablation_demos_then_row
  job multitask py $TAB table=multitask out_dir=$E/multitask demo.out_dir=/tmp/demos_mt demo.backend=cpu \
    demo.num_workers=4 bc.num_workers=4
  for dir in forward reverse; do
    job persp_$dir py $TAB table=perspective perspective_directions=[$dir] out_dir=$E/perspective \
      demo.out_dir=/tmp/demos_p demo.backend=cpu demo.num_workers=3 bc.num_workers=3
  done
  [ "$PHASE" = A ] && job warmup warmup
  wait
fi
if [ "$PHASE" = B ]; then
  # the merged tables: the runs and cross evaluations are complete, so these read results back
  export DEADLINE=$(( T0 + CALL_S - 30 ))
  rows="full,no_mae,no_local,no_local_no_contrastive,no_pretraining_frozen"
  for r in ${rows//,/ }; do mkdir -p $E/ablation/merged && ln -sfn $E/ablation/row_$r/$r $E/ablation/merged/$r; done
  job merge_abl py $TAB table=ablation ablation_rows=[$rows] $CK out_dir=$E/ablation/merged demo.out_dir=/tmp/demos_abl demo.backend=cpu
  job merge_persp py $TAB table=perspective out_dir=$E/perspective demo.out_dir=/tmp/demos_p demo.backend=cpu
  wait
fi
if [ "$PHASE" = C ]; then
  nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee $L/gpu.txt
  timeout -k 10 -s INT 230 python bench/batched_env.py --device cuda --out $E/bench --worlds 256,1024,4096,8192 \
    --cloud-worlds 256,1024,4096 --cameras 1,3 --workers 16 --envs-per-worker 16 > $L/batched_env.log 2>&1
  timeout -k 10 -s INT 120 python bench/expert_parity.py --device cuda --out $E/bench --episodes 100 --time-budget 100 \
    > $L/expert_parity.log 2>&1
  # the recipes' stages on each physics backend, alone on the machine (before/after)
  R=$E/ablation/row_full/full/all_seed0
  for b in warp cpu; do
    py recipes/eval.py run_dir=$R which=best backend=$b num_workers=16 out_dir=$E/bench/eval_$b progress=false \
      > $L/eval_$b.log 2>&1
    py $TAB table=ablation collect_only=true demo.out_dir=/tmp/demos_abl_$b demo.backend=$b demo.num_workers=16 \
      > $L/collect_$b.log 2>&1
  done
fi
for f in $L/*.rc; do echo "$(basename $f .rc): rc $(cat $f)"; done
for f in $L/*.log; do echo "== $f"; grep -v "^Module \|it/s\]" "$f" | tail -5; done
tar czf $OUT/tables_$PHASE.tar.gz -C /tmp --exclude='*.safetensors' --exclude='*.memmap' --exclude='*.npy' \
  --exclude='checkpoints' --exclude='best' exp logs $(cd /tmp && ls -d pre_*/losses.csv pre_*/summary.json pre_*/pretrain.log 2>/dev/null)
ls -la $OUT; echo "call elapsed $(( $(date +%s) - T0 )) s"
