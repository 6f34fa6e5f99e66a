"""Pictures of clouds and curves (matplotlib, Agg: no display needed)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch


def save_cloud_png(cloud: torch.Tensor | np.ndarray, path: str | Path, *, title: str = "", elev: float = 25, azim: float = -60) -> Path:
    """Scatter one ``(N, 3|6)`` world-frame cloud (rgb-coloured when it has 6 channels) to a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    c = cloud.detach().cpu().numpy() if isinstance(cloud, torch.Tensor) else np.asarray(cloud)
    if c.shape[-1] >= 6:
        color = np.clip(c[:, 3:6], 0, 1)
    else:
        color = c[:, 2]
    fig = plt.figure(figsize=(6, 6))
    ax = fig.add_subplot(projection="3d")
    ax.scatter(c[:, 0], c[:, 1], c[:, 2], c=color, s=3, cmap=None if c.shape[-1] >= 6 else "viridis")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    span = (c[:, :3].max(0) - c[:, :3].min(0)).max() / 2
    mid = (c[:, :3].max(0) + c[:, :3].min(0)) / 2
    for set_lim, m in zip((ax.set_xlim, ax.set_ylim, ax.set_zlim), mid):
        set_lim(m - span, m + span)
    ax.view_init(elev=elev, azim=azim)
    ax.set_title(title)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return path
