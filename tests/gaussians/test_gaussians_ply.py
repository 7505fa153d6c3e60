"""PLY export/import: exact round trip, 3DGS header layout, channel-major f_rest."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from dshgs.errors import DshgsError
from dshgs.gaussians.model import GaussianModel
from dshgs.gaussians.ply import load_ply, property_names, save_ply


def random_model(n=7, degree=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    K = (degree + 1) ** 2
    return GaussianModel({
        "means": torch.randn(n, 3, generator=g), "quats": torch.randn(n, 4, generator=g),
        "scales": torch.randn(n, 3, generator=g), "opacities": torch.randn(n, generator=g),
        "sh0": torch.randn(n, 1, 3, generator=g), "shN": torch.randn(n, K - 1, 3, generator=g),
    }, degree)


@pytest.mark.parametrize("degree", [0, 1, 3])
def test_round_trip_is_exact(tmp_path, degree):
    m = random_model(degree=degree)
    back = load_ply(save_ply(tmp_path / "a.ply", m))
    assert back.max_sh_degree == degree
    for k, v in m.params.items():
        assert torch.equal(back.params[k].data, v.data), k


def test_header_is_3dgs_layout(tmp_path):
    path = save_ply(tmp_path / "a.ply", random_model(n=5, degree=3))
    raw = path.read_bytes()
    head, body = raw.split(b"end_header\n", 1)
    lines = head.decode().splitlines()
    assert lines[:3] == ["ply", "format binary_little_endian 1.0", "element vertex 5"]
    names = [ln.split()[2] for ln in lines[3:]]
    assert all(ln.startswith("property float ") for ln in lines[3:])
    expect = (["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
              + [f"f_rest_{i}" for i in range(45)]
              + ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"])
    assert names == expect == property_names(45)
    assert len(body) == 5 * 62 * 4


def test_f_rest_is_channel_major(tmp_path):
    m = random_model(n=2, degree=1)
    shN = torch.arange(2 * 3 * 3, dtype=torch.float32).reshape(2, 3, 3)  # [N, K-1, 3]
    m.params["shN"].data.copy_(shN)
    path = save_ply(tmp_path / "a.ply", m)
    body = path.read_bytes().split(b"end_header\n", 1)[1]
    rows = np.frombuffer(body, "<f4").reshape(2, -1)
    rest = rows[:, 9:18]
    # 3DGS: features_rest.transpose(1, 2).flatten(1) -> R of bands 1..3, then G, then B
    np.testing.assert_array_equal(rest, shN.transpose(1, 2).reshape(2, -1).numpy())
    np.testing.assert_array_equal(rows[0, 18], m.params["opacities"][0].item())


def test_not_a_ply_is_a_clear_error(tmp_path):
    p = tmp_path / "x.ply"
    p.write_bytes(b"hello")
    with pytest.raises(DshgsError, match="not a PLY"):
        load_ply(p)
