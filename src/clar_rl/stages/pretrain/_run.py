"""A CLAR pre-training run: :func:`run` (``recipes/pretrain.py`` is its Hydra wrapper), wiring the data
set (:class:`clar_rl.data.PretrainDataset`, or a stream), ``clar_rl.models.build_pretrainer`` and
:class:`clar_rl.training.Trainer`, under torchrun or in one process.

Writes into ``run_dir``: ``losses.csv``, ``loss_curves.png``, ``summary.json``, ``checkpoints/step_*/``
(with the encoder's own config), ``pretrain.log``, ``.hydra/config.yaml`` (sizes filled) and
``run.json`` (the run's marker). Nothing is written before the run is accepted: a missing data set,
a run dir holding anything but a pre-training run's files, checkpoints without ``resume=True``, or a
resume whose config differs from the checkpoint's is refused first. Rank 0 holds the run dir's lock
for the whole run.
"""

from __future__ import annotations

import logging
import os
from contextlib import ExitStack, contextmanager
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping, Sequence

import torch

from clar_rl.core import keys
from clar_rl.core.rng import seed_everything
from clar_rl.data import PretrainDataset, stream_training_data
from clar_rl.stages.pretrain._config import PretrainRunConfig
from clar_rl.storage.checkpoint import CHECKPOINT_FILES, CHECKPOINT_KIND, latest_checkpoint, unwrap_model
from clar_rl.storage.manifest import atomic_write_text, read_manifest, write_manifest
from clar_rl.storage.store import FolderLocked, check_owned_dir, owned_dir
from clar_rl.training import (
    Callbacks, Checkpointing, Runtime, Trainer, TrainResult, TrainSteps, barrier, broadcast_object, build_optimizer,
    check_resume_config, cleanup_distributed, cosine_with_warmup, init_distributed, resume_point, to_device,
    write_summary,
)
from clar_rl.transforms import log_attention_maps

log = logging.getLogger("clar_rl.pretrain")
#: The format of Hydra's console handler (``recipes/config/hydra/job_logging/clar.yaml``).
LOG_FORMAT = "[%(asctime)s][%(name)s][%(levelname)s] - %(message)s"
BUILD_COMMAND = "python recipes/build_pretrain_data.py out_dir=<dir>"

#: Fields that may differ on resume without a word (marked ``identity=False``): they do not change what
#: is trained (``device_defaults`` matters through the sizes it fills, compared as filled).
RESUME_IGNORED = PretrainRunConfig.not_identity()
#: Fields that can never change on resume (the checkpoint's weights would not fit): those marked ``never``.
RESUME_NEVER_ALLOWED = PretrainRunConfig.never_changed()

#: the marker of a pre-training run dir (``run.json``) and every path a run writes there
PRETRAIN_RUN_KIND = "clar_rl.pretrain.run"
RUN_RECORD = "run.json"
PRETRAIN_RUN_FILES = (RUN_RECORD, "losses.csv", "loss_curves.png", "summary.json", "pretrain.log", "pretrain.rrd",
                      ".hydra/*", *(f"checkpoints/{f}" for f in CHECKPOINT_FILES))

ModelBuilder = Callable[[PretrainRunConfig, list], torch.nn.Module]
DataBuilder = Callable[[PretrainRunConfig], "tuple[Any, list]"]


def model_config(cfg: PretrainRunConfig) -> dict[str, Any]:
    """The run's config -> the mapping ``clar_rl.models.build_pretrainer`` reads."""
    encoder = {"preset": cfg.model["preset"]}
    encoder.update({k: v for k, v in cfg.model.items() if k not in ("preset", "name") and v is not None})
    w, ab, t = cfg.loss_weights, cfg.ablation, cfg.teacher
    pretrain = {"mask_ratio": cfg.mask_ratio, "alpha": w.mae, "beta": w.pi, "gamma": w.pt, "theta": w.local,
                "use_mae": ab.use_mae, "use_global": ab.use_global, "use_local": ab.use_local, **cfg.pretrain_options}
    image = {"kind": t.image, **t.image_options, **({"checkpoint_path": t.image_checkpoint} if t.image_checkpoint else {})}
    text = {"kind": t.text, **t.text_options, **({"checkpoint_path": t.text_checkpoint} if t.text_checkpoint else {})}
    return {"encoder": encoder, "pretrain": pretrain, "image_teacher": image, "text_teacher": text}


