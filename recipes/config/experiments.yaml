# The paper's MetaWorld tables in clar_rl's behaviour-cloning harness (recipes/experiments/tables.py).
#   python recipes/experiments/tables.py table=main          # 15 tasks, every row of main_rows, 3 seeds (GPU host)
#   python recipes/experiments/tables.py --config-name experiments_tiny   # the same code paths, CPU, minutes
table: main               # main | perspective | multitask | ablation | baselines
out_dir: outputs/experiments/${table}
seeds: [0, 1, 2]          # the paper's protocol: 3 seeds, intervals pooled over them
collect_only: false       # true: only collect the table's demos (every stage resumes anyway)
compile: false            # main table: torch.compile the stacked step of the trained clar / clar_scratch rows (GPU speed)
groups: null              # main table: null = the paper's easy / medium / hard split of the 15 tasks
# rows of the main table (clar_rl.experiments.tables.MAIN_ROWS), each one run per seed with every task at once:
# clar_frozen | clar_finetuned (encoder lr finetune_lr) | clar_scratch (random init, trained end to end) |
# pointnet | dp3 | state (simulator state instead of a cloud) | pointnet_lift3d | dp3_lift3d (Lift3D's
# per-cloud centring + unit-radius scaling)
main_rows: [clar_frozen, clar_finetuned, clar_scratch, pointnet, dp3, state, pointnet_lift3d, dp3_lift3d]
# the training protocols every main-table row runs under (clar_rl.stages.bc.PROTOCOLS): paper (Lift3D's, so the
# comparison with the paper stays exact) | ours; null = [bc.protocol]. E.g. main_rows=[state] protocols=[paper,ours]
protocols: null
clar_checkpoint: assets/checkpoints/clar_small_metaworld35/step_001002   # the clar rows' pre-training checkpoint
scratch_preset: small     # the clar_scratch row's size (the shipped checkpoint's)
finetune_lr: 1.0e-4       # the clar_finetuned row's encoder learning rate (the head's: bc.lr)
perspective_tasks: [button-press, reach, box-close]
perspective_directions: [forward, reverse]   # forward: train corner -> test corner2; reverse: the other way
multitask_tasks: [button-press, reach, lever-pull]
ablation_tasks: [hammer, bin-picking, assembly, shelf-place]
baseline_tasks: [reach, lever-pull, hammer, assembly]
# rows of the ablation table to run: full | no_mae | no_local | no_local_no_contrastive (each needs
# its checkpoint below) | no_pretraining_frozen (random-init CLAR, frozen) | no_pretraining (random-init
# CLAR trained with the head: one run per task, the costliest row)
ablation_rows: [full, no_mae, no_local, no_local_no_contrastive, no_pretraining_frozen, no_pretraining]
ablation_checkpoints:     # one pre-training checkpoint per row; null = 'not run'
  full: assets/checkpoints/clar_small_metaworld35/step_001002
  no_mae: null
  no_local: null
  no_local_no_contrastive: null
demo:                     # clar_rl.data.demos.DemoConfig
  out_dir: data/demos_protocol
  episodes: 30            # 25 train + 5 validation
  steps: 200
  cameras: [corner]
  height: 128
  width: 128
  num_points: 1024
  crop: null
  colors: false
  envs_per_task: 0
  max_attempts: 0
  num_workers: 16
  device: null
  fps_backend: auto
  backend: auto          # physics: cpu | warp | auto (warp on a GPU)
  sitegroup: [1, 1, 1, 0, 0, 0]  # sites drawn into the clouds, as MuJoCo's renderer draws them; [0,0,0,0,0,0]: none
  clouds: true           # false: render nothing, store no clouds (only for main_rows=[state]: collection at physics speed)
  # demo clouds from randomised cameras (clar_rl.ops.CameraRandomization), e.g.
  # 'demo.camera_randomization={azimuth_deg:[-30,30],elevation_deg:[-10,10],distance_scale:[0.9,1.1],per:episode,seed:0}'
  # (per: episode | step); null: the named cameras. Evaluation always renders the named cameras.
  # A changed setting needs another demo.out_dir and out_dir (the sets and runs refuse to mix, naming the field).
  camera_randomization: null
bc:                       # clar_rl.stages.bc.BCConfig (tasks / demos / run_dir / seed are set per table)
  num_train: 25
  num_val: 5
  encoder:
    kind: clar
    checkpoint: assets/checkpoints/clar_small_metaworld35/step_001002
    preset: small
    frozen: null
    lr: null
    normalize: none
  hidden: [256, 256, 256]
  epochs: 150
  lr: 1.0e-3
  batch_size: 16
  eval_every: 10
  eval_episodes: 25
  eval_slots: null         # slots per task of the evaluation pools; null: one per episode (fewer: rounds, less memory)
  eval_steps: null
  device: auto
  render_device: null
  num_workers: 16
  backend: auto          # evaluation physics: cpu | warp | auto (warp on a GPU)
  rerun_episodes: 0
  text_features: assets/minilm_task_descriptions.pt
  feature_batch: 512
  stop_when_all_succeeded: true
  progress: true
  bf16: false               # trained encoders' forward passes under bf16 autocast (GPU speed; recorded when on)
  protocol: paper           # paper (Lift3D's: the tables' default) | ours; the five settings below: null = the protocol's
  ema: null
  lr_schedule: null
  weight_decay: null
  grad_clip: null
  obs_noise: null
  select: val_mse           # the `selected` checkpoint: val_mse | val_rollouts (val_episodes per task, validation seeds)
  val_episodes: 25
  augment:                  # training-batch cloud augmentation (clar_rl.ops.CloudAugment); all 0: off (the default)
    jitter_rot_deg: 0.0     # largest rotation of a cloud about its centroid, degrees
    jitter_trans_m: 0.0     # largest translation per axis, metres
    dropout: 0.0            # fraction of points dropped (refilled by copies of kept points), in [0, 1)
    cutout_regions: 0       # occlusion-like holes per cloud
    cutout_radius_m: 0.05   # hole radius, metres
    cutout_min_keep: 0.5    # a cloud that would keep less than this fraction is left whole

hydra:
  run:
    dir: ${out_dir}/.hydra_run
  output_subdir: null
  job:
    chdir: false
