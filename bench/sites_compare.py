"""Side by side, task by task: a table made with sites drawn against one made without (issue 14).

    python bench/sites_compare.py OFF.md|OFF.json ON.md|ON.json [OUT.md]

Reads the per-task rows (``| group | task | best | final | ... |``, as ``recipes/experiments/tables.py``
writes them in ``main_table.md``) of two main tables and prints one table with both, their
difference, and whether the task's goal is marked by a site.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

# MetaWorld tasks whose goal marker is a drawn site (group 0, alpha 1): see docs/BEHAVIOUR_CLONING.md, "Sites".
GOAL_SITE_TASKS = {"reach", "lever-pull", "peg-unplug-side", "dial-turn", "sweep-into", "push-wall",
                   "box-close", "hand-insert", "shelf-place", "pick-place-wall"}


def per_task(path: str, row: str = "clar_frozen") -> dict[str, tuple[str, float, float]]:
    """``{task: (group, best %, final %)}`` of a ``main_table.json`` (its ``row``) or of a main table's
    Markdown with per-task rows ``| group | task | best | final | ...`` (the earlier layout)."""
    if path.endswith(".json"):
        tasks = json.loads(Path(path).read_text())["tasks"]
        return {t["task"]: (t["group"], 100 * t[row]["best"], 100 * t[row]["final"]) for t in tasks}
    rows = {}
    for line in Path(path).read_text().splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) >= 4 and cells[0] in ("easy", "medium", "hard"):
            rows[cells[1]] = (cells[0], float(cells[2]), float(cells[3]))
    if not rows:
        raise ValueError(f"{path}: no per-task rows (| group | task | best | final | ...)")
    return rows


def compare(off_path: str, on_path: str) -> str:
    off, on = per_task(off_path), per_task(on_path)
    lines = ["| group | task | goal site | best off | best on | Δ best | final off | final on | Δ final |",
             "|---|---|---|---|---|---|---|---|---|"]
    sums = {k: [0.0, 0.0, 0.0, 0.0, 0] for k in ("site", "no site", "all")}
    for task, (group, b_off, f_off) in off.items():
        if task not in on:
            continue
        _, b_on, f_on = on[task]
        site = task in GOAL_SITE_TASKS
        lines.append(f"| {group} | {task} | {'yes' if site else 'no'} | {b_off:.0f} | {b_on:.0f} | {b_on - b_off:+.0f} "
                     f"| {f_off:.0f} | {f_on:.0f} | {f_on - f_off:+.0f} |")
        for k in ("site" if site else "no site", "all"):
            s = sums[k]
            s[0] += b_off; s[1] += b_on; s[2] += f_off; s[3] += f_on; s[4] += 1
    for k, (bo, bn, fo, fn, n) in sums.items():
        if n:
            lines.append(f"| mean | {k} ({n} tasks) | | {bo / n:.1f} | {bn / n:.1f} | {(bn - bo) / n:+.1f} "
                         f"| {fo / n:.1f} | {fn / n:.1f} | {(fn - fo) / n:+.1f} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    text = compare(sys.argv[1], sys.argv[2])
    print(text)
    if len(sys.argv) > 3:
        Path(sys.argv[3]).write_text(text)