def build_model(cfg: PretrainRunConfig, tasks: list[dict[str, Any]]) -> torch.nn.Module:
    from clar_rl.models import build_pretrainer  # model modules are imported where used

    # One list of descriptions per task id; the text teacher encodes them once into a table.
    descriptions = [list(t.get("descriptions") or [t["name"]]) for t in tasks] if tasks else None
    return build_pretrainer(model_config(cfg), descriptions)


def data_path(cfg: PretrainRunConfig) -> Path:
    """``cfg.data.path`` checked: set, and a pre-training data set (its ``manifest.json``)."""
    if not cfg.data.path:
        raise ValueError(
            "data.path is not set: pass the pre-training data set, e.g. data.path=data/pretrain_small. "
            f"Build one first with `{BUILD_COMMAND}` (e.g. out_dir=data/pretrain_small: CPU defaults, a few minutes)."
        )
    path = Path(str(cfg.data.path))
    if not (path / "manifest.json").is_file():
        what = "does not exist" if not path.exists() else "holds no manifest.json (not a pre-training data set)"
        raise FileNotFoundError(
            f"data.path={path} {what}. Build the data set with `{BUILD_COMMAND.replace('<dir>', str(path))}`, "
            "or point data.path at an existing one."
        )
    return path


def build_data(cfg: PretrainRunConfig) -> tuple[Any, list[dict[str, Any]]]:
    """(indexable data set of pre-training samples, the task list ``[{name, descriptions}]``): the
    data set at ``data.path``, or for ``data.source=stream`` a stream rendered while training
    (:func:`clar_rl.data._stream.stream_training_data`)."""
    if cfg.data.source == "stream":
        return stream_training_data(cfg.to_dict())
    data = PretrainDataset(data_path(cfg))
    return data, list(data.manifest.get("tasks", []))


class JoinedData:
    """Samples and their cached frozen-teacher outputs, indexed together (``Trainer`` calls
    ``get_batch``), so the frozen teacher never runs in the training loop."""

    def __init__(self, data: Any, features: Any):
        self.data, self.features = data, features

    def __len__(self) -> int:
        return len(self.data)

    def get_batch(self, idx: torch.Tensor) -> Any:
        return self.data[idx].update(self.features[idx])


def maybe_cache_teacher(cfg: PretrainRunConfig, model: torch.nn.Module, data: Any, is_main: bool) -> Any:
    teacher = getattr(model, "frozen_image_teacher", None)
    if not cfg.teacher.cache_dir or teacher is None:
        return data
    from clar_rl.models.teachers import TeacherFeatureCache

    # Keyed on the data set's content (its shards' checksums), the teacher and the image key.
    cache = TeacherFeatureCache(cfg.teacher.cache_dir, teacher)
    features = cache.load(data)
    if features is None:
        if is_main:
            log.info("computing frozen teacher features into %s", cache.directory_for(data))
            cache.build(data)
        barrier()
        features = cache.load(data)
    return JoinedData(data, features)


