#!/usr/bin/env bash
# GPU host, issue 16: the pre-training step benchmark alone (torch only: carry .benchwhl/, the
# tensordict wheels). Also stages carried dependency parts (.devdeps/site-*, sites_ref.pt) in
# /tmp/dd for a later bench/device/sites.sh call on the same warm machine.
#   ARGS: bench/pretrain.py arguments (default: base, batch 256,512, per-sample negatives,
#   reduce-overhead, grouping outside the compiled step, a 3-step profile); '--group producer' times
#   the step with the grouping done by the stream's producer thread, and the grouping alone
# A session's sequence (calls back to back, the machine stays warm 30 s):
#   1. bash bench/device/pretrain_mfu.sh        carry .devdeps/site-02, .devdeps/sites_ref.pt, .benchwhl, .wc
#      (.wc: Warp's sm_90 kernel cache, built here without a GPU by python bench/device/warp_aot.py)
#   2. mkdir -p /tmp/dd && cp .devdeps/site-00 /tmp/dd/                     carry .devdeps/site-00
#   3. cp .devdeps/site-01 /tmp/dd/ && PHASE=launch SITES_CHECK=0 MULTITASK=0 CALL_S=555 bash bench/device/sites.sh
#                                                                            carry .devdeps/site-01 (+ .wc)
#   4. PHASE=wait CALL_S=555 bash bench/device/sites.sh                      until the jobs end
set -uo pipefail
mkdir -p /tmp/dd && cp .devdeps/site-* .devdeps/sites_ref.pt /tmp/dd/ 2>/dev/null; ls /tmp/dd
python3 -m pip install -q --no-index --no-deps --target /tmp/bw .benchwhl/*.whl || exit 1
export PYTHONPATH=/tmp/bw:$PWD/src PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
ARGS=${ARGS:---preset base --batch 256,512 --local-negatives sample --compile-modes reduce-overhead --group outside --profile 3}
timeout ${BENCH_S:-330} python bench/pretrain.py --device cuda $ARGS --out "$OUT/bench" 2>&1 | grep -v "^W1\|UserWarning\|warnings.warn"
ls "$OUT/bench" 2>/dev/null
