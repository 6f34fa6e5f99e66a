# Build the MetaWorld multi-view pre-training data set (recipes/build_pretrain_data.py ->
# clar_rl.data.run_pretrain_build on a clar_rl.data.PretrainBuildConfig). Every field can be overridden on the command line.
#
# Defaults: a small CPU build (about 1-2 minutes on 2 cores): 35 tasks x 1 episode x 40 steps,
# every 4th step kept -> 350 samples, 2 random views of 96 px, 1024 points (~55 MB). Three fields
# differ from the library's defaults (clar_rl.data.PretrainBuildConfig, build_pretrain_dataset):
# image_size 96 (library 128), shard_size 256 (512), num_threads 1 (null: torch's setting left alone).
#
# Physics: backend=auto (the default) steps the batched mujoco-warp env on the GPU when the render
# device is one and every task of the build is ported (clar_rl.envs.warp.WARP_TASKS), else
# MuJoCo's C engine on the CPU; backend=cpu / backend=warp force one (warp with an unported task is
# an error naming it). The two give slightly different trajectories (float32 vs float64 physics),
# so the backend that ran is stored in the data set's config: a build is never resumed on the other.
#
# Larger settings for the GPU run (35 x 8 x 200 steps, stride 2 -> 28,000 samples, 2 views of 128 px,
# about 7 GB on disk; rendering, FPS and, with backend=auto, physics on the GPU: every task is ported):
#   python recipes/build_pretrain_data.py out_dir=data/pretrain episodes_per_task=8 \
#       steps_per_episode=200 frame_stride=2 image_size=128 shard_size=1024 num_envs=16 num_threads=null
#
# Resume an interrupted build: run the same command again (complete shards are kept, verified by
# their checksums; a different config in the same out_dir is refused).

out_dir: data/pretrain_small
tasks: null                 # null = the 35 PRETRAIN_TASKS (MetaWorld tasks not evaluated in the paper)
episodes_per_task: 1
steps_per_episode: 40       # <= 200 (the paper's episode length)
frame_stride: 4             # keep the observation after every k-th step (step 0 included)
num_views: 2
image_size: 96              # square, pixels
num_points: 1024
action_noise: 0.1           # std of the Gaussian added to the expert's actions
perturb_prob: 0.05          # per-step probability of a burst of random actions ...
perturb_steps: 5            # ... lasting this many steps
camera:                     # look-at cameras sampled around the table centre
  azimuth_deg: [-180.0, 0.0]    # robot's side of the table, where MetaWorld's corner cameras are
  elevation_deg: [20.0, 60.0]
  radius: [1.0, 1.6]            # metres from the look-at point
  target: [0.0, 0.6, 0.0]       # table centre
  target_jitter: 0.05           # metres, uniform per axis
  fovy_deg: null                # null = the model's corner camera (45 deg)
shard_size: 256             # samples per shard
seed: 0
max_depth: null
backend: auto               # physics: cpu (C MuJoCo) | warp (mujoco-warp, on the render device) | auto
                            # (warp on a GPU when every task is ported, else cpu); the resolved one
                            # is part of the data set's config and printed in the summary
sitegroup: [1, 1, 1, 0, 0, 0]   # site groups drawn (MuJoCo's mjvOption.sitegroup: goal markers and
                            # arm spheres, as MuJoCo's renderer draws them); [0,0,0,0,0,0]: geoms only

# runtime (not part of the data set's config)
device: null                # render device: null = cuda if Warp sees a GPU, else cpu
num_envs: 8                 # episodes stepped together (cpu: C MuJoCo envs; warp: worlds of one env),
                            # rendered by one batched call
max_shards: null            # stop after this many new shards (resume later)
num_threads: 1              # torch threads during the build; 1 avoids oversubscription on a busy CPU
progress: true

hydra:
  run:
    dir: ${out_dir}/.hydra_run
  output_subdir: null
  job:
    chdir: false
