# Expert demonstrations for behaviour cloning (recipes/collect.py): MetaWorld's scripted experts,
# an episode kept only if it succeeds, clouds of the configured cameras stored as memory-mapped
# tensordicts under out_dir/<task>/. Resumable: rerun the same command to finish a collection.
tasks: [reach]            # any MetaWorld tasks; `tasks=main` = the paper's 15 evaluation tasks
out_dir: data/demos
episodes: 30              # kept episodes per task (Lift3D: 25 train + 5 validation)
steps: 200                # steps per episode
cameras: [corner]         # Lift3D/CLAR: one camera
height: 128
width: 128
num_points: 1024
crop: null                # CropWorkspace overrides (low, high, table_z); null = per-task default
colors: false
envs_per_task: 0          # tries per task per round; 0 = episodes + 20 %
max_attempts: 0           # per task; 0 = 3 x episodes
num_workers: 1            # ParallelEnv workers (1 = everything in this process)
device: null              # render device: null = cuda if Warp sees a GPU, else cpu
fps_backend: auto
backend: auto             # physics: cpu (C MuJoCo) | warp (mujoco-warp) | auto (warp on a GPU); recorded in the manifest
sitegroup: [1, 1, 1, 0, 0, 0]   # sites drawn (MuJoCo's mjvOption.sitegroup: goal markers, arm spheres); [0,0,0,0,0,0]: none
# cameras orbited about the workspace centre by offsets drawn per episode or per step (recorded in the manifest), e.g.
# 'camera_randomization={azimuth_deg:[-30,30],elevation_deg:[-10,10],distance_scale:[0.9,1.1],per:episode,seed:0}'
camera_randomization: null
clouds: true              # false: render nothing, store no point cloud (demos of the state row, encoder.kind=state)

hydra:
  run:
    dir: ${out_dir}/.hydra_run
  output_subdir: null
  job:
    chdir: false
