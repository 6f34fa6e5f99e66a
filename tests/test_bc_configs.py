"""The shipped recipe configs parse into the library's configs (cheap: no env, no training)."""

from __future__ import annotations

import inspect
import sys
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

REPO = Path(__file__).resolve().parents[1]
CONFIG = str(REPO / "recipes" / "config")


def _compose(name, overrides=()):
    with initialize_config_dir(CONFIG, version_base=None):
        return compose(name, overrides=list(overrides))


def test_quickstart_and_bc_configs():
    sys.path.insert(0, str(REPO / "recipes"))
    import bc as bc_recipe  # recipes/bc.py

    cfg, extra = bc_recipe.bc_config(_compose("quickstart"))
    assert cfg.tasks == ["handle-press"] and extra["collect"] is True
    assert cfg.encoder.kind == "clar" and cfg.encoder.is_frozen and Path(REPO / cfg.encoder.checkpoint).exists()
    assert cfg.run_dir.startswith("outputs/") and cfg.rerun_episodes >= 1
    assert cfg.backend == "auto"  # collection and evaluation on warp where there is a GPU
    full, _ = bc_recipe.bc_config(_compose("bc"))
    # the protocol defaults (Lift3D): 25 + 5 demos, 150 epochs, Adam 1e-3, batch 16, 25 rollouts every 10 epochs
    assert (full.num_train, full.num_val, full.epochs, full.lr, full.batch_size, full.eval_every, full.eval_episodes) == (
        25, 5, 150, 1e-3, 16, 10, 25)
    assert full.hidden == [256, 256, 256]
    main, _ = bc_recipe.bc_config(_compose("bc", ["tasks=main"]))
    assert len(main.tasks) == 15


def test_collect_eval_and_experiment_configs():
    from omegaconf import OmegaConf

    from clar_rl.bc import evaluate_run
    from clar_rl.data.demos import DemoConfig

    d = OmegaConf.to_container(_compose("collect"), resolve=True)
    d.pop("hydra", None)
    demo = DemoConfig(**d)
    assert (demo.episodes, demo.steps, demo.cameras, demo.backend) == (30, 200, ["corner"], "auto")
    e = OmegaConf.to_container(_compose("eval", ["run_dir=x"]), resolve=True)
    e.pop("hydra", None)
    e.pop("run_dir")
    assert set(e) <= set(inspect.signature(evaluate_run).parameters)
    sys.path.insert(0, str(REPO / "recipes" / "experiments"))
    import tables as tables_recipe  # recipes/experiments/tables.py

    config = tables_recipe.build(_compose("experiments", ["table=main"]))
    demo, bc = config.demo, config.bc
    assert demo.episodes == bc.num_train + bc.num_val == 30
    assert demo.num_workers == bc.num_workers == 16 and bc.device == "auto"
    assert demo.backend == bc.backend == e["backend"] == "auto"  # warp on a GPU host, cpu here
    # the paper's schedule in the tables: 150 epochs, 25 rollouts every 10 epochs, 3 seeds; every row
    from clar_rl.experiments import tables

    assert (bc.epochs, bc.eval_every, bc.eval_episodes, config.seeds) == (150, 10, 25, [0, 1, 2])
    assert config.main_rows == list(tables.MAIN_ROWS) and (REPO / config.clar_checkpoint).exists()
    encs = {row: tables.row_encoder(row, bc.encoder, checkpoint=config.clar_checkpoint, preset=config.scratch_preset,
                                    finetune_lr=config.finetune_lr) for row in config.main_rows}
    assert encs["clar_frozen"].is_frozen and not encs["clar_finetuned"].is_frozen and encs["clar_finetuned"].lr == 1e-4
    assert not encs["clar_scratch"].is_frozen and encs["clar_scratch"].preset == "small" and encs["state"].is_frozen
    assert encs["dp3_lift3d"].normalize == "lift3d" and encs["dp3"].normalize == "none"
    from clar_rl.envs.batched import resolve_backend

    tiny = tables_recipe.build(_compose("experiments_tiny", ["table=main"]))
    tiny_demo, tiny_bc = tiny.demo, tiny.bc
    assert tiny_demo.backend == tiny_bc.backend == "auto"
    assert resolve_backend(tiny_bc.backend, tiny_bc.tasks, tiny_bc.render_device) == "cpu"  # render_device: cpu


def test_backend_is_validated():
    from clar_rl.bc import BCConfig
    from clar_rl.data.demos import DemoConfig

    full, _ = _bc_recipe().bc_config(_compose("bc", ["backend=warp"]))
    assert full.backend == "warp"
    for make in (lambda: BCConfig(backend="mujoco"), lambda: DemoConfig(tasks=["reach"], backend="mujoco")):
        with pytest.raises(ValueError, match="backend must be one of \\('cpu', 'warp', 'auto'\\), got 'mujoco'"):
            make()


def _bc_recipe():
    sys.path.insert(0, str(REPO / "recipes"))
    import bc as bc_recipe  # recipes/bc.py

    return bc_recipe


def test_tables_expose_augmentation_and_randomised_demo_cameras():
    sys.path.insert(0, str(REPO / "recipes" / "experiments"))
    import tables  # recipes/experiments/tables.py

    from clar_rl.ops import CameraRandomization, CloudAugment

    config = tables.build(_compose("experiments", ["table=perspective"]))
    demo, bc = config.demo, config.bc
    assert demo.camera_randomization is None and not bc.augment.enabled  # off by default
    config = tables.build(_compose("experiments", [
        "table=perspective", "bc.augment.jitter_rot_deg=5", "bc.augment.dropout=0.1",
        "demo.camera_randomization={azimuth_deg:[-30,30],per:step,seed:2}"]))
    demo, bc = config.demo, config.bc
    assert bc.augment == CloudAugment(jitter_rot_deg=5.0, dropout=0.1)
    assert demo.camera_randomization == CameraRandomization(azimuth_deg=(-30.0, 30.0), per="step", seed=2)
    assert demo.identity()["camera_randomization"]["per"] == "step" and bc.identity()["augment"]["dropout"] == 0.1
    full, _ = _bc_recipe().bc_config(_compose("bc", ["augment.cutout_regions=2"]))
    assert full.augment.cutout_regions == 2 and full.augment.cutout_radius_m == 0.05
    from omegaconf import OmegaConf

    from clar_rl.data.demos import DemoConfig

    d = OmegaConf.to_container(_compose("collect", ["camera_randomization={elevation_deg:[-5,5]}"]), resolve=True)
    d.pop("hydra", None)

    assert DemoConfig(**d).camera_randomization.elevation_deg == (-5.0, 5.0)