def make_prepare_batch(cfg: PretrainRunConfig, device: torch.device, model: Any = None) -> Callable[[Any], Any]:
    """``batch -> batch`` on ``device``: moved, subsampled to ``data.num_points``, and grouped by a model
    with ``add_group_indices`` (FPS + KNN outside the maybe compiled forward: no host sync in its
    graph). A batch that arrives grouped keeps its indices unless the subsampling changed its cloud."""
    num_points = cfg.data.num_points
    add_group_indices = getattr(model, "add_group_indices", None)

    def prepare(batch: Any) -> Any:
        batch = to_device(batch, device)
        points = batch.get(keys.POINT_CLOUD)
        # grouped where it was produced (a stream's producer thread, StreamData.set_group)
        grouped = all(k in batch.keys() for k in (keys.PATCH_CENTER_INDEX, keys.PATCH_INDEX))
        if points.shape[-2] > num_points:
            grouped = False  # the indices were into the full cloud
            # a random subset per sample, from the global RNG (restored on resume)
            idx = torch.rand(points.shape[:-1], device=points.device).argsort(-1)[..., :num_points]
            for key in (keys.POINT_CLOUD, keys.POINT_CLOUD_COLORS):
                if key in batch.keys():
                    t = batch.get(key)
                    batch.set(key, t.gather(-2, idx[..., None].expand(*idx.shape, t.shape[-1])))
        if add_group_indices is not None and not grouped:  # after the subsampling: indices into this cloud
            batch = add_group_indices(batch)
        return batch

    return prepare


def rerun_hook(cfg: PretrainRunConfig, run_dir: Path) -> Callable[..., None]:
    """Every ``rerun.every_n_steps``: the step's scalars, the first sample's cloud and its attention
    maps (``clar_rl.transforms.log_attention_maps``)."""
    try:
        import rerun as rr
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError("rerun.enabled=true needs rerun-sdk: pip install 'clar_rl[rerun]'") from e

    rec = rr.RecordingStream("clar_rl_pretrain")
    rec.save(str(cfg.rerun.path or run_dir / "pretrain.rrd"))

    def hook(trainer: Trainer, step: int, batch: Any, out: Any) -> None:
        if step % cfg.rerun.every_n_steps:
            return
        rec.set_time("step", sequence=step)
        for k, v in out.items():
            if isinstance(v, torch.Tensor) and v.numel() == 1:
                rec.log(f"train/{k}", rr.Scalars(float(v.detach())))
        points = batch.get(keys.POINT_CLOUD, None)
        if points is not None:
            rec.log("batch/point_cloud", rr.Points3D(points[0, :, :3].detach().float().cpu().numpy()))
        model = unwrap_model(trainer.model)
        if hasattr(model, "attention_maps"):
            # deformable sampling points and weights over the image, per-patch attention on the cloud
            was_training = model.training
            model.eval()
            log_attention_maps(rec, model, batch)
            model.train(was_training)

    return hook


def _is_run(run_dir: Path) -> bool:
    """``run_dir`` holds a pre-training run: its ``run.json``, or only ``checkpoints/`` with a
    pre-training checkpoint (a travel checkpoint copied there on a fresh machine to resume it)."""
    if (run_dir / RUN_RECORD).is_file():
        try:
            return read_manifest(run_dir, RUN_RECORD).get("kind") == PRETRAIN_RUN_KIND
        except (OSError, ValueError):
            return False
    return latest_checkpoint(run_dir / "checkpoints") is not None


#: a run dir a run writes: absent, empty or a pre-training run's (:func:`_is_run`), holding nothing but
#: :data:`PRETRAIN_RUN_FILES` at any depth (else :class:`~clar_rl.storage.store.ForeignFolder`)
RUN_DIR_OWNER = dict(files=PRETRAIN_RUN_FILES, kinds=[CHECKPOINT_KIND, PRETRAIN_RUN_KIND], what="pre-training run",
                     marker=_is_run, doing="write a pre-training run into it")


