#!/usr/bin/env bash
# GPU host, issue 14: the behaviour-cloning tables with MuJoCo's sites drawn into the clouds, beside
# the same tables without them, run side by side as detached jobs that outlive each call (the machine
# stays warm between back-to-back calls). Every stage resumes.
#
#   PHASE=launch  unpack the carried stack (/tmp/dd/site-*), then start, each in its own session:
#                 the main table (MAIN=1) and the multi-task table (MULTITASK=1) with sites (MuJoCo's default sitegroup);
#                 NOSITES_TOO=1: the main table without them too (sitegroup all 0); PERSPECTIVE=1:
#                 the perspective table with sites. MAIN_ARGS: extra overrides of the main table (e.g.
#                 'groups={easy:[reach,lever-pull,handle-pull,peg-unplug-side,dial-turn]}'). Then wait
#                 like PHASE=wait. SITES_CHECK=0 skips the render check.
#   PHASE=wait    wait until the jobs end or CALL_S passes; copy finished tables and log tails to $OUT.
# Same protocol as the earlier (sites-off) tables of docs/BEHAVIOUR_CLONING.md: one seed, 6 evaluations (every 25 epochs)
# of 25 rollouts x 200 steps, 30 expert demos per task, frozen shipped CLAR.
set -uo pipefail
T0=$(date +%s)
CALL_S=${CALL_S:-570}
PHASE=${PHASE:-launch}
JOB_S=${JOB_S:-1500}       # each job's own time limit (SIGINT: it checkpoints and stops)
if [ ! -f /tmp/site_gpu/.ok ]; then
  bash bench/device/setup.sh 2>&1 | tail -3 && touch /tmp/site_gpu/.ok
fi
source bench/device/env.sh
export WARP_CACHE_PATH=/tmp/warpcache OMP_NUM_THREADS=2 MKL_NUM_THREADS=2
L=/tmp/sites_logs; E=/tmp/sites_exp; mkdir -p $L $E
# PHYSICS=cpu|warp|auto (default cpu: C MuJoCo in 16 workers, as the earlier tables of docs/BEHAVIOUR_CLONING.md ran)
PHYSICS=${PHYSICS:-cpu}
TAB="recipes/experiments/tables.py seeds=[0] main_rows=[clar_frozen] bc.progress=false bc.eval_every=25"
TAB="$TAB demo.backend=$PHYSICS bc.backend=$PHYSICS"
NOSITES="demo.sitegroup=[0,0,0,0,0,0]"
start() {  # start NAME args...: a detached job (own session), output in $L/NAME.log, status in $L/NAME.rc
  local n=$1; shift
  [ -f $L/$n.started ] && return 0
  touch $L/$n.started
  # each argument quoted for the inner shell: an override such as groups={easy:[reach],hard:[..]} would
  # otherwise be brace-expanded there into several words
  local args; args=$(printf '%q ' "$@")
  setsid nohup bash -c "timeout -k 20 -s INT $JOB_S python $args > $L/$n.log 2>&1; echo \$? > $L/$n.rc" \
    > /dev/null 2>&1 < /dev/null &
}
if [ "$PHASE" = launch ]; then
  set -f  # no globbing of the overrides' [..] while the jobs' arguments are split
  nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
  if [ "${MAIN:-1}" = 1 ]; then
    start main_sites $TAB table=main out_dir=$E/main_sites demo.out_dir=/tmp/demos_sites ${MAIN_ARGS:-}
  fi
  if [ "${MULTITASK:-1}" = 1 ]; then
    start multitask_sites $TAB table=multitask out_dir=$E/multitask_sites demo.out_dir=/tmp/demos_mt_sites \
      demo.num_workers=${MT_WORKERS:-4} bc.num_workers=${MT_WORKERS:-4}
  fi
  if [ "${NOSITES_TOO:-0}" = 1 ]; then
    start main_nosites $TAB table=main $NOSITES out_dir=$E/main_nosites demo.out_dir=/tmp/demos_nosites
  fi
  if [ "${PERSPECTIVE:-0}" = 1 ]; then
    start perspective_sites $TAB table=perspective out_dir=$E/perspective_sites demo.out_dir=/tmp/demos_persp_sites
  fi
  set +f
  sleep 5
  # SITES_CHECK=0: skip the CUDA-against-CPU render check (measured before; its timings would share the GPU)
  [ "${SITES_CHECK:-1}" = 1 ] && timeout 240 python bench/device/sites_check.py "$OUT" $(ls /tmp/dd/sites_ref.pt 2>/dev/null) 2>&1 | grep -v "^Module \|^Warp\|^   " | tail -12
fi
jobs_left() { local k=0; for s in $L/*.started; do [ -f "${s%.started}.rc" ] || k=$((k + 1)); done; echo $k; }
while [ "$(jobs_left)" -gt 0 ] && [ $(( $(date +%s) - T0 )) -lt $(( CALL_S - 25 )) ]; do sleep 10; done
for s in $L/*.started; do
  n=$(basename "${s%.started}")
  echo "== $n: rc=$(cat $L/$n.rc 2>/dev/null || echo running)"
  grep -v "^Module \|Warp\|^   " $L/$n.log | tail -4
done
nvidia-smi --query-gpu=utilization.gpu,memory.used --format=csv,noheader
# results: the tables written so far (markdown/csv/json at the top of each out_dir) and every job's
# log, in one archive (at most 8 files come back)
(cd /tmp && find sites_exp -maxdepth 2 \( -name "*.md" -o -name "*.csv" -o -name "*.json" \) -print0 |
  tar czf "$OUT/sites_results.tar.gz" --null -T - sites_logs) 2>/dev/null
# the Warp kernel cache, for the next machine (SAVE_WARP_CACHE=0: not), if it fits the 8 files back
[ "${SAVE_WARP_CACHE:-1}" = 1 ] && save_warp_cache 6
for f in $E/*/*.md; do [ -f "$f" ] && { echo "---- $f"; head -30 "$f"; }; done
echo "call elapsed $(( $(date +%s) - T0 )) s; jobs still running: $(jobs_left)"
