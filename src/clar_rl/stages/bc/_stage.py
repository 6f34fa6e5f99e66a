"""The behaviour-cloning stage as ``recipes/bc.py`` runs it: :class:`BCStageConfig` and :func:`run`.

A stage is a :class:`~clar_rl.stages.bc.BCConfig` plus, for the quick start, an optional collection
of the missing demos first (``collect=true``: ``bc.num_train + bc.num_val`` episodes of
``collect_steps`` steps per task into ``bc.demos``). A collecting stage holds the run's lock from
before it collects until the run is trained; one that does not resume empties ``bc.run_dir`` first
(only a run's folder: :func:`clar_rl.stages.bc.clear_run_dir`, checked before anything is collected).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from clar_rl.core import Config, check_bool, check_int, setting
from clar_rl.data.demos import DemoConfig, collect_demos, summary_table
from clar_rl.envs import METAWORLD_MAX_PATH_LENGTH
from clar_rl.stages.bc._config import BCConfig
from clar_rl.stages.bc._run import check_inputs, check_run_dir, clear_run_dir
from clar_rl.stages.bc._training import train_bc
from clar_rl.storage.store import FolderLock

#: steps per collected episode when ``collect_steps`` is null: the evaluation episodes' length
DEFAULT_COLLECT_STEPS = 200


@dataclass
class BCStageConfig(Config):
    """``recipes/config/bc.yaml`` / ``quickstart.yaml`` (:meth:`from_dict`: the flat mapping; every
    field but ``collect`` / ``collect_steps``, steps per collected episode, is :class:`BCConfig`'s)."""

    NAME = "BC"

    bc: BCConfig = setting(inline=True)
    collect: bool = False
    collect_steps: int | None = None

    def __post_init__(self) -> None:
        self.groups_from_mappings()
        self.collect = check_bool("collect", self.collect)
        self.collect_steps = check_int("collect_steps", self.collect_steps, low=1, high=METAWORLD_MAX_PATH_LENGTH,
                                       none=f"{DEFAULT_COLLECT_STEPS} steps")
        self.demo_config()  # the collection's own checks, now

    def demo_config(self) -> DemoConfig | None:
        """The collection run first (``None`` without ``collect``), with :class:`DemoConfig`'s cameras
        and cloud settings."""
        if not self.collect:
            return None
        bc = self.bc
        return DemoConfig(tasks=bc.tasks, out_dir=bc.demos, episodes=bc.num_train + bc.num_val,
                          steps=self.collect_steps or DEFAULT_COLLECT_STEPS, num_workers=bc.num_workers,
                          device=bc.render_device, backend=bc.backend)


def run(cfg: BCStageConfig) -> dict[str, Any]:
    """Collect (``cfg.collect``), train and evaluate; returns :func:`clar_rl.stages.bc.train_bc`'s results."""
    bc, demo = cfg.bc, cfg.demo_config()
    if demo is None:
        return train_bc(bc)
    check_inputs(bc)  # the encoder and text features exist: checked before anything is collected or created
    check_run_dir(bc.run_dir, bc.demos)
    # the run's lock from here to the end (train_bc takes it again, re-entrantly): a second stage on
    # this run_dir is refused before it collects, clears or writes anything
    with FolderLock(bc.run_dir, purpose="training a behaviour-cloning run in"):
        fresh = not bc.resume
        if fresh:  # only ever empties a run: checked before collecting, so a refusal costs nothing
            clear_run_dir(bc.run_dir, bc.demos, dry_run=True)
        print(summary_table(collect_demos(demo, progress=bc.progress)))
        if fresh:
            clear_run_dir(bc.run_dir, bc.demos)
        return train_bc(bc)
