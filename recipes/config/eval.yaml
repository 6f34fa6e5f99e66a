# Evaluate a behaviour-cloning run (recipes/eval.py): the run's policy, one batched evaluation.
# Checked into clar_rl.stages.bc.EvalConfig (same fields and defaults) and run by clar_rl.stages.bc.evaluate.
run_dir: ???              # a recipes/bc.py run directory
which: best               # best | last
episodes: null            # null: the run's eval_episodes
cameras: null             # null: the run's cameras; e.g. [corner2] for a perspective change
steps: null               # null: the run's eval_steps
num_workers: 1
render_device: null
device: auto
backend: auto             # physics: cpu (C MuJoCo) | warp (mujoco-warp) | auto (warp on a GPU); null: the run's recorded one
rerun_episodes: 0         # rerun logs of this many rollouts per task
out_dir: null             # null: <run_dir>/eval_<which>
expect: null              # identity fields the run must have, e.g. expect={encoder: {kind: clar}, tasks: [reach]} or
                          # expect={data: {demos: {num_points: 1024}}, eval_cameras: [corner], backend: cpu}
progress: true

hydra:
  run:
    dir: /tmp/clar_rl_eval_hydra
  output_subdir: null
  job:
    chdir: false
