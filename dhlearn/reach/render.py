"""``rgb_array`` rendering of a DH arm as a 3D stick figure (matplotlib, Agg canvas, no display)."""

from __future__ import annotations

import numpy as np
import torch

from dhlearn.config import reach_bound
from dhlearn.robot import Robot

__all__ = ["render_arm"]


def render_arm(robot: Robot, q: torch.Tensor, goal: torch.Tensor | None = None, size: int = 320) -> np.ndarray:
    """Draw the arm at ``q`` (n,) rad and the goal (3,) m: -> (size, size, 3) uint8 RGB.

    Links join the DH frame origins (base to last frame) and the tool point; the goal is a red
    dot. The axes span the arm's reach, so frames of one episode line up.
    """
    # lazy: plotting (matplotlib), only when a frame is rendered
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    with torch.no_grad():
        T, frames = robot.fk(q.reshape(1, -1), all_frames=True)  # type: ignore[misc]
    pts = torch.cat([frames[0, :, :3, 3], T[0, :3, 3].reshape(1, 3)]).double().numpy()
    reach = reach_bound(robot.config)
    dpi = 80
    fig = Figure(figsize=(size / dpi, size / dpi), dpi=dpi)
    canvas = FigureCanvasAgg(fig)
    ax = fig.add_subplot(projection="3d")
    ax.plot(pts[:, 0], pts[:, 1], pts[:, 2], "-o", color="tab:blue", lw=3, ms=4)
    ax.scatter([0], [0], [0], color="k", s=30, marker="s")
    if goal is not None:
        g = goal.double().numpy().reshape(3)
        ax.scatter([g[0]], [g[1]], [g[2]], color="tab:red", s=40)
    for set_lim in (ax.set_xlim, ax.set_ylim, ax.set_zlim):
        set_lim(-reach, reach)
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.set_zlabel("z")
    ax.set_title(robot.name, fontsize=9)
    canvas.draw()
    img = np.asarray(canvas.buffer_rgba())[..., :3].copy()
    return img
