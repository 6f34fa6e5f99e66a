"""The probe of every CLAR readout (and per-cloud normalisation) of a checkpoint, each frame encoded once.

    python recipes/experiments/probe_readouts.py CHECKPOINT [--demos outputs/proxy/demos] [--normalize none lift3d]

The proxy's probe (clar_rl.stages.probe: ridge probe of frozen features on held-out episodes, hand / object /
goal xyz and the object's orientation) for the readouts of clar_rl.policies.CLAR_READOUTS at once: the
final tokens of every demo frame (every ``--stride``-th) are computed once per encoder (the checkpoint
and a random-init encoder of its architecture, seed 0, the proxy's) and normalisation, and every
readout is read from them. Ratios are against the random-init encoder read the same way. Results are
written to ``--out`` (default outputs/proxy/readout_screen/<name>.json / .md); the random-init rows are
cached there per architecture, so screening another checkpoint of the same architecture encodes only it.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from clar_rl.core import keys
from clar_rl.data.demos import load_demo_task
from clar_rl.policies import CLAR_READOUTS, CLARFeature, clar_readout
from clar_rl.stages.probe import POSITION_TARGETS, PROBE_TARGETS, linear_probe, pooled_rmse, probe_encoders, probe_targets


@torch.no_grad()
def readout_features(feature: CLARFeature, points: torch.Tensor, batch: int = 128) -> dict[str, torch.Tensor]:
    """``points (M, N, 3)`` -> ``{readout: (M, F)}`` for every readout, the tokens computed once."""
    enc = feature.encoder.eval()
    out: dict[str, list[torch.Tensor]] = {r: [] for r in CLAR_READOUTS}
    for i in range(0, points.shape[0], batch):
        patches, net_centers = feature.prepare(points[i:i + batch, :, :3].float())
        tokens = enc.encode(enc.embed(patches), net_centers)
        for r in CLAR_READOUTS:
            out[r].append(clar_readout(enc, tokens, net_centers, r).float())
    return {r: torch.cat(v) for r, v in out.items()}


def screen(checkpoint: str, demos: str, tasks: list[str], normalize: list[str], stride: int, num_val: int,
           num_test: int, out_dir: Path, name: str) -> dict:
    from clar_rl.stages.bc import encoder_digest

    encoders = probe_encoders(checkpoint, seed=0)
    random_key = encoder_digest(encoders["random"])[:12]
    results: dict = {}  # (normalize, readout) -> {task: {"checkpoint", "random", "mean"}}
    timings: dict[str, float] = {}
    for norm in normalize:
        cache = out_dir / f"random_{random_key}_{norm}_stride{stride}.json"
        cached = json.loads(cache.read_text()) if cache.exists() else None
        per: dict[str, dict] = {r: {} for r in CLAR_READOUTS}
        for task in tasks:
            d = load_demo_task(demos, task).data[:, ::stride].reshape(-1)
            targets, episode = probe_targets(d.get(keys.STATE)), d.get("episode")
            pts = d.get(keys.POINT_CLOUD)
            rows = {"checkpoint": encoders["checkpoint"]} if cached else dict(encoders)
            feats = {}
            for row, enc in rows.items():
                t = time.perf_counter()
                feats[row] = readout_features(CLARFeature(enc.encoder, normalize=norm), pts)
                timings[f"{norm}_{row}_{task}_s"] = time.perf_counter() - t
            mean = linear_probe(None, targets, episode, num_val=num_val, num_test=num_test)
            for r in CLAR_READOUTS:
                per[r][task] = {"mean": mean, "checkpoint": linear_probe(feats["checkpoint"][r], targets, episode,
                                                                           num_val=num_val, num_test=num_test)}
                per[r][task]["random"] = (cached[r][task] if cached else
                                          linear_probe(feats["random"][r], targets, episode, num_val=num_val, num_test=num_test))
        if not cached:
            cache.parent.mkdir(parents=True, exist_ok=True)
            cache.write_text(json.dumps({r: {t: v["random"] for t, v in per[r].items()} for r in CLAR_READOUTS}))
        for r in CLAR_READOUTS:
            results[f"{norm}/{r}"] = per[r]
    return {"checkpoint": checkpoint, "results": results, "timings": timings}


def table(res: dict) -> str:
    targets = [t for t in PROBE_TARGETS if t != "object_rot"] + ["object_rot"]
    head = ["normalize / readout", *[f"{t} ckpt / random" for t in targets], *[f"ratio {t}" for t in targets]]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for key, per in res["results"].items():
        cells, ratios = [key], []
        for t in targets:
            c, r = pooled_rmse(per, "checkpoint", t), pooled_rmse(per, "random", t)
            k = 100 if t in POSITION_TARGETS else 1
            cells.append(f"{k * c:.2f} / {k * r:.2f}")
            ratios.append(f"{c / r:.2f}" if r > 0 else "-")
        lines.append("| " + " | ".join(cells + ratios) + " |")
    return (f"Probe of `{res['checkpoint']}` per readout (pooled RMS over the tasks: cm; object_rot degrees; "
            "ratio = checkpoint / random init read the same way)\n\n" + "\n".join(lines) + "\n")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("checkpoint")
    p.add_argument("--name", default=None)
    p.add_argument("--demos", default="outputs/proxy/demos")
    p.add_argument("--tasks", nargs="+", default=["handle-pull", "hand-insert", "assembly"])
    p.add_argument("--normalize", nargs="+", default=["none"])
    p.add_argument("--stride", type=int, default=4)
    p.add_argument("--num-val", type=int, default=4)
    p.add_argument("--num-test", type=int, default=6)
    p.add_argument("--out", default="outputs/proxy/readout_screen")
    a = p.parse_args()
    name = a.name or Path(a.checkpoint).parent.parent.name + "_" + Path(a.checkpoint).name
    out = Path(a.out)
    t = time.perf_counter()
    res = screen(a.checkpoint, a.demos, a.tasks, a.normalize, a.stride, a.num_val, a.num_test, out, name)
    res["total_s"] = time.perf_counter() - t
    md = table(res) + f"\nseconds: total {res['total_s']:.0f}\n"
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{name}.json").write_text(json.dumps(res, indent=1, default=str))
    (out / f"{name}.md").write_text(md)
    print(md)


if __name__ == "__main__":
    main()
