"""The RoMa backend: errors without weights or package (always), our handling of RoMa's
outputs against a stand-in `romatch` whose warp is known (always), the real model
(skipped unless romatch and weights are present)."""
import os
import sys
import types

import numpy as np
import pytest
import torch

from dshgs.errors import DshgsError
from dshgs.match import grid_centres, make_matcher
from dshgs.match.roma import RomaMatcher, romatch_available


def test_missing_weights_are_a_clear_error(tmp_path):
    with pytest.raises(DshgsError, match=r"02_roma\.roma_weights is not set"):
        RomaMatcher()
    with pytest.raises(DshgsError, match=r"02_roma\.dinov2_weights is not set"):
        (tmp_path / "roma.pth").write_bytes(b"x")
        RomaMatcher(roma_weights=str(tmp_path / "roma.pth"))
    with pytest.raises(DshgsError, match="no such file"):
        RomaMatcher(roma_weights=str(tmp_path / "nope.pth"), dinov2_weights=str(tmp_path / "roma.pth"))


@pytest.mark.skipif(romatch_available(), reason="romatch is installed here")
def test_missing_package_is_a_clear_error(tmp_path):
    for name in ("r.pth", "d.pth"):
        torch.save({}, tmp_path / name)
    with pytest.raises(DshgsError, match=r"romatch.*pip install -e '\.\[roma\]'"):
        RomaMatcher(roma_weights=str(tmp_path / "r.pth"), dinov2_weights=str(tmp_path / "d.pth"))


# --------------------------------------------------------------------------- stand-in


def _grid(h, w):
    """RoMa's cell centres in normalised coordinates (align_corners=False)."""
    ys = torch.linspace(-1 + 1 / h, 1 - 1 / h, h)
    xs = torch.linspace(-1 + 1 / w, 1 - 1 / w, w)
    gy, gx = torch.meshgrid(ys, xs, indexing="ij")
    return torch.stack([gx, gy], -1)


class FakeRoma:
    """Mimics romatch's RegressionMatcher API (match / sample / to_pixel_coordinates):
    a symmetric warp of a pure shift by (tx, ty) pixels of B, certainty 0.2 + 0.6 x_A."""

    symmetric = True

    def __init__(self, res, shift_px, calls):
        self.res, self.shift, self.calls = res, shift_px, calls

    def eval(self):
        return self

    def match(self, im_A, im_B, *args, batched=False, device=None):
        self.calls["match_device"] = device
        h = w = self.res
        WA, HA = im_A.size
        WB, HB = im_B.size
        g = _grid(h, w)
        d = torch.tensor([2 * self.shift[0] / WB, 2 * self.shift[1] / HB])
        # simplification: A and B have equal sizes in these tests, so A->B is g -> g + d
        q = torch.cat([g, g + d], -1)            # A->B: (xA, yA, xB, yB)
        s = torch.cat([g - d, g], -1)            # B->A half
        warp = torch.cat([q, s], 1)              # [h, 2w, 4]
        cert_a = 0.2 + 0.3 * (g[..., 0] + 1)     # 0.2 .. 0.8 left to right
        cert = torch.cat([cert_a, torch.full((h, w), 0.9)], 1)
        wrong = (warp.abs() > 1).any(-1)  # as RoMa: leaving the image = certainty 0, clamped
        cert[wrong] = 0
        return warp.clamp(-1, 1), cert

    def sample(self, matches, certainty, num=10000):
        m, c = matches.reshape(-1, 4), certainty.reshape(-1)
        idx = torch.multinomial((c > 0).float(), num, replacement=False)
        return m[idx], torch.ones(len(idx))

    def to_pixel_coordinates(self, coords, H_A, W_A, H_B=None, W_B=None):
        kA, kB = coords[..., :2], coords[..., 2:]
        px = lambda k, H, W: torch.stack((W / 2 * (k[..., 0] + 1), H / 2 * (k[..., 1] + 1)), -1)
        return px(kA, H_A, W_A), px(kB, H_B, W_B)


@pytest.fixture
def fake_romatch(monkeypatch):
    calls = {}

    def roma_outdoor(device, weights=None, dinov2_weights=None, coarse_res=560,
                     upsample_res=864, amp_dtype=torch.float16, symmetric=True,
                     use_custom_corr=True, upsample_preds=True):
        calls.update(device=device, weights=weights, dinov2=dinov2_weights,
                     amp_dtype=amp_dtype, use_custom_corr=use_custom_corr)
        return FakeRoma(40, (6.0, -3.0), calls)

    mod = types.ModuleType("romatch")
    mod.roma_outdoor = roma_outdoor
    monkeypatch.setitem(sys.modules, "romatch", mod)
    return calls


