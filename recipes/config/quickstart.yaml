# The main job: a small behaviour-cloning run that finishes in minutes on a 2-core CPU.
#   python recipes/bc.py --config-name quickstart
# collects a few expert demos of handle-press (if not there yet), trains Lift3D's head on frozen features
# of the shipped CLAR checkpoint, evaluates rollouts from held-out seeds, and writes results
# (table, success.png, eval_rollouts/*.rrd) to outputs/quickstart/.
defaults:
  - bc
  - _self_

tasks: [handle-press]     # the expert succeeds after ~20 steps; the handle is visible in the cloud
demos: outputs/quickstart/demos
collect: true             # collect missing demos first (recipes/collect.py with the settings below)
collect_steps: 60
num_train: 7
num_val: 1
epochs: 30
eval_every: 10
eval_episodes: 10
eval_steps: 60
run_dir: outputs/quickstart/run
resume: false
rerun_episodes: 1
backend: auto             # physics of collection and evaluation: warp on a GPU, else cpu
