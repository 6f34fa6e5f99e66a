"""The configuration of a behaviour-cloning run: :class:`BCConfig` and its :class:`EncoderConfig`;
and of the evaluation of a saved run, :class:`EvalConfig`.

Every field is checked when the config is made, before anything is written (errors name the
field and the valid choices). :meth:`BCConfig.identity` is what a checkpoint must share with a
config to be resumed or evaluated under it, read from the fields' metadata (``identity``, ``never``:
:func:`clar_rl.core._config.setting`). Training and evaluation: :mod:`clar_rl.stages.bc._training`.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import Any

from clar_rl.core import OMIT, Config, check_bool, check_int, check_number, setting
from clar_rl.data.demos import check_tasks
from clar_rl.envs.backend import DEFAULT_BACKEND, Backend
from clar_rl.envs import METAWORLD_MAX_PATH_LENGTH, normalize_cameras, normalize_task
from clar_rl.models import CLAREncoderConfig
from clar_rl.ops import CloudAugment
from clar_rl.policies import CLAR_READOUTS, ENCODER_KINDS, NORMALIZE_MODES
from clar_rl.transforms import check_cameras, check_device

#: the largest seed (numpy's and MuJoCo's seeds are 32-bit; the epoch streams derive from it)
MAX_SEED = 2**32 - 1
#: the widest head layer (a wider one is a typo: its weights would not fit in memory)
MAX_HIDDEN = 8192
#: the training settings a protocol fixes
PROTOCOL_FIELDS = ("ema", "lr_schedule", "weight_decay", "grad_clip", "obs_noise")
#: ``paper``: Lift3D's protocol (Adam 1e-3 constant, nothing else: the tables' default, so the
#: comparison with the paper stays exact); ``ours``: the settings that keep the final checkpoint
#: near the best (docs/BEHAVIOUR_CLONING.md, "Behaviour cloning that keeps its best": what was tried, with figures)
PROTOCOLS: dict[str, dict[str, Any]] = {
    "paper": {"ema": 0.0, "lr_schedule": "constant", "weight_decay": 0.0, "grad_clip": 0.0, "obs_noise": 0.0},
    "ours": {"ema": 0.999, "lr_schedule": "cosine", "weight_decay": 0.0, "grad_clip": 0.0, "obs_noise": 0.0},
}
LR_SCHEDULES = ("constant", "cosine")
SELECT_MODES = ("val_mse", "val_rollouts")
COMPILED_KINDS = ("clar", "clar_scratch")  # encoders whose stacked step torch.compile traces (BCConfig.compile)


def stacked_step_compiles(encoder: "EncoderConfig", num_tasks: int, multitask: bool) -> bool:
    """Whether ``BCConfig.compile`` can trace the run's training step: the stacked step of 2+ tasks'
    trained clar / clar_scratch encoders (pointnet / dp3 do not trace under vmap)."""
    return encoder.kind in COMPILED_KINDS and not encoder.is_frozen and num_tasks > 1 and not multitask
#: a run's checkpoints (``load_policy(which=...)``) and their folders: the last evaluated, the best
#: mean success on the evaluation rollouts, the per-task choice made without them (``select``)
CHECKPOINT_KINDS = {"last": "checkpoints", "best": "best", "selected": "selected"}


def _describe(settings: dict[str, Any]) -> str:
    return ", ".join(f"{k}={v}" for k, v in settings.items())


@dataclass
class EncoderConfig(Config):
    NAME = "BC"

    kind: str = setting("clar", identity=True, never=True)  # clar | clar_scratch | pointnet | dp3 | state
    # recorded for clar only (the others read no checkpoint)
    checkpoint: str | None = setting("assets/checkpoints/clar_small_metaworld35/step_001002", never=True,
                                     identity=lambda e: e.checkpoint if e.kind == "clar" else None)
    # clar_scratch's size (recorded for it only)
    preset: str = setting("small", never=True, identity=lambda e: e.preset if e.kind == "clar_scratch" else None)
    # None: frozen for clar (and state), trained for the others (recorded as resolved)
    frozen: bool | None = setting(None, never=True, identity=lambda e: e.is_frozen)
    lr: float | None = setting(None, identity=True)  # encoder learning rate when trained (None: the head's lr)
    normalize: str = setting("none", identity=True)  # none | lift3d (per-cloud centring + unit radius, Lift3D's)
    # kind=state: the goal xyz too (the clouds show it as the goal site); recorded for kind=state only
    state_goal: bool = setting(True, identity=lambda e: e.state_goal if e.kind == "state" else OMIT)
    # clar / clar_scratch: what the policy reads from the tokens (CLAR_READOUTS); recorded unless "head"
    readout: str = setting("head", never=True, identity=lambda e: e.readout if e.readout != "head" else OMIT)

    def __post_init__(self) -> None:
        for name, choices in (("kind", ENCODER_KINDS), ("normalize", NORMALIZE_MODES), ("readout", CLAR_READOUTS),
                              ("preset", CLAREncoderConfig.PRESETS)):
            if getattr(self, name) not in choices:
                raise ValueError(f"unknown encoder.{name} {getattr(self, name)!r}; choices: {', '.join(choices)}")
        if self.readout != "head" and self.kind not in ("clar", "clar_scratch"):
            raise ValueError(f"encoder.readout={self.readout!r} reads CLAR tokens: it needs encoder.kind clar or "
                             f"clar_scratch, got {self.kind!r}")
        if self.checkpoint is not None and (not isinstance(self.checkpoint, str) or not self.checkpoint):
            raise ValueError(f"encoder.checkpoint must be a pre-training checkpoint (a path) or null; got {self.checkpoint!r}")
        if self.kind == "clar" and not self.checkpoint:
            raise ValueError("encoder.kind=clar needs encoder.checkpoint (a recipes/pretrain.py checkpoint or run "
                             "directory); for CLAR without pre-training use encoder.kind=clar_scratch")
        self.frozen = check_bool("encoder.frozen", self.frozen, none="frozen for clar and state, trained for the others")
        self.state_goal = check_bool("encoder.state_goal", self.state_goal)
        if self.kind == "state" and (self.frozen is False or self.normalize != "none"):
            raise ValueError("encoder.kind=state has no weights and reads no cloud: it takes neither "
                             f"encoder.frozen=false nor encoder.normalize (got frozen={self.frozen}, normalize={self.normalize!r})")

    @property
    def reads_clouds(self) -> bool:
        """Whether the encoder reads point clouds (every kind but ``state``): its demos and
        evaluations need rendered clouds."""
        return self.kind != "state"

    @property
    def is_frozen(self) -> bool:
        return (self.kind in ("clar", "state")) if self.frozen is None else bool(self.frozen)


@dataclass
class BCConfig(Config):
    NAME = "BC"

    tasks: list[str] = setting(factory=lambda: ["reach"], identity=True, never=True)
    multitask: bool = setting(False, identity=True, never=True)  # one head over all tasks with a language feature
    demos: str = "data/demos"
    num_train: int = setting(25, identity=True)
    num_val: int = setting(5, identity=True)
    encoder: EncoderConfig = setting(factory=EncoderConfig, identity=True)
    hidden: list[int] = setting(factory=lambda: [256, 256, 256], identity=True, never=True)
    epochs: int = setting(150, identity=lambda c: c.epochs if c.lr_schedule != "constant" else OMIT)  # in the identity under a schedule over the run
    lr: float = setting(1e-3, identity=True)
    batch_size: int = setting(16, identity=True)
    eval_every: int = setting(10, identity=True)
    eval_episodes: int = setting(25, identity=True)
    # slots per task of the evaluation pool (None: one per episode); fewer: the same episodes in rounds, for a
    # machine short of memory (a C MuJoCo MetaWorld env holds ~32 MB: 15 tasks x 25 episodes, 12 GB)
    eval_slots: int | None = None
    eval_steps: int | None = setting(None, identity=True)  # None: the demos' episode length (200)
    # a task's own horizon (<= eval_steps), e.g. where its expert succeeds early; recorded when set
    eval_task_steps: dict[str, int] | None = setting(
        None, identity=lambda c: dict(c.eval_task_steps) if c.eval_task_steps else OMIT)
    eval_skip_finished: bool = False        # rollouts that succeeded / ended are no longer rendered or encoded (speed only)
    # train / validate on every k-th demo frame; recorded unless 1
    frame_stride: int = setting(1, identity=lambda c: c.frame_stride if c.frame_stride != 1 else OMIT)
    # keep a demo's frames up to its first success + this many (None: all); recorded when set
    frames_after_success: int | None = setting(
        None, identity=lambda c: c.frames_after_success if c.frames_after_success is not None else OMIT)
    eval_cameras: list[str] | None = None   # None: the demos' cameras (else: perspective change)
    seed: int = setting(0, identity=True)
    device: str = "auto"                    # training / encoder device
    render_device: str | None = None        # None: cuda if Warp sees a GPU
    num_workers: int = 1                    # ParallelEnv workers for evaluation rollouts
    backend: str = DEFAULT_BACKEND          # evaluation physics: cpu (C MuJoCo) | warp (mujoco-warp) | auto
    run_dir: str = "runs/bc/default"
    resume: bool | str = False              # true: continue run_dir (error if it holds no run); "auto": continue or start
    resume_allow_changes: list[str] = setting(factory=list)  # identity fields a resume may change on purpose
    rerun_episodes: int = 0                 # rerun logs of this many rollouts of the final evaluation
    text_features: str = "assets/minilm_task_descriptions.pt"
    feature_batch: int = 256
    stop_when_all_succeeded: bool = True    # end a rollout batch early once every episode succeeded
    progress: bool = True
    # training-batch cloud augmentation (rigid jitter, point dropout, cut-outs; all zero: off); turns the
    # feature cache off. Recorded when on
    augment: CloudAugment = setting(factory=CloudAugment,
                                    identity=lambda c: c.augment.to_dict() if c.augment.enabled else OMIT)
    # the training protocol (PROTOCOLS): paper | ours; the five settings below default (null) to its values
    protocol: str = setting("paper", identity=True)
    # decay per step of an exponential moving average of the weights, which is what is evaluated and saved (0: off)
    ema: float | None = setting(None, identity=True)
    lr_schedule: str | None = setting(None, identity=True)    # constant | cosine (to 0 at the last step)
    weight_decay: float | None = setting(None, identity=True)  # decoupled (AdamW) weight decay (0: Adam)
    # largest gradient norm of each task's head (and encoder) (0: off)
    grad_clip: float | None = setting(None, identity=True)
    # training-batch Gaussian noise on the head's input, in units of each input column's batch standard
    # deviation (0: off)
    obs_noise: float | None = setting(None, identity=True)
    # how each task's `selected` checkpoint is chosen without the evaluation rollouts: val_mse (lowest MSE on
    # the validation demos; num_val=0: the last) | val_rollouts (most successes in val_episodes rollouts)
    select: str = setting("val_mse", identity=True)
    # a trained encoder's forward passes under bf16 autocast (39.5 -> 30.5 min of a clar row on an H200,
    # bench/results/stacked_speed_h200.md). Recorded when it acts
    bf16: bool = setting(False, identity=lambda c: True if c.bf16 and not c.encoder.is_frozen else OMIT)
    # torch.compile a trained clar / clar_scratch encoder's stacked training step (42.8 -> 30.0 ms a CLAR step
    # under bf16 on an H100, bench/results/stacked_compile_h100.md; pointnet / dp3 do not trace under vmap).
    # Speed only: not part of the run's identity
    compile: bool = False
    val_episodes: int = setting(25, identity=lambda c: c.val_episodes if c.select == "val_rollouts" else OMIT)

    def __post_init__(self) -> None:
        self.groups_from_mappings()
        self.augment = CloudAugment.from_any(self.augment)
        if self.augment.enabled and self.encoder.kind == "state":
            raise ValueError("augment changes point clouds, but encoder.kind=state reads no cloud: drop augment "
                             "(augment=null) or choose a point-cloud encoder (clar, clar_scratch, pointnet, dp3)")
        self.tasks = check_tasks(self.tasks)
        if not self.hidden:
            raise ValueError("hidden is empty: give the head's layer widths, e.g. hidden=[256,256,256]")
        self.hidden = [check_int("hidden", h, low=1, high=MAX_HIDDEN) for h in self.hidden]
        self.backend = Backend.check(self.backend)
        for name, low in (("num_train", 1), ("num_val", 0), ("epochs", 1), ("eval_every", 1), ("batch_size", 1),
                          ("eval_episodes", 1), ("num_workers", 1), ("feature_batch", 1), ("rerun_episodes", 0),
                          ("frame_stride", 1), ("val_episodes", 1)):
            setattr(self, name, check_int(name, getattr(self, name), low=low))
        self.seed = check_int("seed", self.seed, low=0, high=MAX_SEED)
        for name in ("multitask", "stop_when_all_succeeded", "progress", "bf16", "compile", "eval_skip_finished"):
            setattr(self, name, check_bool(name, getattr(self, name)))
        if self.compile and not stacked_step_compiles(self.encoder, len(self.tasks), self.multitask):
            raise ValueError(f"compile=true compiles the stacked step of several tasks' trained encoders: it needs "
                             f"encoder.kind in {list(COMPILED_KINDS)}, encoder.frozen=false, 2+ tasks and "
                             f"multitask=false (got kind={self.encoder.kind!r}, frozen={self.encoder.is_frozen}, "
                             f"{len(self.tasks)} tasks, multitask={self.multitask}); pointnet / dp3 do not trace "
                             f"under vmap")
        self.device = check_device("device", self.device)
        self.render_device = check_device("render_device", self.render_device, auto=False,
                                          none="cuda if Warp sees a GPU, else cpu")
        for name in ("demos", "run_dir", "text_features"):
            value = os.fspath(v) if isinstance(v := getattr(self, name), os.PathLike) else v
            if not isinstance(value, str) or not value.strip():
                raise ValueError(f"{name} must be a path; got {value!r}")
            setattr(self, name, value)
        self.eval_steps = check_int("eval_steps", self.eval_steps, low=1, high=METAWORLD_MAX_PATH_LENGTH,
                                    none="the demos' episode length")
        self.eval_slots = check_int("eval_slots", self.eval_slots, low=1, none="one slot per episode")
        if self.eval_task_steps is not None:
            if not isinstance(self.eval_task_steps, dict):
                raise ValueError(f"eval_task_steps must map tasks to horizons, e.g. {{reach: 100}}, got {self.eval_task_steps!r}")
            steps = {normalize_task(t): check_int(f"eval_task_steps.{t}", h, low=1, high=self.eval_steps or METAWORLD_MAX_PATH_LENGTH)
                     for t, h in self.eval_task_steps.items()}
            extra = sorted(set(steps) - set(self.tasks))
            if extra:
                raise ValueError(f"eval_task_steps names tasks {extra} that are not in tasks {self.tasks}")
            self.eval_task_steps = steps or None
        self.frames_after_success = check_int("frames_after_success", self.frames_after_success, low=0,
                                              none="every frame of a demo")
        if self.rerun_episodes > self.eval_episodes:
            raise ValueError(f"rerun_episodes must be in [0, eval_episodes={self.eval_episodes}], got {self.rerun_episodes}")
        self.lr = check_number("lr", self.lr, low=0.0, low_open=True)
        self.encoder.lr = check_number("encoder.lr", self.encoder.lr, low=0.0, low_open=True, none="the head's lr")
        if self.eval_cameras is not None:
            self.eval_cameras = check_cameras(self.eval_cameras, self.tasks, "eval_cameras")
        if self.resume not in (True, False, "auto"):
            raise ValueError(f"resume must be true, false or auto (continue run_dir if it holds a run, else start "
                             f"one), got {self.resume!r}")
        self.resume_allow_changes = [self.resume_allow_changes] if isinstance(self.resume_allow_changes, str) \
            else list(self.resume_allow_changes or [])
        self._resolve_protocol()
        if self.select not in SELECT_MODES:
            raise ValueError(f"select must be one of {', '.join(SELECT_MODES)}, got {self.select!r}")
        if os.path.realpath(self.run_dir) == os.path.realpath(self.demos):
            raise ValueError(f"run_dir and demos are the same folder ({self.run_dir}): a run never writes into its "
                             "demo set; choose another run_dir")

    def _resolve_protocol(self) -> None:
        """The protocol's settings for the unset ones, each checked; ``paper`` refuses any other."""
        if self.protocol not in PROTOCOLS:
            raise ValueError(f"protocol must be one of {', '.join(PROTOCOLS)}, got {self.protocol!r}")
        preset = PROTOCOLS[self.protocol]
        for name in PROTOCOL_FIELDS:
            if getattr(self, name) is None:
                setattr(self, name, preset[name])
        if self.lr_schedule not in LR_SCHEDULES:
            raise ValueError(f"lr_schedule must be one of {', '.join(LR_SCHEDULES)}, got {self.lr_schedule!r}")
        for name, high in (("ema", 1), ("weight_decay", math.inf), ("grad_clip", math.inf), ("obs_noise", math.inf)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 <= v < high:
                raise ValueError(f"{name} must be a number in [0, {high}) (0: off), got {v!r}")
            setattr(self, name, float(v))
        other = {n: getattr(self, n) for n in PROTOCOL_FIELDS if getattr(self, n) != preset[n]}
        if self.protocol == "paper" and other:
            raise ValueError(f"protocol=paper is Lift3D's protocol exactly ({_describe(preset)}), so it takes no "
                             f"other {', '.join(f'{k}={v}' for k, v in other.items())}: use protocol=ours "
                             f"({_describe(PROTOCOLS['ours'])}) and set them there")

    def protocol_settings(self) -> dict[str, Any]:
        """The training settings of the run's protocol (resolved): ``ema``, ``lr_schedule``, ..."""
        return {n: getattr(self, n) for n in PROTOCOL_FIELDS}


@dataclass
class EvalConfig(Config):
    """The evaluation of a saved run (``recipes/config/eval.yaml``): :func:`clar_rl.stages.bc.evaluate`.
    ``None`` for ``episodes`` / ``cameras`` / ``steps`` / ``backend``: the run's own. ``expect``:
    identity fields the run must have (nested or dotted, e.g. ``{"encoder": {"kind": "clar"}}``).
    ``out_dir``: where eval.json / eval.md go (``None``: ``<run_dir>/eval_<which>``)."""

    run_dir: str = setting(missing="name a recipes/bc.py run directory, e.g. run_dir=runs/bc/clar_seed0")
    which: str = "best"                     # last | best | selected (CHECKPOINT_KINDS)
    episodes: int | None = None
    cameras: list[str] | None = None
    steps: int | None = None
    num_workers: int = 1
    render_device: str | None = None        # None: cuda if Warp sees a GPU
    device: str = "auto"                    # policy device: auto | cpu | cuda[:i]
    backend: str | None = DEFAULT_BACKEND   # physics: cpu | warp | auto; None: the run's recorded one
    rerun_episodes: int = 0                 # rerun logs of this many rollouts per task
    out_dir: str | None = None
    expect: dict[str, Any] | None = None
    progress: bool = True

    NAME = "eval"

    def __post_init__(self) -> None:
        if not isinstance(self.run_dir, (str, os.PathLike)) or not str(self.run_dir):
            raise ValueError(f"run_dir must be a recipes/bc.py run directory, got {self.run_dir!r}")
        self.run_dir = os.fspath(self.run_dir)
        if self.which not in CHECKPOINT_KINDS:
            raise ValueError(f"which must be one of {', '.join(CHECKPOINT_KINDS)}, got {self.which!r}")
        self.episodes = check_int("episodes", self.episodes, low=1, none="the run's eval_episodes")
        self.steps = check_int("steps", self.steps, low=1, high=METAWORLD_MAX_PATH_LENGTH, none="the run's eval_steps")
        self.rerun_episodes = check_int("rerun_episodes", self.rerun_episodes, low=0)
        self.num_workers = check_int("num_workers", self.num_workers, low=1)
        if self.cameras is not None:
            self.cameras = list(normalize_cameras(self.cameras, "cameras"))
        if self.backend is not None:
            self.backend = Backend.check(self.backend)
        self.device = check_device("device", self.device)
        self.render_device = check_device("render_device", self.render_device, auto=False,
                                          none="cuda if Warp sees a GPU, else cpu")
        if self.out_dir is not None:
            self.out_dir = os.fspath(self.out_dir)
            if not self.out_dir.strip():
                raise ValueError("out_dir is empty: name the folder of eval.json / eval.md, or null for "
                                 "<run_dir>/eval_<which>")
        if self.expect is not None and not isinstance(self.expect, dict):
            raise ValueError(f"expect must be a mapping of identity fields, e.g. expect={{tasks: [reach]}}, "
                             f"got {self.expect!r}")
        self.progress = check_bool("progress", self.progress)