def write_run_record(plain_cfg: Mapping[str, Any], run_dir: Path, resumed: Path | None, allowed: list,
                     overrides: Sequence[str] | None) -> None:
    """``run_dir/run.json`` (the run's marker) and ``run_dir/.hydra/config.yaml`` (+ ``overrides.yaml``).
    A resume with the same config leaves the record alone; one with allowed changes keeps the
    previous record as ``config.before_<step dir>.yaml``."""
    from omegaconf import OmegaConf

    write_manifest(run_dir, kind=PRETRAIN_RUN_KIND, format_version=1, config=dict(plain_cfg), seed=plain_cfg.get("seed"),
                   name=RUN_RECORD)
    record = run_dir / ".hydra"
    record.mkdir(parents=True, exist_ok=True)
    target = record / "config.yaml"
    if resumed is not None and target.exists():
        if not allowed:
            return
        os.replace(target, record / f"config.before_{resumed.name}.yaml")
    atomic_write_text(target, OmegaConf.to_yaml(OmegaConf.create(dict(plain_cfg))))
    if overrides is not None:
        atomic_write_text(record / "overrides.yaml", OmegaConf.to_yaml(OmegaConf.create(list(overrides))))


@contextmanager
def log_file(run_dir: Path) -> Iterator[logging.Handler]:
    """The run's log into ``run_dir/pretrain.log`` (appended on resume), in :data:`LOG_FORMAT`."""
    root = logging.getLogger()
    handler = logging.FileHandler(run_dir / "pretrain.log", mode="a", encoding="utf-8")
    handler.setFormatter(logging.Formatter(LOG_FORMAT))
    handler.setLevel(logging.INFO)
    level = root.level
    root.addHandler(handler)
    if root.level > logging.INFO or root.level == logging.NOTSET:
        root.setLevel(logging.INFO)  # not launched through Hydra: its job logging did not set it
    try:
        yield handler
    finally:
        root.removeHandler(handler)
        root.setLevel(level)
        handler.close()


def run(cfg: PretrainRunConfig | Mapping[str, Any], *, overrides: Sequence[str] | None = None,
        model_builder: ModelBuilder = build_model, data_builder: DataBuilder = build_data) -> TrainResult:
    """Pre-train as ``cfg`` says (a :class:`PretrainRunConfig`, or a mapping of its fields); returns the
    trainer's :class:`~clar_rl.training.TrainResult`. ``overrides``: the command line's, recorded in
    ``.hydra/overrides.yaml``. ``model_builder(cfg, tasks)`` / ``data_builder(cfg) -> (data, tasks)``
    replace the real model and data set. The sizes ``device_defaults`` fills go into a copy of ``cfg``."""
    if not isinstance(cfg, PretrainRunConfig):
        cfg = PretrainRunConfig.from_dict(cfg)
    info = init_distributed(device=cfg.device)
    held = ExitStack()  # the run dir's lock, then the log file (closed first)
    try:
        # Every rank must use rank 0's run dir (a ${now:...} name can differ by a second across ranks).
        run_dir = Path(broadcast_object(cfg.run_dir))
        if info.device.type == "cuda":
            torch.backends.cuda.matmul.allow_tf32 = True
            torch.backends.cudnn.allow_tf32 = True
        cfg, filled = cfg.with_device_sizes(info.device)
        data, tasks = data_builder(cfg)  # checks data.path first: nothing is written before this
        plain_cfg = {**cfg.to_dict(), "run_dir": str(run_dir)}
        # a data set or a user's folder is refused before anything is created; one run per run dir:
        # rank 0 holds its lock to the end (every rank learns if it is refused)
        refused = None
        try:
            if info.is_main:
                held.enter_context(owned_dir(run_dir, purpose="pre-training a run in", **RUN_DIR_OWNER))
            else:
                check_owned_dir(run_dir, **RUN_DIR_OWNER)
        except FolderLocked as err:
            refused = str(err)
        refused = broadcast_object(refused)
        if refused:
            raise FolderLocked(refused)
        # a fresh run finds no checkpoint; a resume, the checkpoint's config equal to this one (allowed changes aside)
        resumed = resume_point(run_dir, latest_checkpoint(run_dir), cfg.resume)
        allowed = [] if resumed is None else check_resume_config(
            read_manifest(resumed).get("config"), plain_cfg, allow=cfg.resume_allow_changes, ignore=RESUME_IGNORED,
            never_allow=RESUME_NEVER_ALLOWED, checkpoint=resumed,
            redo="a fresh run: python recipes/pretrain.py run_dir=<a new dir> (the same overrides)")
        barrier()
        # Accepted: from here on the run dir is this run's.
        if info.is_main:
            run_dir.mkdir(parents=True, exist_ok=True)
            write_run_record(plain_cfg, run_dir, resumed, allowed, overrides)
            held.enter_context(log_file(run_dir))
            log.info("clar_rl pre-training -> %s (%d samples from %s, world size %d, device %s)",
                     run_dir, len(data), cfg.data.path, info.world_size, info.device)
            if filled:
                log.info("%s sizes (set them to override): %s", "GPU" if info.device.type == "cuda" else "CPU",
                         " ".join(f"{k}={v}" for k, v in filled.items()))
            for k, v0, v1 in allowed:
                log.warning("resume_allow_changes: %s changed from %r to %r", k, v0, v1)
        result = _fit(cfg, plain_cfg, run_dir, info, data, tasks, resumed, model_builder)
        if info.is_main:
            write_summary(run_dir, result, extra={"world_size": info.world_size, "device": str(info.device), "config": plain_cfg})
            log.info("done: step %d/%d in %.1f s, final loss %s; checkpoint %s", result.step, result.total_steps,
                     result.wall_time_s, result.last.get("loss"), result.checkpoint)
        barrier()
        return result
    finally:
        held.close()
        cleanup_distributed()