def test_roma_outputs_are_converted_to_colmap_pixels(tmp_path, fake_romatch):
    torch.save({"w": torch.tensor([1.0, 2.0])}, tmp_path / "r.pth")
    torch.save({"d": torch.tensor([3.0])}, tmp_path / "d.pth")
    m = make_matcher("roma", roma_weights=str(tmp_path / "r.pth"),
                     dinov2_weights=str(tmp_path / "d.pth"), num_matches=500, warp_side=20)
    # never downloads: the state dicts from our files were handed over; CPU settings
    assert torch.equal(fake_romatch["weights"]["w"], torch.tensor([1.0, 2.0]))
    assert torch.equal(fake_romatch["dinov2"]["d"], torch.tensor([3.0]))
    assert fake_romatch["amp_dtype"] == torch.float32 and fake_romatch["use_custom_corr"] is False
    W, H = 200, 100
    img = np.zeros((H, W, 3), np.uint8)
    res = m.match(img, img, seed=0)
    assert len(res) == 500
    np.testing.assert_allclose(res.ptsB - res.ptsA, np.tile([6.0, -3.0], (500, 1)), atol=1e-4)
    # each match starts at a RoMa cell centre, x = (c + 0.5) * W / 40 (COLMAP convention,
    # no shift), in A (A->B half of the symmetric warp) or in B (B->A half)
    def on_lattice(x):
        f = np.mod(x / (W / 40) - 0.5, 1.0)
        return np.minimum(f, 1 - f) < 1e-3
    assert (on_lattice(res.ptsA[:, 0]) | on_lattice(res.ptsB[:, 0])).all()
    assert on_lattice(res.ptsA[:, 0]).mean() > 0.3 and on_lattice(res.ptsB[:, 0]).mean() > 0.3
    # raw certainty of the A->B map at each A point, not sample()'s thresholded 1.0
    # (bilinear, clamped to the outermost cell centres)
    xn = np.clip(2 * res.ptsA[:, 0] / W - 1, -1 + 1 / 40, 1 - 1 / 40)
    np.testing.assert_allclose(res.certainty, 0.2 + 0.3 * (xn + 1), atol=1e-4)
    # low-resolution warp at our grid centres
    h, w = res.warp.shape[:2]
    assert (h, w) == (10, 20)
    assert res.warp_certainty.shape == (10, 20)
    true = grid_centres(h, w, H, W) + [6.0, -3.0]
    inside = (true[..., 0] < W - W / 40) & (true[..., 1] > H / 40)  # RoMa clamps the rest
    assert inside.mean() > 0.85
    np.testing.assert_allclose(res.warp[inside], true[inside], atol=1e-3)
    assert abs(res.warp_certainty[:, 0].mean() - (0.2 + 0.3 * 2 * 5 / W)) < 1e-3


# --------------------------------------------------------------------------- real model


def test_real_roma_on_kitti():
    if not romatch_available():
        pytest.skip("romatch is not installed (pip install -e '.[roma]')")
    rw, dw = os.environ.get("DSHGS_ROMA_WEIGHTS", ""), os.environ.get("DSHGS_DINOV2_WEIGHTS", "")
    if not (rw and dw):
        pytest.skip("set DSHGS_ROMA_WEIGHTS and DSHGS_DINOV2_WEIGHTS to local RoMa weight files")
    from conftest import data_path
    from dshgs import io
    from dshgs.match.accuracy import kitti_K, kitti_world_to_camera, pose_errors

    d = data_path("kitti06")
    P = np.loadtxt(d / "06.txt")
    m = make_matcher("roma", roma_weights=rw, dinov2_weights=dw, num_matches=5000,
                     device="cuda" if torch.cuda.is_available() else "cpu")
    res = m.match(io.read_image(d / "kitti06-12-color.png"), io.read_image(d / "kitti06-13-color.png"))
    err = pose_errors(res.ptsA, res.ptsB, kitti_K(), kitti_world_to_camera(P[12]),
                      kitti_world_to_camera(P[13]))
    assert err["rot_err_deg"] < 0.5 and err["t_err_deg"] < 5
