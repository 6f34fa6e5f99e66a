# Camera-robustness sweep of a behaviour-cloning run (recipes/experiments/camera_sweep.py):
# the run's evaluation camera orbited about the workspace centre, the same evaluation seeds at every point.
#   python recipes/experiments/camera_sweep.py run_dir=runs/bc/clar_seed0
#   python recipes/experiments/camera_sweep.py run_dir=runs/bc/clar_seed0 grid=product azimuth_deg=[-30,0,30] elevation_deg=[0,15]
run_dir: ???              # a recipes/bc.py run directory (unused with compare)
which: best               # best | last | selected checkpoint
camera: null              # the camera moved; null: the run's evaluation camera (must be one)
target: null              # orbit centre [x, y, z] world metres; null: the workspace centre on the table, (0, 0.6, 0)
azimuth_deg: [-90, -60, -30, -15, 0, 15, 30, 60, 90]   # about the vertical through the target
elevation_deg: [-15, 0, 15, 30]                        # offset of the elevation angle above the target
distance_scale: [0.8, 1.0, 1.25]                       # camera-target distance, x the base camera's
fovy_deg: [-10, 0, 10]                                 # offset of the vertical field of view
grid: axes                # axes: each axis varied alone (others at the base camera) | product: every combination
episodes: null            # rollouts per task and point; null: the run's eval_episodes
steps: null               # null: the run's eval_steps
backend: null             # physics: cpu | warp | auto; null: the run's recorded one
num_workers: 1
render_device: null       # null: GPU if Warp sees one
device: auto              # policy device
progress: true
out_dir: null             # null: <run_dir>/camera_sweep_<which>_<camera>; each point kept in points/ (resumable)
extra: null               # recorded with every point as is, e.g. extra={encoder: clar_frozen}
compare: null             # {label: sweep out_dir}: only write one table + plot of finished sweeps to out_dir
# Training that survives a moved camera is set where the run is made, and every point records it
# ("training": the run's augment and its demos' camera_randomization): train with recipes/bc.py augment.dropout=0.1 ...
# on demos collected with recipes/collect.py 'camera_randomization={azimuth_deg:[-30,30]}', sweep each run, then
# compare them: 'compare={plain: <sweep dir>, augmented: <sweep dir>, randomised_cameras: <sweep dir>}'

hydra:
  run:
    dir: /tmp/clar_rl_camera_sweep_hydra
  output_subdir: null
  job:
    chdir: false
