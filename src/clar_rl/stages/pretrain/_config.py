"""The configuration of a CLAR pre-training run: :class:`PretrainRunConfig`, the tree of
``recipes/config/pretrain.yaml`` (one dataclass per group), checked once when it is made (errors
name the dotted field and the valid choices). :meth:`PretrainRunConfig.to_dict` is what every
checkpoint manifest stores and a resume compares (every field but those marked ``identity=False``;
``model`` is marked ``never``).
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, field
from typing import Any, Mapping

import torch

from clar_rl.core import Config, check_bool, check_int, check_number, setting
from clar_rl.data import DATA_SOURCES, StreamConfig
from clar_rl.models import CLAREncoderConfig
from clar_rl.training import COMPILE_MODES
from clar_rl.transforms import check_device


class _Settings(Config):
    """A group of the pre-training config: every field is part of the identity unless marked."""

    NAME = "pre-training"
    IDENTITY_BY_DEFAULT = True


#: Config fields filled from ``device_defaults`` when left null: name in the table -> (group, field).
DEVICE_SIZED = {"total_steps": ("optim", "total_steps"), "warmup_steps": ("optim", "warmup_steps"),
                "batch_size": ("optim", "batch_size"), "checkpoint_every": ("checkpoint", "every_n_steps")}


@dataclass
class LossWeights(_Settings):
    """total = mae * L_mae + pi * L_PI + pt * L_PT + local * L_local (paper: 1.5, 0.5, 0.5, 0.5)."""

    mae: float = 1.5
    pi: float = 0.5
    pt: float = 0.5
    local: float = 0.5

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            check_number(f"loss_weights.{f.name}", getattr(self, f.name), low=0.0)


@dataclass
class TeacherSettings(_Settings):
    """2D teachers (kinds are checked by ``clar_rl.models.teachers`` when the model is built)."""

    image: str = "scratch"                  # scratch | random_frozen | mobilenet_v2 | open_clip | hf_clip
    image_checkpoint: str | None = None     # local weights (no model hub here)
    image_options: dict[str, Any] = field(default_factory=dict)
    text: str = "minilm"                    # minilm | precomputed | open_clip | hf_clip | none
    text_checkpoint: str | None = None
    text_options: dict[str, Any] = field(default_factory=dict)
    cache_dir: str | None = None            # frozen image teacher: its outputs computed once into this folder


def _stream_fields() -> dict[str, Any]:
    """``data.stream`` as the YAML has it: every :class:`clar_rl.data.StreamConfig` field, plus the
    runtime entries ``device`` and ``prefetch``, None (the stream's default)."""
    return {**{f.name: None for f in dataclasses.fields(StreamConfig)}, "device": None, "prefetch": None}


@dataclass
class DataSettings(_Settings):
    """Where samples come from: a data set on disk, or a stream rendered while training."""

    source: str = "disk"                    # disk (path) | stream (clar_rl.data._stream)
    path: str | None = None                 # source=disk: a data set built by recipes/build_pretrain_data.py
    num_points: int = 1024                  # a random subset per sample when the data stores more
    # source=stream: StreamConfig fields + device, prefetch (checked by clar_rl.data._stream when it starts)
    stream: dict[str, Any] = field(default_factory=_stream_fields)

    def __post_init__(self) -> None:
        if self.source not in DATA_SOURCES:
            raise ValueError(f"data.source must be one of {', '.join(DATA_SOURCES)}; got {self.source!r}")
        check_int("data.num_points", self.num_points, low=1)
        if not isinstance(self.stream, Mapping):
            raise ValueError(f"data.stream must be a mapping of StreamConfig fields; got {self.stream!r}")
        # every field present (None: the default), so a config from Python and the recipe's compare equal
        self.stream = {**_stream_fields(), **self.stream}


@dataclass
class OptimSettings(_Settings):
    """Point-MAE's AdamW + cosine with warm-up; null sizes come from ``device_defaults``."""

    lr: float = 1e-3
    weight_decay: float = 0.05
    betas: list[float] = field(default_factory=lambda: [0.9, 0.999])
    warmup_steps: int | None = None
    total_steps: int | None = None
    stop_at_step: int | None = setting(None, identity=False)  # end the run here (checkpointed); the schedule still spans total_steps
    min_lr_ratio: float = 0.01
    batch_size: int | None = None           # per process (DDP: global batch = batch_size * world size)
    grad_clip: float | None = 10.0
    # after a resume from a travel checkpoint (no AdamW moments): LR ramped back linearly over this many steps
    rewarmup_steps: int = setting(100, identity=False)

    def __post_init__(self) -> None:
        check_number("optim.lr", self.lr, low=0.0, low_open=True)
        check_number("optim.weight_decay", self.weight_decay, low=0.0)
        self.betas = list(self.betas)
        if len(self.betas) != 2:
            raise ValueError(f"optim.betas must be two numbers in [0, 1), e.g. [0.9, 0.999]; got {self.betas!r}")
        for b in self.betas:
            check_number("optim.betas", b, low=0.0, high=1.0)
        check_int("optim.warmup_steps", self.warmup_steps, low=0, none="device_defaults")
        check_int("optim.total_steps", self.total_steps, low=1, none="device_defaults")
        check_int("optim.stop_at_step", self.stop_at_step, low=1, none="total_steps")
        check_number("optim.min_lr_ratio", self.min_lr_ratio, low=0.0, high=1.0)
        check_int("optim.batch_size", self.batch_size, low=1, none="device_defaults")
        check_number("optim.grad_clip", self.grad_clip, low=0.0, low_open=True, none="no clipping")
        check_int("optim.rewarmup_steps", self.rewarmup_steps, low=0)


@dataclass
class CheckpointSettings(_Settings):
    every_n_steps: int | None = setting(None, identity=False)
    max_shard_mb: float = 15                # each safetensors shard <= this (a bigger single tensor gets its own)
    keep_last: int = setting(3, identity=False)
    exclude_prefixes: list[str] = field(default_factory=list)  # model state prefixes not saved

    def __post_init__(self) -> None:
        check_int("checkpoint.every_n_steps", self.every_n_steps, low=1, none="device_defaults")
        check_number("checkpoint.max_shard_mb", self.max_shard_mb, low=0.0, low_open=True)
        check_int("checkpoint.keep_last", self.keep_last, low=1)
        self.exclude_prefixes = list(self.exclude_prefixes)


@dataclass
class DDPSettings(_Settings):
    # CLAR's losses can leave modules without gradient on a step, which plain DDP treats as an error.
    find_unused_parameters: bool = True

    def __post_init__(self) -> None:
        check_bool("ddp.find_unused_parameters", self.find_unused_parameters)


_ALL_SIZES = "give all of total_steps, warmup_steps, batch_size, checkpoint_every"


@dataclass
class DeviceSizes(_Settings):
    total_steps: int = setting(missing=_ALL_SIZES)
    warmup_steps: int = setting(missing=_ALL_SIZES)
    batch_size: int = setting(missing=_ALL_SIZES)
    checkpoint_every: int = setting(missing=_ALL_SIZES)

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            check_int(f"device_defaults.{f.name}", getattr(self, f.name), low=0 if f.name == "warmup_steps" else 1)


@dataclass
class DeviceDefaults(_Settings):
    """Sizes for the null fields of ``DEVICE_SIZED``: the paper-scale GPU run, or minutes on a CPU."""

    cuda: DeviceSizes = field(default_factory=lambda: DeviceSizes(30000, 1000, 128, 1000))
    cpu: DeviceSizes = field(default_factory=lambda: DeviceSizes(60, 6, 8, 30))


@dataclass
class RerunSettings(_Settings):
    enabled: bool = False
    path: str | None = None                 # None: <run_dir>/pretrain.rrd
    every_n_steps: int = 200

    def __post_init__(self) -> None:
        check_bool("rerun.enabled", self.enabled)
        check_int("rerun.every_n_steps", self.every_n_steps, low=1)


@dataclass
class AblationSettings(_Settings):
    """The paper's ablations (``recipes/config/ablation/*.yaml``): which losses are on."""

    name: str = "full"
    use_mae: bool = True
    use_global: bool = True
    use_local: bool = True

    def __post_init__(self) -> None:
        for f in ("use_mae", "use_global", "use_local"):
            check_bool(f"ablation.{f}", getattr(self, f))


@dataclass
class PretrainRunConfig(_Settings):
    """One pre-training run. ``model``: ``{preset: tiny|small|base, <CLAREncoderConfig field>: value or
    null}`` (a non-null field overrides the preset). ``pretrain_options``: extra ``CLARPretrainConfig``
    fields. ``resume``: continue the latest checkpoint in ``run_dir`` (its config, but for
    ``resume_allow_changes``, never ``model.*``, must be this one)."""

    model: dict[str, Any] = setting(factory=lambda: {"preset": "small"}, never=True)
    ablation: AblationSettings = field(default_factory=AblationSettings)
    seed: int = 0
    mask_ratio: float = 0.6
    loss_weights: LossWeights = field(default_factory=LossWeights)
    pretrain_options: dict[str, Any] = field(default_factory=dict)
    teacher: TeacherSettings = field(default_factory=TeacherSettings)
    data: DataSettings = field(default_factory=DataSettings)
    optim: OptimSettings = field(default_factory=OptimSettings)
    checkpoint: CheckpointSettings = field(default_factory=CheckpointSettings)
    ddp: DDPSettings = field(default_factory=DDPSettings)
    device_defaults: DeviceDefaults = setting(factory=DeviceDefaults, identity=False)
    run_dir: str = setting("runs/pretrain/default", identity=False)
    resume: bool = setting(False, identity=False)
    resume_allow_changes: list[str] = setting(factory=list, identity=False)
    device: str = "auto"                    # auto = cuda if available else cpu
    bf16: bool | None = None                # None: on for cuda, off for cpu
    compile: bool | str = False             # true | a torch.compile mode (COMPILE_MODES), e.g. reduce-overhead
    log_every_n_steps: int = setting(10, identity=False)
    progress: bool = setting(True, identity=False)
    rerun: RerunSettings = setting(factory=RerunSettings, identity=False)

    def __post_init__(self) -> None:
        self.groups_from_mappings()
        self.model = _check_model(self.model)
        check_int("seed", self.seed, low=0)
        check_number("mask_ratio", self.mask_ratio, low=0.0, high=1.0, low_open=True)
        if self.mask_ratio >= 1.0:
            raise ValueError(f"mask_ratio must be in (0, 1): some patches must stay visible; got {self.mask_ratio}")
        self.pretrain_options = dict(self.pretrain_options or {})
        if isinstance(self.run_dir, os.PathLike):
            self.run_dir = os.fspath(self.run_dir)
        if not isinstance(self.run_dir, str) or not self.run_dir.strip():
            raise ValueError(f"run_dir must name the run's folder, e.g. run_dir=runs/pretrain/tiny; got {self.run_dir!r} "
                             "(an empty run_dir would write into the current directory)")
        check_bool("resume", self.resume)
        allow = self.resume_allow_changes
        self.resume_allow_changes = [allow] if isinstance(allow, str) else list(allow or [])
        self.device = check_device("device", self.device)
        check_bool("bf16", self.bf16, none="on for cuda, off for cpu")
        if not (isinstance(self.compile, bool) or self.compile in COMPILE_MODES):
            raise ValueError(f"compile must be true, false or a torch.compile mode {list(COMPILE_MODES)}; got {self.compile!r}")
        check_int("log_every_n_steps", self.log_every_n_steps, low=1)
        check_bool("progress", self.progress)

    def with_device_sizes(self, device: torch.device | str) -> tuple["PretrainRunConfig", dict[str, Any]]:
        """A copy with the null sizes of ``DEVICE_SIZED`` filled from ``device_defaults[cuda|cpu]``,
        and ``{dotted field: value}`` of what was filled (this config is left as it is)."""
        table = self.device_defaults.cuda if torch.device(device).type == "cuda" else self.device_defaults.cpu
        groups = {"optim": {}, "checkpoint": {}}
        filled = {}
        for name, (group, attr) in DEVICE_SIZED.items():
            if getattr(getattr(self, group), attr) is None:
                groups[group][attr] = filled[f"{group}.{attr}"] = getattr(table, name)
        out = dataclasses.replace(self, optim=dataclasses.replace(self.optim, **groups["optim"]),
                                  checkpoint=dataclasses.replace(self.checkpoint, **groups["checkpoint"]))
        return out, filled


#: The model fields of ``recipes/config/model/*.yaml`` (None: the preset's value); always present in
#: :meth:`PretrainRunConfig.to_dict`, so a run made from Python and one made by the recipe compare equal.
MODEL_SIZE_FIELDS = ("num_groups", "group_size", "trans_dim", "depth", "num_heads", "drop_path_rate", "feature_dim",
                     "decoder_depth", "decoder_num_heads")


def _check_model(model: Any) -> dict[str, Any]:
    """``{preset, <CLAREncoderConfig field>: value or None}``: preset a known one, fields real ones,
    the fields of :data:`MODEL_SIZE_FIELDS` filled with None where absent."""
    if not isinstance(model, Mapping):
        raise ValueError(f"model must be a mapping such as {{preset: small, trans_dim: null}}; got {model!r}")
    model = dict(model)
    presets = list(CLAREncoderConfig.PRESETS)
    if model.get("preset") not in presets:
        raise ValueError(f"model.preset must be one of {', '.join(presets)}; got {model.get('preset')!r}")
    sizes = [f.name for f in dataclasses.fields(CLAREncoderConfig)]
    unknown = sorted(set(model) - {"preset", "name"} - set(sizes))
    if unknown:
        raise ValueError(f"unknown model field{'s' if len(unknown) > 1 else ''} {', '.join('model.' + k for k in unknown)}; "
                         f"valid: preset, {', '.join(sizes)}")
    return {"preset": model["preset"], **{k: None for k in MODEL_SIZE_FIELDS}, **model}
