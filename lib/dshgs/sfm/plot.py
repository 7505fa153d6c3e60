"""Top-down plot of the recovered trajectory and sparse points, for the report."""
from __future__ import annotations

from pathlib import Path

import numpy as np

MAX_POINTS = 20000  # plotted points (a random, seeded subset beyond that)


def top_down_basis(world_to_camera: list[np.ndarray]) -> np.ndarray:
    """[2,3] rows spanning the ground plane: "up" is minus the mean camera y axis (OpenCV y
    points down), "forward" the mean viewing direction made orthogonal to it."""
    R = np.array([T[:3, :3] for T in world_to_camera])
    up = -R[:, 1, :].mean(axis=0)            # camera y axis in world coords is row 1 of R
    up /= np.linalg.norm(up) + 1e-12
    fwd = R[:, 2, :].mean(axis=0)
    fwd -= up * (fwd @ up)
    if np.linalg.norm(fwd) < 1e-9:           # looking straight down: any horizontal axis
        fwd = np.cross(up, [1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.cross(up, [0.0, 1.0, 0.0])
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, up)
    return np.stack([right, fwd])


def plot_trajectory(path: Path, world_to_camera: list[np.ndarray | None], points: np.ndarray,
                    colors: np.ndarray, title: str) -> None:
    """Write a PNG: points (their colours) and camera centres seen from above, with each
    camera's viewing direction; unregistered frames (None) are counted in the legend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    poses = [T for T in world_to_camera if T is not None]
    fig, ax = plt.subplots(figsize=(6.4, 6.4), dpi=100)
    if poses:
        B = top_down_basis(poses)
        C = np.array([-T[:3, :3].T @ T[:3, 3] for T in poses])
        D = np.array([T[2, :3] for T in poses])
        c2, d2 = C @ B.T, D @ B.T
        lo, hi = c2.min(axis=0), c2.max(axis=0)
        if len(points):
            rng = np.random.default_rng(0)
            sel = rng.choice(len(points), min(len(points), MAX_POINTS), replace=False)
            p2 = points[sel] @ B.T
            # Frame the cameras and the bulk of the points, not far outliers.
            lo = np.minimum(np.percentile(p2, 2, axis=0), lo)
            hi = np.maximum(np.percentile(p2, 98, axis=0), hi)
            ax.scatter(p2[:, 0], p2[:, 1], s=1.5, c=colors[sel] / 255.0, linewidths=0, alpha=0.8)
        extent = float(np.max(hi - lo))
        extent = extent if extent > 1e-9 else 1.0
        centre, half = 0.5 * (lo + hi), 0.5 * extent * 1.1   # square view: equal axes
        ax.set_xlim(centre[0] - half, centre[0] + half)
        ax.set_ylim(centre[1] - half, centre[1] + half)
        arrow = 0.04 * extent
        ax.plot(c2[:, 0], c2[:, 1], "-", color="crimson", lw=1.2, label=f"cameras ({len(poses)})")
        ax.quiver(c2[:, 0], c2[:, 1], d2[:, 0] * arrow, d2[:, 1] * arrow, color="crimson",
                  angles="xy", scale_units="xy", scale=1, width=0.003)
        ax.plot(*c2[0], "o", color="green", label="first frame")
        ax.plot(*c2[-1], "s", color="black", label="last frame")
    missing = len(world_to_camera) - len(poses)
    if missing:
        ax.plot([], [], " ", label=f"{missing} frame(s) not registered")
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("right")
    ax.set_ylabel("forward")
    ax.set_title(title, fontsize=10)
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
