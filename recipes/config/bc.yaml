# Behaviour cloning on point-cloud features (recipes/bc.py), the Lift3D protocol by default:
# 25 train + 5 val demos per task, Lift3D's MLP head, Adam 1e-3, batch 16, 150 epochs, an evaluation
# of 25 rollouts x 200 steps every 10 epochs (success at any step), best AND final success.
# Demos come from recipes/collect.py (same cameras / points; the error says the command).
tasks: [reach]            # several tasks = independent heads (and trained encoders) trained concurrently
multitask: false          # true: ONE head over all tasks with a language feature
demos: data/demos
num_train: 25
num_val: 5
encoder:
  kind: clar              # clar | clar_scratch | pointnet | dp3 | state (simulator state, no cloud)
  checkpoint: assets/checkpoints/clar_small_metaworld35/step_001002
  preset: small           # clar_scratch's size
  frozen: null            # null: frozen for clar and state (features cached), trained for the others
  lr: null                # encoder lr when trained (null: lr); fine-tune CLAR with frozen=false lr=1e-4
  normalize: none         # none | lift3d: Lift3D's per-cloud centring + unit-radius scaling
  state_goal: true        # kind=state: the goal xyz too (the clouds show it as the goal site); false: without
  readout: head           # clar / clar_scratch: head (the pooled feature pre-training aligns) | maxmean | max | mean |
                          #   moments (clar_rl.policies.clar_readout)
hidden: [256, 256, 256]
epochs: 150
lr: 1.0e-3
batch_size: 16
eval_every: 10
eval_episodes: 25
eval_slots: null          # slots per task of the evaluation pool; null: one per episode. Fewer: rounds of the same
                          # episodes (a C MuJoCo env holds ~32 MB: 15 tasks x 25 episodes at once need 12 GB)
eval_steps: null          # null: the demos' episode length
eval_cameras: null        # null: the demos' cameras; e.g. [corner2] for a perspective change
seed: 0
device: auto              # head / encoder device
render_device: null       # null: cuda if Warp sees a GPU, else cpu
num_workers: 1            # ParallelEnv workers of the evaluation rollouts
backend: auto             # evaluation physics: cpu (C MuJoCo) | warp (mujoco-warp) | auto (warp on a GPU)
run_dir: runs/bc/${encoder.kind}_seed${seed}
resume: false             # true: continue run_dir from its last checkpoint (error if there is none); auto: continue or start
resume_allow_changes: []  # identity fields a resume may change on purpose, e.g. [epochs] or [eval_cameras] (recorded in run.json)
rerun_episodes: 0         # rerun logs of this many rollouts (per task) of the final evaluation
text_features: assets/minilm_task_descriptions.pt
feature_batch: 256
stop_when_all_succeeded: true
progress: true
bf16: false               # a trained encoder's forward passes under bf16 autocast (faster on a GPU; recorded when on)
compile: false            # torch.compile the stacked step of trained clar / clar_scratch encoders (GPU speed; not recorded)
# the training protocol (clar_rl.stages.bc.PROTOCOLS): paper = Lift3D's (Adam 1e-3 constant, nothing else: the
# tables' default) | ours (the settings that keep the final checkpoint near the best; docs/BEHAVIOUR_CLONING.md). The five settings
# below are null = the protocol's; protocol=paper takes no other value
protocol: paper
ema: null                 # decay per step of a moving average of the weights, which is evaluated and saved; 0: off
lr_schedule: null         # constant | cosine (to 0 at the last step)
weight_decay: null        # decoupled (AdamW) weight decay; 0: Adam
grad_clip: null           # largest gradient norm of each task's head (and encoder); 0: off
obs_noise: null           # training noise on the head's input, in units of each column's batch std; 0: off
# the `selected` checkpoint, chosen per task without the evaluation rollouts (written to run_dir/selected/):
# val_mse (lowest MSE on the validation demos) | val_rollouts (most successes in val_episodes rollouts per task
# from validation seeds, disjoint from the evaluation's; ties: lowest MSE)
select: val_mse
val_episodes: 25
# training-batch cloud augmentation (clar_rl.ops.CloudAugment); all 0: off (the default). With a frozen
# encoder the feature cache is then off: features are computed per batch from the augmented clouds.
augment:
  jitter_rot_deg: 0.0     # largest rotation of a cloud about its centroid, degrees
  jitter_trans_m: 0.0     # largest translation per axis, metres
  dropout: 0.0            # fraction of points dropped (refilled by copies of kept points), in [0, 1)
  cutout_regions: 0       # occlusion-like holes per cloud
  cutout_radius_m: 0.05   # hole radius, metres
  cutout_min_keep: 0.5    # a cloud that would keep less than this fraction is left whole

hydra:
  run:
    dir: ${run_dir}/.hydra_run
  output_subdir: null
  job:
    chdir: false
