#!/usr/bin/env bash
# Issue 17 at CPU scale: does a policy trained on `corner` survive a moved camera, and do the
# training options help? button-press, frozen shipped CLAR, one seed, 20 train + 5 val demos of 100
# steps, 30 epochs; each run evaluated on its own camera (in-run), on corner2 (recipes/eval.py) and
# on an azimuth sweep of corner (recipes/experiments/camera_sweep.py). Resumable: rerun to finish.
#   bash bench/camera_robust_cpu.sh            (outputs under outputs/camera_cpu/)
#   TASK=reach O=outputs/camera_cpu_reach RUNS="plain randomised_cameras" bash bench/camera_robust_cpu.sh
#   RAND='camera_randomization={azimuth_deg:[-120,120],...}' O=... RUNS=randomised_cameras bash bench/camera_robust_cpu.sh
set -euo pipefail
O=${O:-outputs/camera_cpu}
TASK=${TASK:-button-press}
STEPS=${STEPS:-100}   # episode length of demos and evaluations (box-close's expert needs 200)
COLLECT="tasks=[$TASK] episodes=25 steps=$STEPS num_workers=1 backend=cpu"
COMMON="tasks=[$TASK] collect=false collect_steps=$STEPS eval_steps=$STEPS num_train=20 num_val=5 eval_episodes=25 epochs=30 eval_every=10 progress=false rerun_episodes=0 num_workers=1 backend=cpu"
AUG="augment.jitter_rot_deg=5 augment.jitter_trans_m=0.01 augment.dropout=0.1 augment.cutout_regions=1"
# RAND: the randomised demo cameras (default +-30 deg azimuth, +-10 elevation, 0.9-1.1 distance, per episode)
RAND=${RAND:-'camera_randomization={azimuth_deg:[-30,30],elevation_deg:[-10,10],distance_scale:[0.9,1.1],per:episode,seed:0}'}
SWEEP="camera=corner azimuth_deg=[-30,-15,0,15,30] elevation_deg=[0] distance_scale=[1] fovy_deg=[0] episodes=25 backend=cpu progress=false"
RUNS=${RUNS:-plain augment randomised_cameras randomised_augment}  # a subset: e.g. RUNS="plain randomised_cameras"; fused: corner + corner2
python recipes/collect.py $COLLECT out_dir=$O/demos_plain
case " $RUNS " in *" randomised_"*) python recipes/collect.py $COLLECT out_dir=$O/demos_rand "$RAND";; esac
case " $RUNS " in *" fused "*) python recipes/collect.py $COLLECT out_dir=$O/demos_fused cameras=[corner,corner2];; esac
run() {  # run NAME DEMOS extra...
  local n=$1 d=$2; shift 2
  [ -f $O/$n/.done ] || { python recipes/bc.py --config-name quickstart $COMMON demos=$O/$d run_dir=$O/$n resume=auto "$@" && touch $O/$n/.done; }
  [ -d $O/$n/eval_best_corner2 ] || python recipes/eval.py run_dir=$O/$n cameras=[corner2] backend=cpu progress=false out_dir=$O/$n/eval_best_corner2
  python recipes/experiments/camera_sweep.py run_dir=$O/$n $SWEEP "extra={training: $n}"
}
declare -A DEMOS=([plain]=demos_plain [augment]=demos_plain [randomised_cameras]=demos_rand [randomised_augment]=demos_rand [fused]=demos_fused)
declare -A EXTRA=([plain]="" [augment]="$AUG" [randomised_cameras]="" [randomised_augment]="$AUG" [fused]="")
compare=""
for n in $RUNS; do
  [ -n "${DEMOS[$n]:-}" ] || { echo "unknown run '$n'; choices: plain augment randomised_cameras randomised_augment fused" >&2; exit 2; }
  run $n ${DEMOS[$n]} ${EXTRA[$n]}
  compare="$compare${compare:+, }$n: $O/$n/camera_sweep_best_corner"
done
python recipes/experiments/camera_sweep.py "compare={$compare}" out_dir=$O/compare
