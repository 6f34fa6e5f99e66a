#!/usr/bin/env bash
# GPU host: issue 9's measurements, in phases of one call each, back to back on one warm machine.
#
#   PHASE=parity  unpack the carried stack; bench/expert_parity.py (TASKS, 100 episodes each, C MuJoCo
#                 in 15 processes beside the GPU); a small bench/eval_speed.py run that compiles the
#                 render kernels for the next phase.
#   PHASE=parity2 the 35 other tasks' expert parity, then the pre-training builder (8 tasks) on warp and cpu.
#   PHASE=eval    bench/eval_speed.py: one evaluation of the 15 tasks x 25 rollouts x 200 steps on
#                 warp (stages + torch.profiler tables), then CPU_TASKS on C MuJoCo.
# The Warp kernel cache goes back as $OUT/warpcache.tar.gz.* (15 MB parts) for the next machine.
set -uo pipefail
T0=$(date +%s)
PHASE=${PHASE:-parity}
TASKS=${TASKS:-}
CPU_TASKS=${CPU_TASKS:-reach,hammer,assembly,shelf-place}
if [ ! -f /tmp/site_gpu/.ok ]; then
  bash bench/device/setup.sh 2>&1 | tail -3 && touch /tmp/site_gpu/.ok
fi
source bench/device/env.sh
mkdir -p /tmp/r9
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee /tmp/r9/gpu.txt
if [ "$PHASE" = parity ]; then
  T=${TASKS:+--tasks $TASKS}
  timeout -k 10 -s INT ${PARITY_S:-420} python bench/expert_parity.py --device cuda --out /tmp/r9/parity --episodes 100 \
    --procs 15 $T 2>&1 | tee /tmp/r9/parity.log | grep -v "^Module "
  timeout -k 10 -s INT 90 python bench/eval_speed.py --device cuda --tasks reach --episodes 2 --steps 3 --repeats 1 \
    --backends warp --no-stages > /tmp/r9/warm.log 2>&1; echo "warm-up rc $?"
fi
if [ "$PHASE" = parity2 ]; then
  # the 35 tasks ported after the first GPU run, then the pre-training builder on both backends
  timeout -k 5 -s INT 60 python bench/device/gpu_checks.py 2>&1 | grep -v "^Module " | tee /tmp/r9/gpu_checks.log | tail -4
  T=$(python -c "from clar_rl.envs import PRETRAIN_TASKS; print(','.join(PRETRAIN_TASKS))" 2>/dev/null)
  timeout -k 10 -s INT ${PARITY_S:-300} python bench/expert_parity.py --device cuda --out /tmp/r9/parity2 \
    --episodes 100 --procs 15 --tasks $T --time-budget $(( ${PARITY_S:-300} - 40 )) 2>&1 | tee /tmp/r9/parity2.log \
    | grep -v "^Module "
  BT="[button-press,door-open,drawer-close,faucet-open,pick-place,plate-slide,push,window-open]"
  for b in warp cpu; do
    /usr/bin/time -f "builder $b wall %e s" timeout -k 5 -s INT ${BUILD_S:-80} python recipes/build_pretrain_data.py \
      out_dir=/tmp/r9/pd_$b tasks=$BT episodes_per_task=2 steps_per_episode=60 frame_stride=2 image_size=128 \
      shard_size=512 num_envs=16 num_threads=4 device=cuda backend=$b progress=false 2>&1 | grep -v "^Module " \
      | tee /tmp/r9/builder_$b.log | tail -14
    rm -rf /tmp/r9/pd_$b/shard_*
  done
fi
if [ "$PHASE" = eval ]; then
  timeout -k 10 -s INT 330 python bench/eval_speed.py --device cuda --backends warp --profile --out /tmp/r9/eval_warp \
    2>&1 | tee /tmp/r9/eval_warp.log | grep -v "^Module "
  timeout -k 10 -s INT 200 python bench/eval_speed.py --device cuda --backends cpu --tasks $CPU_TASKS --repeats 1 \
    --no-stages --out /tmp/r9/eval_cpu 2>&1 | tee /tmp/r9/eval_cpu.log | grep -v "^Module "
fi
tar czf $OUT/r9_$PHASE.tar.gz -C /tmp r9
save_warp_cache 7
ls -la $OUT; echo "call elapsed $(( $(date +%s) - T0 )) s"
