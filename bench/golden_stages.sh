#!/usr/bin/env bash
# Every stage's tiny config, seeded, on the CPU, from checkout $1 into $2 (absolute): run it at two
# commits, then `python bench/golden_compare.py OUT_OLD OUT_NEW` says whether every result is equal.
#   bash bench/golden_stages.sh /path/to/old/checkout /tmp/golden_old   (about 7 min on 2 shared cores)
set -uo pipefail
T=$1; O=$2; mkdir -p $O; cd $T
export PYTHONPATH=$T/src OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
run() { local n=$1; shift; local t=$(date +%s); python "$@" > $O/$n.log 2>&1; echo "$n rc=$? $(( $(date +%s) - t )) s" >> $O/stages.txt; }
run probe recipes/experiments/probe.py --config-name probe_tiny demos=$O/probe_demos out_dir=$O/probe
run bc recipes/bc.py --config-name quickstart demos=$O/bc_demos collect_steps=40 num_train=2 num_val=1 epochs=2 eval_every=1 eval_episodes=2 eval_steps=20 rerun_episodes=0 run_dir=$O/bc backend=cpu device=cpu render_device=cpu progress=false
run build recipes/build_pretrain_data.py out_dir=$O/pre "tasks=[reach,door-open]" episodes_per_task=1 steps_per_episode=8 image_size=32 num_points=128 num_envs=2 backend=cpu device=cpu progress=false
run pretrain recipes/pretrain.py data.path=$O/pre model=tiny optim.total_steps=3 optim.batch_size=2 run_dir=$O/pt
run tables recipes/experiments/tables.py --config-name experiments_tiny table=multitask out_dir=$O/tables demo.out_dir=$O/tables_demos demo.backend=cpu bc.backend=cpu
echo done >> $O/stages.txt
