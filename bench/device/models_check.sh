#!/usr/bin/env bash
# GPU host, one call (carry [".devdeps/models.tar.xz", ".devdeps/models_x"], built by pack_models.sh):
# the stacked trained encoders' CUDA check and their speed against one-task steps in a loop.
# Results: $OUT/stacked_check.md, $OUT/stacked_speed.md (bench/results/stacked_check_h200.md: the H200 run).
set -uo pipefail
mkdir -p /tmp/models_site
[ -d /tmp/models_site/torchrl ] || tar -C /tmp/models_site -xJf .devdeps/models.tar.xz
export PYTHONPATH=/tmp/models_site:$PWD/.devdeps/models_x:$PWD/src
nvidia-smi --query-gpu=name,driver_version --format=csv,noheader
# CHECK=0: no check (it ran on this card already)
[ "${CHECK:-1}" = 1 ] && timeout ${CHECK_S:-420} python -W ignore bench/device/stacked_check.py ${CHECK_ARGS:-} | tee "$OUT/stacked_check.md"
timeout ${SPEED_S:-150} python -W ignore bench/stacked_encoders.py --device cuda --tasks 15 --batch 16 --points 1024 \
  --steps 10 | tee "$OUT/stacked_speed.md"
# the same steps under bf16 autocast (BF16=1): what a row's training would take with it
[ "${BF16:-0}" = 1 ] && timeout ${SPEED_S:-150} python -W ignore bench/stacked_encoders.py --device cuda --tasks 15 --batch 16 \
  --points 1024 --steps 10 --bf16 | tee "$OUT/stacked_speed_bf16.md"
# compiled (COMPILE="default reduce-overhead": each mode; KINDS: which encoders, default clar), with BF16=1 under autocast
for mode in ${COMPILE:-}; do
  timeout ${SPEED_S:-150} python -W ignore bench/stacked_encoders.py --device cuda --tasks 15 --batch 16 --points 1024 \
    --steps 10 --kinds ${KINDS:-clar} --compile $mode $([ "${BF16:-0}" = 1 ] && echo --bf16) | tee "$OUT/stacked_speed_compile_$mode.md"
done
