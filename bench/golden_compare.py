"""Compare two golden runs of `bench/golden_stages.sh`: every result a user reads must be equal, bit for bit.

    python bench/golden_compare.py OUT_OLD OUT_NEW      # exit 1 and name the file when one differs

The run folders' own paths are replaced by a placeholder and timing fields (`*_s`, `wall_time_s`)
are dropped; everything else (success, losses, probe errors, the pre-training shards' tensors)
must match exactly.
"""

import hashlib
import json
import sys
from pathlib import Path

TIMING = ("_s", "seconds", "created")


def _clean(x, root: str):
    if isinstance(x, dict):
        return {k: _clean(v, root) for k, v in x.items() if not k.endswith(TIMING)}
    if isinstance(x, list):
        return [_clean(v, root) for v in x]
    return x.replace(root, "<out>") if isinstance(x, str) else x


def _csv(path: Path) -> list[list[str]]:
    rows = [line.split(",") for line in path.read_text().splitlines()]
    keep = [i for i, h in enumerate(rows[0]) if not h.endswith(TIMING)]
    return [[r[i] for i in keep] for r in rows]


def _tensors(root: Path) -> list[str]:
    """sha256 of every data file of a pre-training set (manifests hold paths and times)."""
    files = [p for p in root.rglob("*") if p.is_file() and p.suffix != ".json" and p.name != ".lock"]
    return sorted(hashlib.sha256(p.read_bytes()).hexdigest() for p in files)


def main(a: Path, b: Path) -> int:
    bad = []
    for f in ["probe/probe.csv", "bc/history.csv", "bc/results.csv", "pt/losses.csv", "tables/multitask_table.csv"]:
        if _csv(a / f) != _csv(b / f):
            bad.append(f)
    for f in ["probe/probe.json", "bc/results.json", "pt/summary.json", "tables/multitask_table.json"]:
        ja = _clean(json.loads((a / f).read_text()), str(a))
        jb = _clean(json.loads((b / f).read_text()), str(b))
        if ja != jb:
            bad.append(f)
    ta, tb = _tensors(a / "pre"), _tensors(b / "pre")
    if not ta or ta != tb:
        bad.append("pre/ (shard tensors)")
    for f in bad:
        print(f"DIFFERENT  {f}")
    print(f"{'all results equal' if not bad else f'{len(bad)} differ'} ({len(ta)} shard files compared)")
    return 1 if bad else 0


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    sys.exit(main(Path(sys.argv[1]), Path(sys.argv[2])))
