#!/usr/bin/env bash
# GPU host, issue 30: every row of the main table (seed SEED) as concurrent jobs over one demo set,
# in one window of back-to-back calls on one warm machine. Every stage resumes on this machine.
#
#   PHASE=stage   (calls 1, 2) copy the carried stack part to /tmp/dd (carry [".devdeps/site-NN", ".wc"]):
#                 PART=00, then PART=01
#   PHASE=launch  (call 3; carry [".devdeps/site-02", ".wc"]) copy the last part, unpack the stack, then
#                 start detached: the stacked-encoder CUDA check (bench/device/stacked_check.py), the demo
#                 collection (C MuJoCo, 16 workers), then the `state` row (which also evaluates the expert
#                 once), then, once the expert's success is known, the other rows side by side, then the
#                 merged table. Then waits like PHASE=wait.
#   PHASE=wait    wait until the jobs end or CALL_S passes.
# Every call ends by writing $OUT/main_table_<n>.tar.gz (tables, per-task histories, results, logs; no
# checkpoints, no demos; at most ~16 MB) and printing each stage's time and the GPU's utilisation.
# A fresh machine starts again from the staging; the archives that came back hold every finished row.
#
# PIPELINE=0: the stacked-encoder check alone (a short window; CHECK_ARGS: its arguments, CHECK_S: its limit). ROWS: the rows (default all six); EVAL_EVERY (10), EPOCHS (150); PHYSICS: the evaluation physics
# (warp: on the GPU, default; cpu: C MuJoCo workers, which 6 concurrent rows share); BC_WORKERS (cpu only);
# CHECK=0: no stacked-encoder check (it ran on this card already). EXTRA: more tables.py overrides (a short window: EXTRA="'groups={weak:[reach,handle-pull,assembly]}' compile=true"; compile=true compiles the trained clar rows only).
# PHASE=launch and PHASE=wait return after CALL_S (570 s): give the device call a longer timeout, or its output is lost.
set -uo pipefail
T0=$(date +%s)
CALL_S=${CALL_S:-570}
PHASE=${PHASE:-launch}
SEED=${SEED:-0}
ROWS=${ROWS:-"state clar_frozen clar_finetuned clar_scratch pointnet dp3"}
EVAL_EVERY=${EVAL_EVERY:-10}
EPOCHS=${EPOCHS:-150}
PHYSICS=${PHYSICS:-warp}
BC_WORKERS=${BC_WORKERS:-3}
JOB_S=${JOB_S:-1700}   # each job's own limit (SIGINT: a trainer checkpoints and stops)

if [ "$PHASE" = stage ]; then
  mkdir -p /tmp/dd && cp .devdeps/site-${PART:?PART=00 or 01} /tmp/dd/ && ls -la /tmp/dd
  nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
  echo "call elapsed $(( $(date +%s) - T0 )) s"
  exit 0
fi
if [ "$PHASE" = launch ] && [ ! -f /tmp/site_gpu/.ok ]; then
  mkdir -p /tmp/dd && cp .devdeps/site-02 /tmp/dd/ 2>/dev/null
  t=$(date +%s); bash bench/device/setup.sh 2>&1 | tail -3 && touch /tmp/site_gpu/.ok
  echo "stage: unpack $(( $(date +%s) - t )) s"
fi
source bench/device/env.sh
export WARP_CACHE_PATH=/tmp/warpcache OMP_NUM_THREADS=2 MKL_NUM_THREADS=2
L=/tmp/mt_logs; E=/tmp/mt_exp; D=/tmp/demos_main; mkdir -p $L $E
TAB="recipes/experiments/tables.py table=main seeds=[$SEED] bc.progress=false bc.epochs=$EPOCHS"
TAB="$TAB bc.eval_every=$EVAL_EVERY demo.out_dir=$D demo.backend=cpu demo.num_workers=16 bc.backend=$PHYSICS"
[ "$PHYSICS" = cpu ] && TAB="$TAB bc.num_workers=$BC_WORKERS"
TAB="$TAB ${EXTRA:-}"   # more overrides, quoted for the pipeline's shell (see the header)

