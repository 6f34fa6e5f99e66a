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
#   PHASE=travel  (the window's last calls) rows that span windows: stop the pipeline, SIGINT every running
#                 job (its `timeout` passes it on; a BC row stops without saving: its last checkpoint, of the
#                 last evaluation, is what travels), write each unfinished row's travel checkpoint
#                 (python -m clar_rl.storage.checkpoint_travel: bf16 weights, no Adam state), pack them with
#                 the rows' tables records as one tar in parts travel-NN-of-MM of <= 15 MiB, and copy parts
#                 PART*8 .. PART*8+7 to $OUT (PART=0, then 1, ...: a call brings back 8 files).
#                 Put the parts that came back in .devdeps/bc_travel/. The next window carries them: PHASE=stage
#                 PART="travel-00-of-MM travel-01-of-MM" (carry those .devdeps/bc_travel/ files; two or three
#                 a call beside the ~19 MiB working tree), and PHASE=launch carries the rest; the launch
#                 checks it holds all MM, unpacks them into the rows' run dirs' checkpoints/ before the rows
#                 start, and each row resumes there (its results: travel_resumes). docs/BEHAVIOUR_CLONING.md,
#                 "Rows that span windows".
# Every call (but travel's, where its parts leave no room) ends by writing $OUT/main_table_<n>.tar.gz
# (tables, per-task histories, results, logs; no checkpoints, no demos; at most ~16 MB) and printing
# each stage's time and the GPU's utilisation. A fresh machine starts again from the staging; the
# archives that came back hold every finished row, the travel parts every unfinished one.
#
# PIPELINE=0: the stacked-encoder check alone (a short window; CHECK_ARGS: its arguments, CHECK_S: its limit). ROWS: the rows (default all six); EVAL_EVERY (10), EPOCHS (150); PHYSICS: the evaluation physics
# (warp: on the GPU, default; cpu: C MuJoCo workers, which 6 concurrent rows share); BC_WORKERS (cpu only);
# CHECK=0: no stacked-encoder check (it ran on this card already). EXTRA: more tables.py overrides (a short window: EXTRA="'groups={weak:[reach,handle-pull,assembly]}' compile=true"; compile=true compiles the trained clar rows only).
# PHASE=launch and PHASE=wait return after CALL_S (570 s): give the device call a longer timeout, or its output is lost.
# MT_TMP: the folder of mt_logs/, mt_exp/ and mt_travel/ (default /tmp; another for a CPU dry run);
# TRAVEL_PART: the travel parts' size (split -b; default 15M: a file that comes back is at most 16 MB).
set -uo pipefail
T0=$(date +%s)
CALL_S=${CALL_S:-570}
PHASE=${PHASE:-launch}
case $PHASE in stage|launch|wait|travel) ;; *) echo "error: PHASE must be stage, launch, wait or travel; got '$PHASE'" >&2; exit 2;; esac
MT_TMP=${MT_TMP:-/tmp}
L=$MT_TMP/mt_logs; E=$MT_TMP/mt_exp; TR=$MT_TMP/mt_travel; D=/tmp/demos_main
gpu() { command -v nvidia-smi > /dev/null && nvidia-smi "$@"; }  # absent on a CPU dry run
SEED=${SEED:-0}
ROWS=${ROWS:-"state clar_frozen clar_finetuned clar_scratch pointnet dp3"}
EVAL_EVERY=${EVAL_EVERY:-10}
EPOCHS=${EPOCHS:-150}
PHYSICS=${PHYSICS:-warp}
BC_WORKERS=${BC_WORKERS:-3}
JOB_S=${JOB_S:-1700}   # each job's own limit (SIGINT: a BC row stops; its last evaluation's checkpoint stands)

if [ "$PHASE" = stage ]; then
  mkdir -p /tmp/dd $TR/in
  for p in ${PART:?PART=00 or 01 (a stack part), or travel part names: PART="travel-00-of-05 travel-01-of-05"}; do
    case $p in
      travel-*) cp .devdeps/bc_travel/$p $TR/in/ || echo "error: .devdeps/bc_travel/$p was not carried" ;;
      *) cp .devdeps/site-$p /tmp/dd/ || echo "error: .devdeps/site-$p was not carried" ;;
    esac
  done
  ls -la /tmp/dd $TR/in
  gpu --query-gpu=name,memory.total,driver_version --format=csv,noheader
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
mkdir -p $L $E
# tables, histories, results and logs of every run (no checkpoints, no demos) as $OUT/main_table_<HHMM>.tar.gz
archive() {
  (cd $MT_TMP && find mt_exp \( -name checkpoints -o -name best -o -name last -o -name '*.safetensors' -o -name '*.memmap' \) -prune -o \
    -type f \( -name '*.md' -o -name '*.csv' -o -name '*.json' -o -name '*.png' -o -name '*.log' \) -print0 |
    tar czf "$OUT/main_table_$(date +%H%M).tar.gz" --null -T - mt_logs) 2>/dev/null
}

