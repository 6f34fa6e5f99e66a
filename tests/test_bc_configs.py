"""The shipped recipe configs parse into the library's configs (cheap: no env, no training)."""

from __future__ import annotations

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

    stage = bc_recipe.config(_compose("quickstart"))
    cfg = stage.bc
    assert cfg.tasks == ["handle-press"] and stage.collect is True and stage.collect_steps == 60
    assert cfg.encoder.kind == "clar" and cfg.encoder.is_frozen and Path(REPO / cfg.encoder.checkpoint).exists()
    assert cfg.run_dir.startswith("outputs/") and cfg.rerun_episodes >= 1
    assert cfg.backend == "auto"  # collection and evaluation on warp where there is a GPU
    full = bc_recipe.config(_compose("bc")).bc
    # the protocol defaults (Lift3D): 25 + 5 demos, 150 epochs, Adam 1e-3, batch 16, 25 rollouts every 10 epochs
    assert (full.num_train, full.num_val, full.epochs, full.lr, full.batch_size, full.eval_every, full.eval_episodes) == (
        25, 5, 150, 1e-3, 16, 10, 25)
    assert full.hidden == [256, 256, 256]
    main = bc_recipe.config(_compose("bc", ["tasks=main"])).bc
    assert len(main.tasks) == 15


def test_collect_eval_and_experiment_configs():
    from omegaconf import OmegaConf

    from clar_rl.data.demos import DemoConfig

    d = OmegaConf.to_container(_compose("collect"), resolve=True)
    d.pop("hydra", None)
    demo = DemoConfig(**d)
    assert (demo.episodes, demo.steps, demo.cameras, demo.backend) == (30, 200, ["corner"], "auto")
    e = OmegaConf.to_container(_compose("eval", ["run_dir=x"]), resolve=True)
    e.pop("hydra", None)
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
    from clar_rl.data.demos import DemoConfig
    from clar_rl.stages.bc import BCConfig

    full = _bc_recipe().config(_compose("bc", ["backend=warp"])).bc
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
    full = _bc_recipe().config(_compose("bc", ["augment.cutout_regions=2"])).bc
    assert full.augment.cutout_regions == 2 and full.augment.cutout_radius_m == 0.05
    from omegaconf import OmegaConf

    from clar_rl.data.demos import DemoConfig

    d = OmegaConf.to_container(_compose("collect", ["camera_randomization={elevation_deg:[-5,5]}"]), resolve=True)
    d.pop("hydra", None)

    assert DemoConfig(**d).camera_randomization.elevation_deg == (-5.0, 5.0)


def _container(name, overrides=()):
    from omegaconf import OmegaConf

    return OmegaConf.to_container(_compose(name, overrides), resolve=True)


def test_eval_config_has_the_yaml_fields_and_defaults():
    import dataclasses

    from clar_rl.stages.bc import EvalConfig

    e = _container("eval", ["run_dir=runs/x"])
    assert sorted(e) == sorted(f.name for f in dataclasses.fields(EvalConfig))  # no field only on one side
    assert EvalConfig.from_dict(e) == EvalConfig(run_dir="runs/x")  # the recipe's defaults are the library's
    cfg = EvalConfig.from_dict(_container("eval", ["run_dir=r", "which=last", "cameras=[corner2]", "episodes=3",
                                                   "backend=null", "expect={tasks: [reach]}"]))
    assert (cfg.which, cfg.cameras, cfg.episodes, cfg.backend, cfg.expect) == ("last", ["corner2"], 3, None,
                                                                              {"tasks": ["reach"]})


@pytest.mark.parametrize("override, message", [
    ("which=middle", "which must be 'best' or 'last', got 'middle'"),
    ("episodes=0", r"episodes must be an integer >= 1, or null for the run's eval_episodes; got 0"),
    ("steps=501", r"steps must be an integer in \[1, 500\], or null for the run's eval_steps; got 501"),
    ("num_workers=0", "num_workers must be an integer >= 1"),
    ("rerun_episodes=-1", "rerun_episodes must be an integer >= 0"),
    ("backend=gpu", r"backend must be one of \('cpu', 'warp', 'auto'\), got 'gpu'"),
    ("cameras=[]", "cameras is empty"),
    ("cameras=[corner,corner]", "lists \\['corner'\\] more than once"),
    ("expect=reach", "expect must be a mapping"),
    ("progress=3", "progress must be true or false"),
    ("+whch=last", r"unknown eval config fields \['whch'\]; valid: \['run_dir', 'which'"),
])
def test_eval_config_refuses_bad_fields_naming_them(override, message):
    from clar_rl.stages.bc import EvalConfig
    from clar_rl.stages.bc._training import evaluate_run

    with pytest.raises(ValueError, match=message):
        EvalConfig.from_dict(_container("eval", ["run_dir=r", override]))
    if not override.startswith("+"):  # the keyword form refuses the same, before it looks for the run
        key = override.partition("=")[0]
        with pytest.raises(ValueError, match=message):
            evaluate_run("no/such/run", **{key: _container("eval", ["run_dir=r", override])[key]})
    with pytest.raises(ValueError, match="run_dir is missing"):
        EvalConfig.from_dict({"which": "best"})


def test_tasks_main_is_expanded_in_one_place():
    from clar_rl.data.demos import DemoConfig, check_tasks
    from clar_rl.envs import EVAL_TASKS
    from clar_rl.stages.bc import BCConfig

    assert len(EVAL_TASKS) == 15 and check_tasks("main") == list(EVAL_TASKS)
    assert DemoConfig(tasks="main").tasks == BCConfig(tasks="main").tasks == list(EVAL_TASKS)
    assert DemoConfig(**{k: v for k, v in _container("collect", ["tasks=main"]).items() if k != "hydra"}).tasks \
        == list(EVAL_TASKS)  # recipes/collect.py: the config expands it, the recipe does not
    assert _bc_recipe().config(_compose("bc", ["tasks=main"])).bc.tasks == list(EVAL_TASKS)
    with pytest.raises(ValueError, match="Unknown MetaWorld task 'main'"):  # inside a list it is a task name
        check_tasks(["main"])


def test_bc_stage_config_holds_the_collection():
    from clar_rl.stages.bc import BCStageConfig

    qs = _bc_recipe().config(_compose("quickstart"))
    demo = qs.demo_config()
    assert (demo.tasks, demo.out_dir, demo.episodes, demo.steps) == (["handle-press"], qs.bc.demos, 8, 60)
    assert (demo.num_workers, demo.device, demo.backend) == (qs.bc.num_workers, qs.bc.render_device, qs.bc.backend)
    plain = _bc_recipe().config(_compose("bc"))
    assert (plain.collect, plain.collect_steps, plain.demo_config()) == (False, None, None)
    assert BCStageConfig(bc={"tasks": ["reach"]}, collect=True).demo_config().steps == 200
    for override, message in (("collect_steps=0", "collect_steps must be an integer in \\[1, 500\\]"),
                              ("collect=yes", "collect must be true or false, got 'yes'"),
                              ("+collect_stepz=3", "unknown BC config fields \\['collect_stepz'\\]"),
                              ("num_val=-1", "num_val must be an integer >= 0")):
        with pytest.raises(ValueError, match=message):
            _bc_recipe().config(_compose("quickstart", [override]))
