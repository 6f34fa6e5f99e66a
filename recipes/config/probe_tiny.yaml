# The probe at CPU test size: 2 tasks, 5 short episodes each (3 train, 1 val, 1 test), small clouds.
defaults:
  - probe
  - _self_

tasks: [reach, handle-press]
demos: outputs/probe_tiny/demos
collect: true
demo:
  episodes: 5
  steps: 60
  height: 32
  width: 32
  num_points: 128
  envs_per_task: 6
  device: cpu
  backend: cpu
num_val: 1
num_test: 1
frame_stride: 3
device: cpu
out_dir: outputs/probe_tiny
progress: false
