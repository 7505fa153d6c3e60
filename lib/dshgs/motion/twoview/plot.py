"""densities.png: every instance's density and ratio against the thresholds (for the report)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

_COLORS = {"dynamic": "tab:red", "static": "tab:blue", "undecided": "tab:gray"}


def plot_densities(scores: list[dict], params, path: Path) -> None:
    """Two panels, one dot per instance (x = instance id): density_rel vs tau_density (log y)
    and ratio vs tau_ratio; colour = verdict."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6), dpi=100)
    for ax, key, tau, log in ((axes[0], "density_rel", params.tau_density, True),
                              (axes[1], "ratio", params.tau_ratio, False)):
        for verdict, c in _COLORS.items():
            pts = [(s["id"], s[key]) for s in scores
                   if s["verdict"] == verdict and np.isfinite(s[key])]
            if pts:
                x, y = zip(*pts)
                y = np.maximum(np.asarray(y), 1e-3) if log else y
                ax.scatter(x, y, s=14, c=c, label=f"{verdict} ({len(pts)})")
        ax.axhline(tau, color="k", ls="--", lw=1, label=f"tau = {tau}")
        if log:
            ax.set_yscale("log")
        ax.set_xlabel("instance id")
        ax.set_ylabel(key + (" (consistent matches / px, / frame's)" if log else
                             " (consistent / all inside)"))
        used = " (criterion)" if params.criterion in (key.split("_")[0], "both") else ""
        ax.set_title(f"{key}{used}")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(str(path))
    plt.close(fig)
