"""Does pre-training pay? A CPU proxy in one call: :func:`run_proxy` (``recipes/experiments/pretrain_proxy.py``):

1. pre-training at CPU scale (unless ``checkpoint`` is given): the disk builder's data set and
   :func:`clar_rl.stages.pretrain.run` with the ``pretrain`` overrides;
2. the linear probe (:mod:`clar_rl.stages.probe`) of the checkpoint, of a random-init encoder of its
   architecture and of the train mean, on held-out episodes of the proxy's demo set;
3. behaviour cloning at CPU scale on the same demos: the frozen checkpoint, the frozen random-init
   encoder (the probe's, written once as a checkpoint) and the ``state`` row (the ceiling).

Everything resumes. The demo set, pre-training data set, random-init rows and state row are made
once under ``out_dir``; a variant's own outputs go to ``out_dir/variants/<name>/``, whose
``variant.json`` fixes what the name stands for (another checkpoint or readout under it is refused).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from clar_rl.core import check_fields, check_int, check_number, keys
from clar_rl.data import PretrainBuildConfig, run_pretrain_build
from clar_rl.data.demos import DemoConfig, check_tasks, collect_demos, load_demo_task
from clar_rl.experiments.tables import interval_text, markdown_table, pooled_success
from clar_rl.models import encoder_record
from clar_rl.policies import check_readout
from clar_rl.stages.bc import BCConfig, EncoderConfig, train_bc
from clar_rl.stages.pretrain import PretrainRunConfig
from clar_rl.stages.probe import POSITION_TARGETS, PROBE_TARGETS, ProbeConfig, pooled_rmse, probe_encoders, run_probe
from clar_rl.storage.checkpoint import latest_checkpoint, save_checkpoint
from clar_rl.storage.manifest import atomic_write_text, read_manifest

#: the behaviour-cloning rows of the proxy, in table order
BC_ROWS = ("pretrained", "random", "state")


def _check_mapping(name: str, value: Any) -> dict[str, Any]:
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise ValueError(f"{name} must be a mapping of fields, got {value!r}")
    return dict(value)


@dataclass
class ProxyConfig:
    """The proxy's settings (``recipes/config/pretrain_proxy.yaml``).

    ``checkpoint``: a CLAR checkpoint to score; ``None``: pre-train one with ``pretrain``
    (:class:`~clar_rl.stages.pretrain.PretrainRunConfig` fields) on a data set built from ``data``
    (``recipes/build_pretrain_data.py`` fields). ``demo``, ``probe``, ``bc``: the fields of the demo
    set, the probe and every BC row; ``rows``: which of :data:`BC_ROWS` run (empty: the probe only).
    ``eval_horizon``: each task's evaluation horizon is this factor times the step its slowest
    expert demo first succeeds at, at most ``bc.eval_steps`` (``None``: ``bc.eval_steps``).
    """

    name: str = "default"
    out_dir: str = "outputs/proxy"
    checkpoint: str | None = None
    readout: str = "head"
    random_seed: int = 0
    tasks: list[str] = field(default_factory=lambda: ["handle-pull", "hand-insert", "assembly"])
    device: str = "cpu"
    demo: dict[str, Any] = field(default_factory=dict)
    data: dict[str, Any] = field(default_factory=dict)
    pretrain: dict[str, Any] = field(default_factory=dict)
    probe: dict[str, Any] = field(default_factory=dict)
    bc: dict[str, Any] = field(default_factory=dict)
    rows: list[str] = field(default_factory=lambda: list(BC_ROWS))
    eval_horizon: float | None = 1.5
    progress: bool = True

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name or "/" in self.name or self.name.startswith("."):
            raise ValueError(f"name must be a plain folder name (the variant's), got {self.name!r}")
        self.tasks = check_tasks(self.tasks)
        check_readout(self.readout)
        self.random_seed = check_int("random_seed", self.random_seed, low=0)
        for name in ("demo", "data", "pretrain", "probe", "bc"):
            setattr(self, name, _check_mapping(name, getattr(self, name)))
        check_fields("probe", self.probe, ["num_val", "num_test", "frame_stride", "alphas", "feature_batch"], "proxy")
        for k in ("tasks", "demos", "run_dir", "encoder", "resume"):
            if k in self.bc:
                raise ValueError(f"bc.{k} is set by the proxy (tasks, demos, run dirs, encoders of each row); drop it")
        if "eval_task_steps" in self.bc and self.eval_horizon is not None:
            raise ValueError("bc.eval_task_steps is set by the proxy from eval_horizon; drop it or pass eval_horizon=null")
        check_number("eval_horizon", self.eval_horizon, low=1.0, none="bc.eval_steps")  # x the slowest first success
        bad = sorted(set(self.rows) - set(BC_ROWS))
        if bad or isinstance(self.rows, str):
            raise ValueError(f"rows must be a list of {list(BC_ROWS)} (empty: the probe only), got {self.rows!r}")
        if self.checkpoint is not None:
            if not Path(self.checkpoint).exists():
                raise FileNotFoundError(f"checkpoint: no CLAR checkpoint at {self.checkpoint!r} (a step dir or run dir)")
            if self.pretrain or self.data:
                raise ValueError("checkpoint is given, so nothing is pre-trained: drop the pretrain / data overrides "
                                 f"(got pretrain={self.pretrain}, data={self.data})")
        # every sub-config is checked now, before anything is written
        self.demo_config()
        self.bc_config("state", None)
        if self.checkpoint is None:
            self.build_config()
            self.pretrain_config()

    # -- the sub-configs ------------------------------------------------------------------------
    @property
    def root(self) -> Path:
        return Path(self.out_dir)

    @property
    def variant_dir(self) -> Path:
        return self.root / "variants" / self.name

    def demo_config(self):
        d = {"device": self.device, "backend": "cpu", **self.demo}
        return DemoConfig(tasks=list(self.tasks), out_dir=str(self.root / "demos"), **d)

    def build_config(self):
        d = {"out_dir": str(self.root / "pretrain_data"), "device": self.device, "backend": "cpu",
             "num_threads": None, "progress": self.progress, **self.data}
        return PretrainBuildConfig.from_dict(d)

    def pretrain_config(self):
        d = json.loads(json.dumps(self.pretrain))  # a deep copy
        for k in ("run_dir", "resume", "device"):
            if k in d:
                raise ValueError(f"pretrain.{k} is set by the proxy; drop it")
        data = d.setdefault("data", {})
        if data.get("source", "disk") != "disk" or data.get("path") is not None:
            raise ValueError("pretrain.data: the proxy pre-trains on its own disk data set (data.source=disk, "
                             f"data.path set by the proxy); got {data}")
        data["path"] = self.build_config().out_dir
        d.update(run_dir=str(self.variant_dir / "pretrain"), device=self.device, progress=self.progress)
        return PretrainRunConfig.from_dict(d)

    def bc_config(self, row: str, checkpoint: str | None, horizons: dict[str, int] | None = None):
        if row == "state":
            enc, run_dir = EncoderConfig(kind="state", checkpoint=None), self.root / "bc" / "state"
        else:
            enc = EncoderConfig(kind="clar", checkpoint=checkpoint, readout=self.readout)
            # random: shared by every variant of the same architecture, readout and seed
            run_dir = self.variant_dir / "bc" if row == "pretrained" else self.root / "bc" / Path(checkpoint).name / self.readout
        d = {"device": self.device, "render_device": self.device, "backend": "cpu", "progress": self.progress,
             "rerun_episodes": 0, **self.bc}
        if horizons:
            d["eval_task_steps"] = dict(horizons)
        return BCConfig(tasks=list(self.tasks), demos=str(self.root / "demos"), encoder=enc, resume="auto",
                        run_dir=str(run_dir), **d)

    def identity(self) -> dict[str, Any]:
        """What a variant's name stands for (``variant.json``)."""
        return {"checkpoint": self.checkpoint, "readout": self.readout, "random_seed": self.random_seed,
                "tasks": list(self.tasks), "pretrain": self.pretrain, "data": self.data}

    def expert_steps(self) -> dict[str, dict[str, int]]:
        """Per task, over the BC episodes of the demo set: the first-success step of the fastest,
        median and slowest expert demo (-1 where a demo never succeeds)."""
        b = self.bc_config("state", None)
        out = {}
        for task in self.tasks:
            s = load_demo_task(str(self.root / "demos"), task, num_episodes=b.num_train + b.num_val).data.get(keys.SUCCESS)
            s = s.reshape(s.shape[0], -1).bool()
            first = torch.where(s.any(1), s.float().argmax(1), torch.full((s.shape[0],), -1))
            ok = first[first >= 0]
            out[task] = {"min": int(ok.min()) if len(ok) else -1, "median": int(ok.median()) if len(ok) else -1,
                         "max": int(ok.max()) if len(ok) else -1, "never": int((first < 0).sum())}
        return out

    def horizons(self, expert: dict[str, dict[str, int]]) -> dict[str, int] | None:
        """``bc.eval_task_steps`` from ``eval_horizon`` and :meth:`expert_steps` (step indices are
        0-based: a first success at index i took i + 1 steps)."""
        if self.eval_horizon is None:
            return None
        cap = self.bc_config("state", None).eval_steps or int(self.demo_config().steps)
        return {t: cap if e["max"] < 0 or e["never"] else min(cap, math.ceil(self.eval_horizon * (e["max"] + 1)))
                for t, e in expert.items()}


