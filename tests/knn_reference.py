"""The float64 k-nearest-neighbour reference the kNN tests compare against."""
from __future__ import annotations

import numpy as np


def brute_force(p: np.ndarray, k: int = 3) -> np.ndarray:
    """sqrt(mean of the k smallest squared distances to the other points), float64, by
    explicit differences (no |a|^2 + |b|^2 - 2ab cancellation)."""
    n = len(p)
    if n <= 1:
        return np.ones(n)
    k = min(k, n - 1)
    d2 = ((p[:, None, :] - p[None, :, :]) ** 2).sum(-1)
    np.fill_diagonal(d2, np.inf)
    return np.sqrt(np.maximum(np.sort(d2, 1)[:, :k].mean(1), 1e-7))
