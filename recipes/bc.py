"""Behaviour cloning on point-cloud features (Hydra; see config/bc.yaml, config/quickstart.yaml).

    python recipes/bc.py --config-name quickstart                     # main job, minutes on a CPU
    python recipes/bc.py tasks=[reach] demos=data/demos               # Lift3D protocol, frozen CLAR
    python recipes/bc.py encoder.kind=dp3 run_dir=runs/bc/dp3         # a baseline in the same harness
    python recipes/bc.py ... resume=true                              # continue an interrupted run

Writes ``run_dir``: run.json, results.{json,csv,md}, history.csv, success.png, checkpoints/, best/
and, with ``rerun_episodes``, eval_rollouts/*.rrd. Prints the success table. With ``collect=true``
and no ``resume``, an existing ``run_dir`` is replaced only if it holds a run and nothing else
(never a demo set or any other data).
"""

from __future__ import annotations

from pathlib import Path

import hydra
from omegaconf import DictConfig, OmegaConf

from clar_rl.bc import BCConfig, results_table, train_bc
from clar_rl.bc_run import clear_run_dir


def bc_config(cfg: DictConfig) -> tuple[BCConfig, dict]:
    d = OmegaConf.to_container(cfg, resolve=True)
    d.pop("hydra", None)
    extra = {k: d.pop(k) for k in ("collect", "collect_steps") if k in d}
    if isinstance(d.get("tasks"), str) and d["tasks"] == "main":
        from clar_rl.envs import EVAL_TASKS

        d["tasks"] = list(EVAL_TASKS)
    return BCConfig.from_dict(d), extra


def run(cfg: DictConfig) -> dict:
    """Collect (``collect=true``), train and evaluate; returns the results (``train_bc``)."""
    bc, extra = bc_config(cfg)
    if extra.get("collect"):
        from clar_rl.data.demos import DemoConfig, collect_demos, summary_table

        fresh = not bc.resume and Path(bc.run_dir).exists()
        if fresh:  # the quickstart starts afresh each time: only ever deletes a run (checked before collecting)
            clear_run_dir(bc.run_dir, bc.demos, dry_run=True)
        demo = DemoConfig(
            tasks=bc.tasks, out_dir=bc.demos, episodes=bc.num_train + bc.num_val,
            steps=int(extra.get("collect_steps") or 200), num_workers=bc.num_workers, device=bc.render_device,
            backend=bc.backend,
        )
        stats = collect_demos(demo, progress=bc.progress)
        print(summary_table(stats))
        if fresh:
            clear_run_dir(bc.run_dir, bc.demos)
    return train_bc(bc)


@hydra.main(config_path="config", config_name="bc", version_base=None)
def main(cfg: DictConfig) -> None:
    results = run(cfg)
    print(results_table(results))
    t = results["timings"]
    print(f"wrote results.md, results.json, results.csv, success.png to {results['config']['run_dir']} "
          f"({t['total_s']:.0f} s: features {t['features_s']:.0f}, train {t['train_s']:.0f}, eval {t['eval_s']:.0f})")


if __name__ == "__main__":
    main()