def _fit(cfg: PretrainRunConfig, plain_cfg: dict[str, Any], run_dir: Path, info: Any, data: Any, tasks: list,
         resumed: Path | None, model_builder: ModelBuilder) -> TrainResult:
    """Model, optimizer, schedule and :class:`Trainer` of an accepted run; trains to the end (or a signal)."""
    seed_everything(cfg.seed)  # identical initial weights on every rank
    model = model_builder(cfg, tasks).to(info.device)
    if info.is_main:
        log.info("model: %s, %.2f M parameters", type(model).__name__, sum(p.numel() for p in model.parameters()) / 1e6)
    data = maybe_cache_teacher(cfg, model, data, info.is_main)
    if hasattr(data, "set_group") and hasattr(model, "add_group_indices"):
        # a stream groups each batch in its producer thread, beside the training step
        data.set_group(model.add_group_indices)
    o, c = cfg.optim, cfg.checkpoint
    optimizer = build_optimizer(model, o.lr, o.weight_decay, tuple(o.betas))
    hooks = [rerun_hook(cfg, run_dir)] if cfg.rerun.enabled and info.is_main else []
    from clar_rl.models import encoder_record

    config = getattr(getattr(model, "encoder", None), "config", None)
    manifest_extra = {"encoder": encoder_record(config)} if hasattr(config, "to_dict") else {}
    return Trainer(
        model, optimizer, cosine_with_warmup(optimizer, o.warmup_steps, o.total_steps, o.min_lr_ratio), data, run_dir,
        TrainSteps(o.total_steps, o.batch_size, stop_at_step=o.stop_at_step, seed=cfg.seed, grad_clip=o.grad_clip,
                   rewarmup_steps=o.rewarmup_steps),
        Checkpointing(every=c.every_n_steps, keep_last=c.keep_last, max_shard_bytes=int(c.max_shard_mb * 1_000_000),
                      exclude=tuple(c.exclude_prefixes), config=plain_cfg, manifest_extra=manifest_extra),
        Runtime(device=info.device, bf16=cfg.bf16, compile=cfg.compile, dist=info, log_every=cfg.log_every_n_steps,
                find_unused_parameters=cfg.ddp.find_unused_parameters, progress=cfg.progress),
        Callbacks(prepare_batch=make_prepare_batch(cfg, info.device, model), hooks=hooks,
                  after_optimizer_step=getattr(model, "clamp_parameters_", None)),
    ).fit(resume=resumed is not None)
