#!/usr/bin/env bash
# GPU host, one call of at most ~590 s: unpack the carried stack, then the 15-task behaviour-cloning
# main table (MAIN_ROWS, default [clar_frozen]: frozen CLAR; every stage resumes, so a second call
# continues it), then the batched-env benchmark in whatever time is left. Results under $OUT.
#   CALL_S: this call's budget in seconds (default 585); BC_S: at most this much for the table;
#   BC_ARGS: extra Hydra overrides of the table (e.g. bc.eval_every=25).
set -uo pipefail
T0=$(date +%s)
CALL_S=${CALL_S:-585}
BC_S=${BC_S:-560}
bash bench/device/setup.sh 2>&1 | tail -3
source bench/device/env.sh
left() { echo $(( CALL_S - ($(date +%s) - T0) )); }
if [ "$BC_S" -gt 0 ]; then
  t=$(( $(left) < BC_S ? $(left) : BC_S ))
  timeout -s INT $t python recipes/experiments/tables.py table=main seeds=[0] main_rows=${MAIN_ROWS:-[clar_frozen]} out_dir=outputs/experiments/main \
    demo.out_dir=outputs/demos_protocol bc.progress=false ${BC_ARGS:-} 2>&1 | grep -v "^Module " | tee "$OUT/main_table_log.txt" | tail -40
  cp outputs/experiments/main/main_table.md outputs/experiments/main/main_table.csv "$OUT/" 2>/dev/null
fi
t=$(( $(left) - 15 ))
if [ "$t" -gt 60 ]; then
  BE_TIMEOUT=$t EP_TIMEOUT=0 bash bench/device/batched_env.sh 2>&1 | tail -40
fi
echo "call elapsed $(( $(date +%s) - T0 )) s"; ls -la "$OUT"