# -- the random-init encoder, as a checkpoint
def write_random_init(checkpoint: str, seed: int, root: str | Path) -> Path:
    """The probe's random-init encoder of ``checkpoint``'s architecture (:func:`probe_encoders`, ``seed``),
    written once as a checkpoint root ``root/random_<config digest>_seed<seed>/`` (returned), so that
    behaviour cloning loads exactly the weights the probe scored."""
    random = probe_encoders(checkpoint, seed)["random"].encoder
    digest = hashlib.sha256(json.dumps(random.config.to_dict(), sort_keys=True).encode()).hexdigest()[:12]
    out = Path(root) / f"random_{digest}_seed{seed}"
    if latest_checkpoint(out) is not None:
        return out
    # state keys "encoder.*", as a pre-training checkpoint has them
    save_checkpoint(out, model=torch.nn.ModuleDict({"encoder": random}), step=0, seed=seed,
                    config={"random_init": {"seed": seed, "architecture_of": str(checkpoint)}},
                    manifest_extra={"encoder": encoder_record(random.config)})
    return out


# -- the stages
def _pretrain(cfg: ProxyConfig, timings: dict[str, float]) -> str:
    """Build the data set (resumed) and pre-train (resumed); returns the latest checkpoint."""
    from clar_rl.stages.pretrain._run import run as run_pretrain  # looked up now (tests replace it)

    with _timed(timings, "pretrain_data"):
        run_pretrain_build(cfg.build_config())
    pcfg = cfg.pretrain_config()
    run_dir = Path(pcfg.run_dir)
    last = latest_checkpoint(run_dir)
    total = pcfg.with_device_sizes(torch.device(cfg.device))[0].optim
    target = total.stop_at_step or total.total_steps
    if last is None or read_manifest(last)["counts"]["step"] < target:
        with _timed(timings, "pretrain"):
            result = run_pretrain(dataclasses.replace(pcfg, resume=last is not None))
        if result.interrupted:
            raise KeyboardInterrupt(f"pre-training was interrupted at step {result.step} ({run_dir}); rerun to resume")
        last = latest_checkpoint(run_dir)
    return str(last)


