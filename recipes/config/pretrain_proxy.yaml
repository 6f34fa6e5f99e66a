# Does pre-training pay? The CPU proxy (recipes/experiments/pretrain_proxy.py ->
# clar_rl.experiments.pretrain_proxy): pre-training at CPU scale, the linear probe and frozen
# behaviour cloning on three tasks where frozen CLAR loses most to the state, in one table.
#   python recipes/experiments/pretrain_proxy.py                                   # pre-train, then score
#   python recipes/experiments/pretrain_proxy.py name=shipped checkpoint=assets/checkpoints/clar_small_metaworld35/step_001002
# Every field can be overridden (pretrain.* are recipes/config/pretrain.yaml's fields, data.* the
# builder's, bc.* BCConfig's). Resumable: the same command continues where it stopped.
name: default               # the variant: its outputs go to ${out_dir}/variants/<name>/
out_dir: outputs/proxy      # shared: demos/, pretrain_data/, random_init/, bc/{state,random...}
checkpoint: null            # a CLAR checkpoint to score as it is (no pre-training); null: pre-train one
readout: head               # what the probe and the policy read from the tokens (clar_rl.policies.CLAR_READOUTS)
random_seed: 0              # the random-init encoder of the checkpoint's architecture
tasks: [handle-pull, hand-insert, assembly]
device: cpu
rows: [pretrained, random, state]
eval_horizon: 1.5           # a task's rollouts end at 1.5 x its slowest expert demo's first success (<= bc.eval_steps)

demo:                       # DemoConfig fields (recipes/config/collect.yaml): one set for the probe and BC
  episodes: 30
  steps: 200
  cameras: [corner]
  height: 128
  width: 128
  num_points: 1024
  num_workers: 1

data:                       # recipes/build_pretrain_data.py fields (out_dir: ${out_dir}/pretrain_data)
  episodes_per_task: 2
  steps_per_episode: 60
  frame_stride: 3           # 35 tasks x 2 episodes x 20 frames = 1,400 samples, 2 random views of 96 px
  image_size: 96
  shard_size: 256
  num_envs: 8

pretrain:                   # recipes/config/pretrain.yaml's tree over its defaults (data.path, run_dir, device: the proxy's)
  model: {preset: small}
  teacher: {image: scratch, text: precomputed, text_checkpoint: assets/minilm_task_descriptions.pt}
  optim: {total_steps: 300, warmup_steps: 15, batch_size: 32}   # ~8.4 CPU-s a step (small, full objective)
  checkpoint: {every_n_steps: 50, keep_last: 2}
  log_every_n_steps: 25

probe:                      # clar_rl.stages.probe.ProbeConfig fields
  num_val: 4
  num_test: 6
  frame_stride: 4

bc:                         # clar_rl.stages.bc.BCConfig fields shared by every row
  num_train: 25
  num_val: 5
  epochs: 80                # (the kept frames are about a third of all: about as many steps as 30 epochs of every frame)
  eval_every: 80            # one evaluation, at the end (best = final)
  eval_episodes: 25
  eval_steps: 200
  eval_skip_finished: true  # a rollout that succeeded or ended is no longer rendered or encoded (speed only)
  frame_stride: 2           # BC trains on every 2nd demo frame ...
  frames_after_success: 10  # ... up to 10 frames after the expert's first success
  seed: 0
  num_workers: 1

progress: true

hydra:
  run:
    dir: ${out_dir}/.hydra_run
  output_subdir: null
  job:
    chdir: false
