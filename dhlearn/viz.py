"""Pictures of the arm (matplotlib, Agg): a 3D stick figure from the DH frames."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

__all__ = ["draw_arm", "plot_poses"]


def draw_arm(ax, frames: np.ndarray, T_tool: np.ndarray | None = None, color: str = "C0", label: str | None = None,
             axis_len: float = 0.05) -> None:
    """Draw one configuration on a 3D axes.

    Args:
        ax: a matplotlib 3D axes.
        frames: (n+1, 4, 4) DH frames 0..n in the base frame (m).
        T_tool: (4, 4) tool pose; its axes are drawn (x red, y green, z blue).
    """
    pts = frames[:, :3, 3]
    if T_tool is not None:
        pts = np.vstack([pts, T_tool[:3, 3]])
    ax.plot(pts[:, 0], pts[:, 1], pts[:, 2], "-o", color=color, lw=3, ms=4, label=label)
    if T_tool is not None:
        for k, c in enumerate("rgb"):
            a = T_tool[:3, 3] + axis_len * T_tool[:3, k]
            ax.plot(*zip(T_tool[:3, 3], a), color=c, lw=1.5)


def plot_poses(frames: np.ndarray, T_tools: np.ndarray, labels: Sequence[str], path: str | Path, title: str,
               reach: float, extra=None) -> Path:
    """Save a PNG of several configurations side by side in one 3D view.

    Args:
        frames: (k, n+1, 4, 4) DH frames of k configurations.
        T_tools: (k, 4, 4) tool poses.
        labels: k legend entries.
        reach: half-width of the plotted cube (m).
        extra: optional callable ``extra(ax)`` drawing more (goals, paths).
    """
    # lazy: plotting (matplotlib)
    import matplotlib

    matplotlib.use("Agg")
    # lazy: plotting (matplotlib)
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(7, 6), dpi=110)
    ax = fig.add_subplot(projection="3d")
    for i, (f, T, lab) in enumerate(zip(frames, T_tools, labels)):
        draw_arm(ax, f, T, color=f"C{i}", label=lab)
    if extra is not None:
        extra(ax)
    ax.plot([0, 0], [0, 0], [-reach, 0], color="0.4", lw=6, alpha=0.5)  # pedestal below the shoulder
    ax.set_xlim(-reach, reach)
    ax.set_ylim(-reach, reach)
    ax.set_zlim(-reach, reach)
    ax.set_box_aspect((1, 1, 1))
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")
    ax.set_title(title)
    ax.legend(loc="upper left", fontsize=8)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path
