"""The per-step loss log of a training run: :class:`LossHistory` (a CSV truncated on resume and a
PNG of the curves).
"""

from __future__ import annotations

import csv
import itertools
import math
import os
from pathlib import Path
from typing import Any, Iterable, Mapping

from clar_rl.storage.manifest import atomic_file


class LossHistory:
    """Per-step scalar log in ``path`` (CSV, ``step`` first), appended and flushed at every :meth:`extend`.
    A new key rewrites the file with the extended header. Floats are written with ``repr``: values
    read back are bit-identical to those logged."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self._fields: list[str] | None = None
        if self.path.exists():
            with open(self.path, newline="") as f:
                header = next(csv.reader(f), None)
            self._fields = header or None

    @property
    def fields(self) -> list[str]:
        return list(self._fields or [])

    def read(self) -> list[dict[str, float]]:
        """All rows as ``{column: float}`` (``step`` as int; empty cells omitted)."""
        if not self.path.exists():
            return []
        with open(self.path, newline="") as f:
            return [{k: int(v) if k == "step" else float(v) for k, v in row.items() if v not in (None, "")}
                    for row in csv.DictReader(f)]

    def _write_all(self, fields: list[str], rows: list[Mapping[str, Any]]) -> None:
        with atomic_file(self.path) as tmp, open(tmp, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(fields)
            for r in rows:
                w.writerow([_fmt(r.get(k)) for k in fields])
        self._fields = fields

    def extend(self, rows: Iterable[Mapping[str, Any]]) -> None:
        rows = list(rows)
        if not rows:
            return
        keys = list(dict.fromkeys(k for r in rows for k in r if k != "step"))
        if self._fields is None:
            self._write_all(["step", *keys], [])
        elif any(k not in self._fields for k in keys):
            self._write_all(self.fields + [k for k in keys if k not in self._fields], self.read())
        with open(self.path, "a", newline="") as f:
            w = csv.writer(f)
            for r in rows:
                w.writerow([_fmt(r.get(k)) for k in self._fields])
            f.flush()

    def append(self, step: int, values: Mapping[str, Any]) -> None:
        self.extend([{"step": int(step), **values}])

    def truncate(self, max_step: int) -> int:
        """Drop rows with ``step > max_step`` (rows a crashed run logged after its last
        checkpoint). Returns the number of rows kept."""
        if not self.path.exists():
            return 0
        rows = [r for r in self.read() if r["step"] <= max_step]
        self._write_all(self.fields or ["step"], rows)
        return len(rows)

    def reset(self) -> None:
        self.path.unlink(missing_ok=True)
        self._fields = None

    def plot(self, png_path: str | os.PathLike, smoothing: float = 0.9, title: str | None = None) -> Path | None:
        """One panel per column (raw values faint, exponential moving average solid); written with
        matplotlib's Agg canvas directly, so no GUI backend or global pyplot state is touched."""
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        rows = self.read()
        cols = [c for c in self.fields if c != "step"]
        if not rows or not cols:
            return None
        ncols = min(3, len(cols))
        nrows = math.ceil(len(cols) / ncols)
        # A fixed layout: constrained/tight layout costs several extra draws, i.e. seconds per plot
        # on a busy CPU, and the plot is redrawn at every checkpoint.
        fig = Figure(figsize=(4.5 * ncols, 3.0 * nrows))
        fig.subplots_adjust(left=0.08, right=0.98, bottom=0.25 / nrows, top=1 - 0.3 / nrows, wspace=0.3, hspace=0.55)
        FigureCanvasAgg(fig)
        for i, col in enumerate(cols):
            ax = fig.add_subplot(nrows, ncols, i + 1)
            pts = [(r["step"], r[col]) for r in rows if col in r and math.isfinite(r[col])]
            if not pts:
                ax.set_title(col)
                continue
            xs, ys = zip(*pts)
            smooth = list(itertools.accumulate(ys, lambda e, y: smoothing * e + (1 - smoothing) * y, initial=ys[0]))[1:]
            ax.plot(xs, ys, lw=0.7, alpha=0.35, color="C0")
            ax.plot(xs, smooth, lw=1.5, color="C0")
            ax.set_title(col)
            ax.set_xlabel("step")
            ax.grid(alpha=0.3)
        if title:
            fig.suptitle(title)
        with atomic_file(png_path) as tmp:
            fig.savefig(tmp, dpi=100, format="png")
        return Path(png_path)


def _fmt(v: Any) -> str:
    return "" if v is None else repr(v) if isinstance(v, float) else str(v)
