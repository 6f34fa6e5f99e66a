"""Export the text teacher's features of every task description and instruction to a file that
machines without the teacher's weights read (``teacher.text=precomputed``, ``bc.text_features``).

    python recipes/export_text_features.py                       # MiniLM -> assets/minilm_task_descriptions.pt
    python recipes/export_text_features.py out=/tmp/t.pt

Texts already in ``out`` keep their rows bit for bit when the teacher gives the same features
again; a teacher that no longer reproduces them is an error (the file would silently change what
earlier runs were trained on).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from clar_rl.envs import ALL_TASKS, TASK_DESCRIPTIONS, task_instructions
from clar_rl.models.teachers import build_text_teacher, export_text_features


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out", nargs="?", default="out=assets/minilm_task_descriptions.pt")
    out = Path(ap.parse_args().out.removeprefix("out="))
    texts = [t for task in ALL_TASKS for t in TASK_DESCRIPTIONS[task]]
    texts += [t for task in ALL_TASKS for t in task_instructions(task) if t not in texts]
    teacher = build_text_teacher("minilm")
    if out.exists():
        old = torch.load(out, map_location="cpu", weights_only=True)
        again = teacher.encode(old["texts"]).float().cpu()
        if not torch.allclose(again, old["features"].float(), atol=1e-6):
            raise RuntimeError(f"{out}: this teacher no longer reproduces the stored features "
                               f"(max difference {(again - old['features']).abs().max():.2e}); write to another file")
        texts = list(old["texts"]) + [t for t in texts if t not in old["texts"]]
    export_text_features(teacher, texts, out)
    print(f"{out}: {len(texts)} texts")


if __name__ == "__main__":
    main()
