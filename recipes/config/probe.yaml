# Linear probe of frozen features (recipes/experiments/probe.py): per task, ridge regression from
# the encoder's feature of each demo frame to the hand's and the object's xyz, scored on held-out
# episodes; the checkpoint encoder against a random-init encoder of the same architecture and the
# train-mean baseline.
#   python recipes/experiments/probe.py demos=data/demos_main
tasks: main               # main: the 15 evaluation tasks; or a list, e.g. [reach, lever-pull]
demos: data/demos         # a recipes/collect.py demo set of these tasks (clouds + MetaWorld state per frame)
collect: false            # true: collect (or resume) the set first with the settings under demo
demo:                     # DemoConfig fields (recipes/config/collect.yaml) used when collect=true
  episodes: 30
  steps: 200
  cameras: [corner]
  height: 128
  width: 128
  num_points: 1024
  envs_per_task: 0        # 0: episodes + 20 %
  num_workers: 1
  device: null            # render device; null: GPU if Warp sees one
  backend: auto
checkpoint: assets/checkpoints/clar_small_metaworld35/step_001002
random_seed: 0            # initialisation of the random-init encoder (the checkpoint's architecture)
episodes: null            # the first this many episodes per task; null: all stored
num_val: 5                # episodes for choosing alpha (the ones before the test episodes)
num_test: 5               # held-out episodes (the last stored); the rest train the probe
frame_stride: 1           # every k-th frame of each episode
alphas: [1.0e-8, 1.0e-7, 1.0e-6, 1.0e-5, 1.0e-4, 1.0e-3, 1.0e-2, 1.0e-1, 1.0, 10.0]   # ridge strengths (standardised features)
device: auto              # encoder device
feature_batch: 256
out_dir: outputs/probe
progress: true

hydra:
  run:
    dir: /tmp/clar_rl_probe_hydra
  output_subdir: null
  job:
    chdir: false