@contextmanager
def _timed(timings: dict[str, float], stage: str):
    """``timings[stage_s]``: wall clock; ``timings[stage_cpu_s]``: this process's CPU time (which a busy
    machine inflates far less)."""
    t, c = time.perf_counter(), time.process_time()
    try:
        yield
    finally:
        timings[f"{stage}_s"], timings[f"{stage}_cpu_s"] = time.perf_counter() - t, time.process_time() - c


def bc_rows_summary(results: dict[str, Any], tasks: list[str]) -> dict[str, Any]:
    """Per task and pooled over the tasks: best / final success with 95 % Wilson intervals."""
    out: dict[str, Any] = {"tasks": {}}
    for t in tasks:
        r = results["tasks"][t]
        out["tasks"][t] = {k: r[k] for k in ("best_success", "best_ci95", "final_success", "final_ci95", "episodes")}
    for which in ("best", "final"):
        m, s, n = pooled_success([results], tasks, which)
        out[which] = {"success": m, "successes": s, "rollouts": n, "ci": interval_text(s, n)}
    return out


def run_proxy(cfg: ProxyConfig) -> dict[str, Any]:
    """Pre-train (unless ``cfg.checkpoint``), probe and behaviour-clone; writes ``proxy.md`` / ``proxy.json``
    under the variant's folder and returns ``{"table", "probe", "bc", "timings", ...}``."""
    t0, c0 = time.perf_counter(), time.process_time()
    timings: dict[str, float] = {}
    vdir = cfg.variant_dir
    record = vdir / "variant.json"
    if record.exists():
        stored = json.loads(record.read_text())
        diff = sorted(k for k in set(stored) | set(cfg.identity()) if stored.get(k) != cfg.identity().get(k))
        if diff:
            raise ValueError(f"variant {cfg.name!r} ({vdir}) was made with other {', '.join(diff)}: "
                             + "; ".join(f"{k}: {stored.get(k)!r} there, {cfg.identity().get(k)!r} now" for k in diff)
                             + ". Choose another name")
    else:
        atomic_write_text(record, json.dumps(cfg.identity(), indent=1))

    checkpoint = cfg.checkpoint or _pretrain(cfg, timings)
    with _timed(timings, "demos"):
        collect_demos(cfg.demo_config(), progress=cfg.progress)

    probe_cfg = ProbeConfig(tasks=list(cfg.tasks), demos=str(cfg.root / "demos"), checkpoint=checkpoint,
                            random_seed=cfg.random_seed, readout=cfg.readout, device=cfg.device,
                            out_dir=str(vdir / "probe"), progress=cfg.progress, **cfg.probe)
    with _timed(timings, "probe"):
        probe = run_probe(probe_cfg)

    random_ckpt = str(write_random_init(checkpoint, cfg.random_seed, cfg.root / "random_init")) if "random" in cfg.rows else None
    expert = cfg.expert_steps()
    horizons = cfg.horizons(expert)
    bc: dict[str, Any] = {}
    for row in BC_ROWS:
        if row not in cfg.rows:
            continue
        ck = {"pretrained": checkpoint, "random": random_ckpt, "state": None}[row]
        with _timed(timings, f"bc_{row}"):
            res = train_bc(cfg.bc_config(row, ck, horizons))
        bc[row] = bc_rows_summary(res, list(cfg.tasks))
        bc[row]["timings"] = {k: float(v) for k, v in (res.get("timings") or {}).items()}
    timings["total_s"], timings["total_cpu_s"] = time.perf_counter() - t0, time.process_time() - c0
    out = {"name": cfg.name, "checkpoint": checkpoint, "random_checkpoint": random_ckpt, "readout": cfg.readout,
           "probe": probe["results"], "bc": bc, "timings": timings, "config": dataclasses.asdict(cfg),
           "expert_steps": expert, "eval_task_steps": horizons}
    out["table"] = proxy_table(out, list(cfg.tasks))
    atomic_write_text(vdir / "proxy.json", json.dumps({k: v for k, v in out.items() if k != "table"}, indent=1, default=str))
    atomic_write_text(vdir / "proxy.md", out["table"])
    return out


