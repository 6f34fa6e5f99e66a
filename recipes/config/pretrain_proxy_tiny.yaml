# The proxy at test size (tests/test_pretrain_proxy.py): the same code paths, about a minute on a CPU.
defaults:
  - pretrain_proxy
  - _self_

out_dir: outputs/proxy_tiny
tasks: [reach, handle-press]
demo:
  episodes: 5
  steps: 60
  height: 32
  width: 32
  num_points: 128
  envs_per_task: 6
data:
  tasks: [button-press-topdown, door-open]
  episodes_per_task: 1
  steps_per_episode: 8
  frame_stride: 2
  image_size: 32
  num_points: 128
  shard_size: 8
  num_envs: 2
pretrain:
  model: {preset: tiny}
  data: {num_points: 128}
  optim: {total_steps: 3, warmup_steps: 1, batch_size: 4}
  checkpoint: {every_n_steps: 3, keep_last: 1}
  log_every_n_steps: 1
probe:
  num_val: 1
  num_test: 1
  frame_stride: 3
bc:
  num_train: 3
  num_val: 1
  hidden: [32, 32]
  epochs: 2
  eval_every: 2
  eval_episodes: 2
  eval_steps: 10
  feature_batch: 64
progress: false
