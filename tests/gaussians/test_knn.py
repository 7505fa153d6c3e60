"""knn_mean_distance (k-d tree) against the exact float64 all-pairs definition."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from dshgs.errors import DshgsError
from dshgs.gaussians.model import knn_mean_distance
from knn_reference import brute_force


def check(p: np.ndarray, k: int = 3, dtype=torch.float64):
    got = knn_mean_distance(torch.from_numpy(p).to(dtype), k=k)
    assert got.dtype == dtype and got.shape == (len(p),)
    want = brute_force(p.astype(np.float64) if dtype == torch.float64
                       else p.astype(np.float32).astype(np.float64), k)
    rtol = 1e-12 if dtype == torch.float64 else 1e-6
    np.testing.assert_allclose(got.double().numpy(), want, rtol=rtol, atol=0)


@pytest.mark.parametrize("seed", [0, 1])
def test_random_clouds(seed):
    rng = np.random.default_rng(seed)
    check(rng.normal(size=(1500, 3)) * [5.0, 1.0, 0.01])            # anisotropic
    check(rng.uniform(-1, 1, (800, 3)), dtype=torch.float32)        # the dtype of the init
    check(rng.normal(size=(300, 3)), k=7)


def test_duplicates_collinear_and_tiny_inputs():
    rng = np.random.default_rng(3)
    base = rng.normal(size=(50, 3))
    check(np.concatenate([base, base, base[:10]]))   # every point has a duplicate (0 distance)
    check(np.zeros((6, 3)))                          # all one point: the 1e-7 floor -> sqrt
    line = np.linspace(0, 1, 200)[:, None] * [1.0, 2.0, -3.0]
    check(line)                                      # collinear, equal spacing (ties)
    check(np.concatenate([line, rng.permutation(line)]))
    for n in (1, 2, 3):
        check(rng.normal(size=(n, 3)))               # k falls to n-1; one point -> 1.0
    assert knn_mean_distance(torch.zeros(0, 3)).shape == (0,)


def test_known_values():
    d = knn_mean_distance(torch.tensor([[0.0, 0, 0], [3.0, 0, 0], [0, 4.0, 0]]))
    assert d.tolist() == pytest.approx([np.sqrt(12.5), np.sqrt(17), np.sqrt(20.5)])


def test_non_finite_points_are_refused():
    with pytest.raises(DshgsError, match="NaN or inf"):
        knn_mean_distance(torch.tensor([[0.0, 0, 0], [float("nan"), 0, 0], [1.0, 0, 0]]))
