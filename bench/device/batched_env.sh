#!/usr/bin/env bash
# GPU host: batched mujoco-warp MetaWorld benchmark + expert success parity, results under $OUT.
# About 8 minutes in all: Warp's first kernel compile (~3 min) happens in the first section.
set -uo pipefail
source bench/device/env.sh
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$OUT/gpu.txt"
timeout -s INT ${BE_TIMEOUT:-370} python bench/batched_env.py --device cuda --out "$OUT" \
  --worlds ${BE_WORLDS:-256,1024,4096,8192} --cloud-worlds ${BE_CLOUD_WORLDS:-256,1024,4096} --cameras 1,3 \
  --workers 16 --envs-per-worker 16 2>&1 | grep -v "^Module " | tee "$OUT/batched_env_log.txt"
if [ "${EP_TIMEOUT:-90}" -gt 0 ]; then  # EP_TIMEOUT=0 skips the parity run
  timeout -s INT ${EP_TIMEOUT:-90} python bench/expert_parity.py --device cuda --out "$OUT" \
    --episodes ${EP_EPISODES:-100} --time-budget ${EP_BUDGET:-65} 2>&1 | grep -v "^Module " | tee "$OUT/expert_parity_log.txt"
fi