if [ "$PHASE" = launch ] && [ ! -f $L/pipeline.started ]; then
  touch $L/pipeline.started
  nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee $L/gpu.txt
  # utilisation every 10 s, for the whole window
  setsid nohup bash -c "while true; do echo \"\$(date +%s) \$(nvidia-smi --query-gpu=utilization.gpu,memory.used --format=csv,noheader)\"; sleep 10; done > $L/gpu_util.log" \
    > /dev/null 2>&1 < /dev/null &
  # the check first: it shares the GPU only with the collection (CPU physics); CHECK=0 skips it
  [ "${CHECK:-1}" = 1 ] && setsid nohup bash -c "t=\$(date +%s); timeout ${CHECK_S:-400} python bench/device/stacked_check.py ${CHECK_ARGS:-} > $L/stacked_check.md 2> $L/stacked_check.err; \
    echo \$? > $L/stacked_check.rc; echo \"stacked_check \$(( \$(date +%s) - t )) s\" >> $L/stages.txt" > /dev/null 2>&1 < /dev/null &
  [ "${PIPELINE:-1}" = 1 ] && cat > /tmp/mt_pipeline.sh <<EOF
set -uf
stage() { local n=\$1; shift; local t=\$(date +%s); touch $L/\$n.started
  timeout -k 20 -s INT $JOB_S python "\$@" > $L/\$n.log 2>&1; local rc=\$?; echo \$rc > $L/\$n.rc
  echo "\$n \$(( \$(date +%s) - t )) s (rc \$rc)" >> $L/stages.txt; return \$rc; }
stage collect $TAB collect_only=true || exit 1
row() { stage row_\$1 $TAB main_rows=[\$1] out_dir=$E/row_\$1; }
first=\$(echo $ROWS | cut -d' ' -f1)
# a copy of the first row's tables folder (its record and the expert's evaluation): a folder the tables own
tables_copy() { [ -f \$1/manifest.json ] || { mkdir -p \$1 && cp $E/row_\$first/manifest.json $E/row_\$first/expert.json \$1/; }; }
row \$first &
until [ -f $E/row_\$first/expert.json ] || [ -f $L/row_\$first.rc ]; do sleep 5; done
for r in $ROWS; do
  [ "\$r" = "\$first" ] && continue
  tables_copy $E/row_\$r
  row \$r &
done
wait
# one tables folder holding every row's run (moved, not linked: a tables folder holds its own runs)
tables_copy $E/merged
rows=""
for r in $ROWS; do
  [ -d $E/row_\$r/\${r}_seed$SEED ] && [ ! -e $E/merged/\${r}_seed$SEED ] && mv $E/row_\$r/\${r}_seed$SEED $E/merged/
  rows="\$rows,\$r"
done
stage merge $TAB main_rows=[\${rows#,}] out_dir=$E/merged
EOF
  [ "${PIPELINE:-1}" = 1 ] && setsid nohup bash /tmp/mt_pipeline.sh > $L/pipeline.log 2>&1 < /dev/null &
  sleep 5
fi

running() { pgrep -f mt_pipeline.sh > /dev/null || pgrep -f stacked_check.py > /dev/null; }
while running && [ $(( $(date +%s) - T0 )) -lt $(( CALL_S - 30 )) ]; do sleep 10; done
echo "== stages (wall clock)"; cat $L/stages.txt 2>/dev/null
[ -f $L/stacked_check.md ] && { echo "== stacked check"; cat $L/stacked_check.md; tail -3 $L/stacked_check.err; }
for f in $L/*.log; do
  case $f in *gpu_util.log) continue;; esac
  echo "== $(basename $f): rc=$(cat ${f%.log}.rc 2>/dev/null || echo running)"
  grep -v "^Module \|Warp\|^   \|it/s\]" "$f" | tail -4
done
echo "== GPU utilisation (%, memory) over the last samples"; tail -6 $L/gpu_util.log 2>/dev/null
awk '{gsub("%","",$2); s+=$2; n++} END {if (n) printf "mean GPU utilisation over %d samples: %.0f %%\n", n, s/n}' $L/gpu_util.log 2>/dev/null
n=$(ls $OUT 2>/dev/null | wc -l)
(cd /tmp && find mt_exp \( -name checkpoints -o -name best -o -name last -o -name '*.safetensors' -o -name '*.memmap' \) -prune -o \
  -type f \( -name '*.md' -o -name '*.csv' -o -name '*.json' -o -name '*.png' -o -name '*.log' \) -print0 |
  tar czf "$OUT/main_table_$(date +%H%M).tar.gz" --null -T - mt_logs) 2>/dev/null
ls -la $OUT
for f in $E/merged/main_table.md; do [ -f "$f" ] && { echo "---- $f"; head -60 "$f"; }; done
echo "call elapsed $(( $(date +%s) - T0 )) s; pipeline running: $(running && echo yes || echo no)"
