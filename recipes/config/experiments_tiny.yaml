# Tiny sizes for the table runners: the same code paths as the GPU protocol, minutes on a CPU.
defaults:
  - experiments
  - _self_

out_dir: outputs/experiments_tiny/${table}
seeds: [0]
scratch_preset: tiny
groups: {easy: [handle-press], medium: [coffee-button]}
perspective_tasks: [handle-press]
multitask_tasks: [handle-press, coffee-button]
ablation_tasks: [handle-press]
baseline_tasks: [handle-press]
demo:
  out_dir: outputs/experiments_tiny/demos
  episodes: 3
  steps: 60
  height: 32
  width: 32
  num_points: 128
  num_workers: 2
  envs_per_task: 4
  backend: auto          # warp on a GPU, else cpu (the CPU run is unchanged)
bc:
  num_train: 2
  num_val: 1
  encoder: {kind: clar_scratch, preset: tiny, frozen: true, checkpoint: null}
  hidden: [32, 32]
  epochs: 2
  eval_every: 1
  eval_episodes: 2
  eval_steps: 10
  num_workers: 2
  device: cpu
  render_device: cpu
  backend: auto          # render_device cpu: auto resolves to cpu physics
  progress: false