# -- the table
def _pct(x: float) -> str:
    return f"{100 * x:.0f}"


def proxy_table(out: dict[str, Any], tasks: list[str]) -> str:
    """One Markdown table: per row the pooled probe errors and the BC success per task and pooled."""
    probe, bc = out["probe"], out["bc"]
    targets = [t for t in PROBE_TARGETS if any(t in r["checkpoint"]["mse"] for r in probe.values())]
    head = ["row", *[f"{t} {'cm' if t in POSITION_TARGETS else 'deg'}" for t in targets],
            *[f"{t} best / final %" for t in tasks], "mean best % (95 % CI)", "mean final % (95 % CI)"]
    rows = []
    names = {"pretrained": "pre-trained (frozen)", "random": "random init (frozen)", "mean": "train mean", "state": "state (ceiling)"}
    for row, probe_row in (("pretrained", "checkpoint"), ("random", "random"), ("mean", "mean"), ("state", None)):
        b = bc.get(row)
        rows.append([names[row], *("-" if probe_row is None else  # positions in cm, angles in degrees
                                   f"{(100 if t in POSITION_TARGETS else 1) * pooled_rmse(probe, probe_row, t):.2f}" for t in targets),
                     *(f"{_pct(b['tasks'][t]['best_success'])} / {_pct(b['tasks'][t]['final_success'])}" if b else "-" for t in tasks),
                     *(f"{100 * b[w]['success']:.1f} ({b[w]['ci']})" if b else "-" for w in ("best", "final"))])
    ratios = {t: pooled_rmse(probe, "checkpoint", t) / rnd if (rnd := pooled_rmse(probe, "random", t)) > 0 else float("nan")
              for t in targets}
    notes = [f"Variant `{out['name']}`: checkpoint `{out['checkpoint']}`, readout `{out['readout']}`; random init: "
             f"the same architecture, seed {out['config']['random_seed']}"
             + (f" (`{out['random_checkpoint']}`)." if out["random_checkpoint"] else "."),
             "Probe: RMS error on held-out episodes, pooled over the tasks (ridge probe of frozen features); ratio "
             "pre-trained / random: " + ", ".join(f"{t} {r:.2f}" for t, r in ratios.items()) + " (target <= 0.5 for object and goal)."]
    if "pretrained" in bc and "random" in bc:
        p, r = bc["pretrained"], bc["random"]
        for which in ("best", "final"):
            gap = 100 * (p[which]["success"] - r[which]["success"])
            notes.append(f"BC {which}: pre-trained - random = {gap:+.1f} points (target >= +15 with intervals apart: "
                         f"{p[which]['ci']} vs {r[which]['ci']}).")
    if bc:
        b = out["config"]["bc"]
        notes.append("BC: " + ", ".join(f"{k} {b[k]}" for k in ("num_train", "num_val", "epochs", "eval_episodes", "frame_stride",
                                                                 "frames_after_success") if k in b)
                     + "; expert demos' first success (step index, min / median / max): "
                     + ", ".join(f"{t} {e['min']} / {e['median']} / {e['max']}" for t, e in out.get("expert_steps", {}).items())
                     + ("; evaluation horizon per task: " + ", ".join(f"{t} {h}" for t, h in out["eval_task_steps"].items())
                        if out.get("eval_task_steps") else "") + ".")
        notes.append("BC stage seconds (this call; a row read back from its run shows its recorded run): " + "; ".join(
            f"{r}: " + ", ".join(f"{k} {v:.0f}" for k, v in bc[r].get("timings", {}).items() if k in ("features_s", "train_s", "eval_s", "total_s"))
            for r in bc))
    notes.append("Seconds (`_s` wall clock, `_cpu_s` this process's CPU time): " + ", ".join(f"{k} {v:.0f}" for k, v in out["timings"].items()))
    return "\n".join(markdown_table(head, rows)) + "\n\n" + "\n".join(notes) + "\n"
