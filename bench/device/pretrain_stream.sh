#!/usr/bin/env bash
# GPU host, issue 16: CLAR pre-training of model=base on samples streamed from MetaWorldWarpEnv
# (data.source=stream), as a detached job that outlives each call and resumes across GPU sessions
# through a travel checkpoint (clar_rl.storage.checkpoint_travel: bf16 weights, no AdamW state).
#
# Here, before the session: bash bench/device/pack_extras.sh [RUN_DIR]   (the MobileNetV2 weights
# and, to resume, the travel checkpoint that came back, as .devdeps/xtra-NN parts of <= 44 MiB).
# A session's calls, back to back (the machine stays warm 30 s between them):
#   1..3  mkdir -p /tmp/dd && cp .devdeps/site-NN /tmp/dd/                  carry .devdeps/site-NN
#   4..   mkdir -p /tmp/dd && cp .devdeps/xtra-NN /tmp/dd/                  carry .devdeps/xtra-NN
#         (the last of these instead runs: PHASE=launch bash bench/device/pretrain_stream.sh)
#         carry .wc_stream with the last one: Warp's sm_90 kernels of the stream's physics and render,
#         built here without a GPU (python bench/device/warp_aot.py --tasks --stream 35 --out .wc_stream)
#   then  PHASE=wait bash bench/device/pretrain_stream.sh    until STOP_S after the launch: the job
#         is interrupted (it checkpoints), its travel checkpoint and logs come back under $OUT.
#
#   PHASE=launch  unpack the parts, restore a carried travel checkpoint, STREAM_BENCH=1: time the
#                 stream's samples/s produced against consumed first (bench/stream_source.py), then
#                 start the pre-training job; then wait like PHASE=wait.
#   PHASE=wait    wait until the job ends, CALL_S passes, or STOP_S after the launch (then SIGTERM:
#                 the trainer checkpoints and exits); on its exit, export the travel checkpoint.
#   PT_ARGS: more recipes/pretrain.py overrides. TOTAL_STEPS: the cosine schedule's length (keep it
#   the same in every session of one run). COMPILE: the recipe's compile field (default false).
set -uo pipefail
T0=$(date +%s)
CALL_S=${CALL_S:-570}
PHASE=${PHASE:-launch}
STOP_S=${STOP_S:-1080}      # seconds after the launch when the job is interrupted
R=/tmp/pt_run; L=/tmp/pt_logs; X=/tmp/xtra; mkdir -p $L $X
if [ ! -f /tmp/site_gpu/.ok ]; then
  bash bench/device/setup.sh 2>&1 | tail -3 && touch /tmp/site_gpu/.ok
fi
source bench/device/env.sh
if [ "$PHASE" = launch ]; then
  nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
  ls /tmp/dd/xtra-* >/dev/null 2>&1 && cat /tmp/dd/xtra-* | tar -C $X -xf - && ls -R $X | head -20
  RESUME=false
  if [ -d $X/travel ]; then  # a travel checkpoint: it seeds the run dir's checkpoint root
    mkdir -p $R/checkpoints && cp -r $X/travel/. $R/checkpoints/ && RESUME=true
    echo "resuming from $(cat $R/checkpoints/latest 2>/dev/null)"
  fi
  MOBILENET=$X/mobilenet_v2-b0353104.pth
  TEACHER="teacher.image=mobilenet_v2 teacher.image_checkpoint=$MOBILENET"
  [ -f $MOBILENET ] || { echo "no $MOBILENET: image teacher scratch"; TEACHER="teacher.image=scratch"; }
  if [ "${STREAM_BENCH:-1}" = 1 ] && [ ! -f $L/stream_bench.done ]; then
    timeout ${BENCH_S:-240} python bench/stream_source.py --device cuda --preset base --batch 256 --chunks 8 \
      --batches 20 --steps 10 --out $L/stream_bench.json 2>&1 | grep -v "^Module \|^Warp\|^   " | tail -25
    touch $L/stream_bench.done
  fi
  STEPS=${TOTAL_STEPS:-12000}
  ARGS="data.source=stream model=base $TEACHER teacher.text=precomputed
    teacher.text_checkpoint=$PWD/assets/minilm_task_descriptions.pt optim.batch_size=256
    optim.total_steps=$STEPS optim.warmup_steps=$((STEPS / 24)) checkpoint.every_n_steps=500 checkpoint.keep_last=2
    compile=${COMPILE:-false} run_dir=$R progress=false resume=$RESUME ${PT_ARGS:-}"
  echo "pretrain: $ARGS" | tr -s ' \n' ' '; echo
  date +%s > $L/launched
  setsid nohup bash -c "python recipes/pretrain.py $(set -f; printf '%q ' $ARGS) > $L/pretrain.log 2>&1 & echo \$! > $L/pretrain.pid; wait \$!; echo \$? > $L/pretrain.rc" \
    > /dev/null 2>&1 < /dev/null &
  sleep 2
fi
launched=$(cat $L/launched 2>/dev/null || echo $T0)
running() { [ ! -f $L/pretrain.rc ]; }
while running && [ $(( $(date +%s) - T0 )) -lt $(( CALL_S - 60 )) ] && [ $(( $(date +%s) - launched )) -lt $STOP_S ]; do
  sleep 10
done
if running && [ $(( $(date +%s) - launched )) -ge $STOP_S ]; then
  echo "STOP_S reached: SIGTERM to the job (the trainer checkpoints and exits)"
  kill -TERM "$(cat $L/pretrain.pid)" || true
  for _ in $(seq 45); do running || break; sleep 1; done
fi
grep -v "^Module \|Warp\|^   " $L/pretrain.log | tail -${LOG_LINES:-12}
nvidia-smi --query-gpu=utilization.gpu,memory.used --format=csv,noheader
if ! running; then
  echo "job rc=$(cat $L/pretrain.rc)"
  rm -rf /tmp/travel && python -m clar_rl.storage.checkpoint_travel $R /tmp/travel --max-shard-mb 15 | tail -3
  # back: the travel checkpoint as one tar in 15 MB parts, and the run's record (at most 8 files)
  [ -d /tmp/travel ] && tar -C /tmp -cf - travel | split -b 15M -d - "$OUT/travel.tar."
  (cd $R && tar czf "$OUT/run_record.tar.gz" losses.csv loss_curves.png summary.json pretrain.log .hydra \
     -C $L stream_bench.json 2>/dev/null)
  ls -la "$OUT"
fi
echo "call elapsed $(( $(date +%s) - T0 )) s; job $(running && echo running || echo done), $(( $(date +%s) - launched )) s since launch"