if [ "$PHASE" = travel ]; then
  PART=${PART:-0}
  case $PART in ''|*[!0-9]*) echo "error: PART must be 0, 1, ... (parts PART*8 .. PART*8+7); got '$PART'" >&2; exit 2;; esac
  if [ ! -f $TR/packed ]; then
    # the pipeline first: it would go on to merge (move) the interrupted runs and resume them
    [ -f $L/pipeline.pid ] && kill -TERM "$(cat $L/pipeline.pid)" 2> /dev/null && echo "travel: pipeline stopped"
    stopping=""
    for f in $L/*.pid; do
      [ -f "$f" ] || continue
      n=$(basename "$f" .pid)
      [ "$n" = pipeline ] || [ -f $L/$n.rc ] && continue
      kill -INT "$(cat $f)" 2> /dev/null && stopping="$stopping $(cat $f)" && echo "travel: SIGINT to $n (timeout pid $(cat $f))"
    done
    alive=$stopping
    for _ in $(seq ${TRAVEL_WAIT_S:-90}); do
      alive=""; for p in $stopping; do kill -0 $p 2> /dev/null && alive="$alive $p"; done
      [ -z "$alive" ] && break; sleep 1
    done
    [ -n "$alive" ] && echo "travel: still running after ${TRAVEL_WAIT_S:-90} s (pids$alive): their last complete checkpoint travels"
    rm -rf $TR/stage $TR/parts && mkdir -p $TR/stage $TR/parts
    for run in $E/row_*/*_seed$SEED; do
      [ -d "$run" ] || continue
      rel=${run#$E/}; row=${rel%%/*}
      if [ -f $run/results.json ]; then echo "travel: $rel is complete (its results are in the archives)"; continue; fi
      if [ ! -f $run/checkpoints/latest ]; then echo "travel: $rel has no checkpoint yet: it starts afresh"; continue; fi
      mkdir -p $TR/stage/$row
      for f in manifest.json expert.json; do [ -f $E/$row/$f ] && cp $E/$row/$f $TR/stage/$row/; done
      python -m clar_rl.storage.checkpoint_travel $run $TR/stage/$rel/checkpoints --max-shard-mb 15 2>&1 | tail -1 |
        sed "s|^|travel: $rel: |" || { echo "error: no travel checkpoint of $rel"; rm -rf $TR/stage/$rel; }
    done
    if ls -d $TR/stage/row_*/*_seed$SEED > /dev/null 2>&1; then
      tar -C $TR/stage -cf - . | split -b ${TRAVEL_PART:-15M} -d -a 2 - $TR/parts/travel-
      m=$(ls $TR/parts | wc -l)
      for f in $TR/parts/travel-??; do mv $f $f-of-$(printf %02d $m); done
    fi
    touch $TR/packed
  fi
  parts=($(ls $TR/parts | sort))
  m=${#parts[@]}
  echo "travel: $m parts of <= ${TRAVEL_PART:-15M} ($(du -sh $TR/parts | cut -f1)) in $(( (m + 7) / 8 )) calls; this call (PART=$PART) returns parts $((PART * 8))-$(( m < (PART + 1) * 8 ? m - 1 : PART * 8 + 7 ))"
  for i in $(seq $((PART * 8)) $((PART * 8 + 7))); do [ $i -lt $m ] && cp $TR/parts/${parts[$i]} $OUT/; done
  [ $(( (PART + 1) * 8 )) -lt $m ] && echo "travel: next PHASE=travel PART=$((PART + 1))"
  [ $(ls $OUT | wc -l) -lt 8 ] && archive
  ls -la $OUT
  echo "call elapsed $(( $(date +%s) - T0 )) s"
  exit 0
fi
TAB="recipes/experiments/tables.py table=main seeds=[$SEED] bc.progress=false bc.epochs=$EPOCHS"
TAB="$TAB bc.eval_every=$EVAL_EVERY demo.out_dir=$D demo.backend=cpu demo.num_workers=16 bc.backend=$PHYSICS"
[ "$PHYSICS" = cpu ] && TAB="$TAB bc.num_workers=$BC_WORKERS"
TAB="$TAB ${EXTRA:-}"   # more overrides, quoted for the pipeline's shell (see the header)

if [ "$PHASE" = launch ] && [ ! -f $L/pipeline.started ]; then
  # rows that span windows: the carried travel parts (PHASE=travel of the last window) seed the rows' run dirs
  mkdir -p $TR/in && cp .devdeps/bc_travel/travel-* $TR/in/ 2> /dev/null
  if ls $TR/in/travel-* > /dev/null 2>&1; then
    parts=($(ls $TR/in | sort)); m=${parts[0]##*-of-}
    other=$(ls $TR/in | grep -v -- "^travel-[0-9][0-9]-of-$m\$" | tr '\n' ' ')
    missing=$(for i in $(seq 0 $((10#$m - 1))); do f=$(printf "travel-%02d-of-%s" $i $m); [ -f $TR/in/$f ] || echo -n "$f "; done)
    if [ -n "$other$missing" ]; then
      echo "error: the carried travel parts are not the $((10#$m)) of one export: missing ${missing:-none}; of another" \
        "export: ${other:-none}. Carry the missing ones (PHASE=stage PART=\"...\") and launch again" >&2; exit 2
    fi
    rm -rf $TR/unpacked && mkdir -p $TR/unpacked
    cat $(printf "$TR/in/%s " "${parts[@]}") | tar -C $TR/unpacked -xf - || { echo "error: the travel parts do not unpack" >&2; exit 2; }
    for run in $TR/unpacked/row_*/*_seed*; do
      rel=${run#$TR/unpacked/}; row=${rel%%/*}
      [ -e $E/$rel ] && { echo "error: $E/$rel exists: refusing to replace it with the carried checkpoint" >&2; exit 2; }
    done
    for run in $TR/unpacked/row_*/*_seed*; do
      rel=${run#$TR/unpacked/}; row=${rel%%/*}
      mkdir -p $E/$row
      for f in manifest.json expert.json; do [ -f $E/$row/$f ] || [ ! -f $TR/unpacked/$row/$f ] || cp $TR/unpacked/$row/$f $E/$row/; done
      mv $run $E/$rel && echo "travel: $rel resumes from $(cat $E/$rel/checkpoints/latest)"
    done
  fi
  touch $L/pipeline.started
  gpu --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee $L/gpu.txt
  # utilisation every 10 s, for the whole window
  command -v nvidia-smi > /dev/null && setsid nohup bash -c "while true; do echo \"\$(date +%s) \$(nvidia-smi --query-gpu=utilization.gpu,memory.used --format=csv,noheader)\"; sleep 10; done > $L/gpu_util.log" \
    > /dev/null 2>&1 < /dev/null &
  # the check first: it shares the GPU only with the collection (CPU physics); CHECK=0 skips it
  [ "${CHECK:-1}" = 1 ] && setsid nohup bash -c "t=\$(date +%s); timeout ${CHECK_S:-400} python bench/device/stacked_check.py ${CHECK_ARGS:-} > $L/stacked_check.md 2> $L/stacked_check.err; \
    echo \$? > $L/stacked_check.rc; echo \"stacked_check \$(( \$(date +%s) - t )) s\" >> $L/stages.txt" > /dev/null 2>&1 < /dev/null &
  [ "${PIPELINE:-1}" = 1 ] && cat > /tmp/mt_pipeline.sh <<EOF
set -uf
echo \$\$ > $L/pipeline.pid  # PHASE=travel stops the pipeline, then SIGINTs each job's timeout (its .pid)
stage() { local n=\$1; shift; local t=\$(date +%s); touch $L/\$n.started
  timeout -k 20 -s INT $JOB_S python "\$@" > $L/\$n.log 2>&1 & local pid=\$!; echo \$pid > $L/\$n.pid
  wait \$pid; local rc=\$?; echo \$rc > $L/\$n.rc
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
archive
ls -la $OUT
for f in $E/merged/main_table.md; do [ -f "$f" ] && { echo "---- $f"; head -60 "$f"; }; done
echo "call elapsed $(( $(date +%s) - T0 )) s; pipeline running: $(running && echo yes || echo no)"
