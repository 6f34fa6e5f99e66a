"""The behaviour-cloning stage as ``recipes/bc.py`` runs it: :class:`BCStageConfig` and :func:`run`.

A stage is a :class:`~clar_rl.bc_config.BCConfig` (train and evaluate, :func:`clar_rl.bc.train_bc`)
plus, for the quick start, an optional collection of the demos first (``collect=true``: the
missing demos of ``bc.tasks`` are collected into ``bc.demos`` with :func:`clar_rl.data.demos.collect_demos`,
``bc.num_train + bc.num_val`` episodes of ``collect_steps`` steps each; a complete set is only
verified). A collecting stage that does not resume starts afresh: an existing ``bc.run_dir`` is
replaced, and only if it holds a run and nothing else (:func:`clar_rl.bc_run.clear_run_dir`,
checked before anything is collected).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from clar_rl.bc_config import BCConfig
from clar_rl.cloud_spec import check_int
from clar_rl.data.demos import DemoConfig
from clar_rl.envs.metaworld_env import METAWORLD_MAX_PATH_LENGTH

__all__ = ["BCStageConfig", "run"]

#: steps per collected episode when ``collect_steps`` is null: the evaluation episodes' length
DEFAULT_COLLECT_STEPS = 200


@dataclass
class BCStageConfig:
    """``recipes/config/bc.yaml`` / ``quickstart.yaml`` checked (:meth:`from_dict`: the flat
    mapping; every field but ``collect`` / ``collect_steps`` is :class:`BCConfig`'s).

    Args:
        bc: the run (a mapping of its fields is converted).
        collect: collect the missing demos of ``bc.tasks`` into ``bc.demos`` first.
        collect_steps: steps per collected episode (``None``: 200).
    """

    bc: BCConfig
    collect: bool = False
    collect_steps: int | None = None

    def __post_init__(self) -> None:
        """Every field is checked here, the collection's included, before anything is written."""
        if isinstance(self.bc, dict):
            self.bc = BCConfig.from_dict(self.bc)
        if not isinstance(self.collect, bool):
            raise ValueError(f"collect must be true or false, got {self.collect!r}")
        self.collect_steps = check_int("collect_steps", self.collect_steps, low=1, high=METAWORLD_MAX_PATH_LENGTH,
                                       none=f"{DEFAULT_COLLECT_STEPS} steps")
        self.demo_config()  # the collection's own checks, now

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> BCStageConfig:
        """From the flat mapping of ``bc.yaml`` (``hydra`` ignored; an unknown name is an error listing
        the valid ones)."""
        d = {k: v for k, v in dict(d).items() if k != "hydra"}
        names = sorted({f.name for f in dataclasses.fields(BCConfig)} | {"collect", "collect_steps"})
        unknown = sorted(set(d) - set(names))
        if unknown:
            raise ValueError(f"unknown BC config fields {unknown}; valid: {names}")
        stage = {f.name: d.pop(f.name) for f in dataclasses.fields(cls) if f.name != "bc" and f.name in d}
        return cls(bc=BCConfig.from_dict(d), **stage)

    def demo_config(self) -> DemoConfig | None:
        """The collection run first (``None`` without ``collect``): the run's tasks, demo folder,
        episode count, workers, render device and physics; cameras and cloud settings are
        :class:`DemoConfig`'s defaults."""
        if not self.collect:
            return None
        bc = self.bc
        return DemoConfig(tasks=bc.tasks, out_dir=bc.demos, episodes=bc.num_train + bc.num_val,
                          steps=self.collect_steps or DEFAULT_COLLECT_STEPS, num_workers=bc.num_workers,
                          device=bc.render_device, backend=bc.backend)


def run(cfg: BCStageConfig) -> dict[str, Any]:
    """Collect (``cfg.collect``), train and evaluate; returns :func:`clar_rl.bc.train_bc`'s results."""
    from clar_rl.bc import train_bc
    from clar_rl.bc_run import clear_run_dir
    from clar_rl.data.demos import collect_demos, summary_table

    bc, demo = cfg.bc, cfg.demo_config()
    if demo is not None:
        fresh = not bc.resume and Path(bc.run_dir).exists()
        if fresh:  # only ever deletes a run: checked before collecting, so a refusal costs nothing
            clear_run_dir(bc.run_dir, bc.demos, dry_run=True)
        print(summary_table(collect_demos(demo, progress=bc.progress)))
        if fresh:
            clear_run_dir(bc.run_dir, bc.demos)
    return train_bc(bc)
