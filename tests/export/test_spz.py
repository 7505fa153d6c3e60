"""SPZ (export/spz.py): the round trip against the PLY within SPZ's own quantisation, and
our files against the npm `spz-js` reader and its files against ours (`make setup` installs it into .venv/web;
skipped with the reason where node or the package is absent).

The bounds are SPZ's (its encodings, see spz.py): positions 24-bit fixed point, error <=
half a step 2^-fractional_bits; log-scales (x + 10) * 16 in u8: <= 1/32; alpha
sigmoid * 255 in u8: <= 0.5/255 (on the sigmoid); SH DC x * 0.15 * 255 + 127.5 in u8:
<= 0.5 / (0.15 * 255); SH degree 1 in 5 bits of x * 128 + 128: <= (0.5 + 4) / 128, higher
degrees in 4 bits: <= (0.5 + 8) / 128; rotations x, y, z of the w >= 0 quaternion in u8
(1/255 per component), w rebuilt from the unit norm, which is ill-conditioned where w is
near 0: |<q, q'>| >= 0.99 everywhere and >= 0.9999 for the median splat."""
import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch

from dshgs.errors import DshgsError
from dshgs.export import spz
from dshgs.export.splats import read_ply_layer, write_layer_ply
from dshgs.gaussians4d.static_layer import StaticLayer

REPO = Path(__file__).resolve().parents[2]
SPZ_JS = REPO / ".venv" / "web" / "node_modules" / "spz-js" / "dist" / "index.js"


def random_layer(n: int = 300, degree: int = 3, seed: int = 0) -> StaticLayer:
    g = torch.Generator().manual_seed(seed)
    k = (degree + 1) ** 2
    sh = torch.rand(n, k, 3, generator=g) * 1.6 - 0.8
    sh[:, 0] = torch.rand(n, 3, generator=g) * 5 - 2.5  # DC inside SPZ's range (+-3.33)
    return StaticLayer(torch.randn(n, 3, generator=g) * 20, torch.rand(n, 3, generator=g) * 8 - 7,
                       torch.randn(n, 4, generator=g), torch.randn(n, generator=g) * 3, sh)


def check_round_trip(layer: StaticLayer, back: dict, fb: int) -> dict:
    """Assert the bounds of the module docstring; return the largest errors seen."""
    err = {"position": np.abs(back["means"] - layer.means.numpy()).max(),
           "log_scale": np.abs(back["log_scales"] - layer.log_scales.numpy()).max(),
           "alpha": np.abs(1 / (1 + np.exp(-back["opacity_logits"])) - layer.opacities.numpy()).max(),
           "sh_dc": np.abs(back["sh"][:, 0] - layer.sh[:, 0].numpy()).max()}
    assert err["position"] <= 0.5 / (1 << fb) + 1e-6
    assert err["log_scale"] <= 1 / 32 + 1e-6
    assert err["alpha"] <= 0.5 / 255 + 1e-6
    assert err["sh_dc"] <= 0.5 / (0.15 * 255) + 1e-5
    if layer.sh.shape[1] > 1:
        rest = np.abs(back["sh"][:, 1:] - layer.sh[:, 1:].numpy()).reshape(len(layer), -1)
        err["sh_deg1"], err["sh_higher"] = rest[:, :9].max(), rest[:, 9:].max() if rest.shape[1] > 9 else 0.0
        assert err["sh_deg1"] <= 4.5 / 128 + 1e-6 and err["sh_higher"] <= 8.5 / 128 + 1e-6
    q = layer.quats.numpy() / np.linalg.norm(layer.quats.numpy(), axis=1, keepdims=True)
    dots = np.abs((back["quats"] * q).sum(1))
    err["quat_min_dot"], err["quat_median_dot"] = dots.min(), np.median(dots)
    assert dots.min() >= 0.99 and np.median(dots) >= 0.9999
    return err


def test_round_trip_against_the_ply_within_spz_quantisation(tmp_path):
    layer = random_layer()
    write_layer_ply(tmp_path / "static.ply", layer)
    ply = read_ply_layer(tmp_path / "static.ply")
    spz.write_spz(tmp_path / "static.spz", ply)
    back = spz.read_spz(tmp_path / "static.spz")
    fb = spz.fractional_bits(ply.means.numpy())
    err = check_round_trip(ply, back, fb)
    print("SPZ round-trip max errors:", {k: float(f"{v:.3g}") for k, v in err.items()})
    assert (tmp_path / "static.spz").stat().st_size < (tmp_path / "static.ply").stat().st_size / 4


@pytest.mark.parametrize("degree", [0, 1, 2])
def test_lower_sh_degrees_and_empty(tmp_path, degree):
    layer = random_layer(50, degree, seed=degree)
    back = spz.decode(spz.encode(*(t.numpy() for t in (layer.means, layer.log_scales, layer.quats,
                                                        layer.opacity_logits, layer.sh))))
    check_round_trip(layer, back, spz.fractional_bits(layer.means.numpy()))
    empty = StaticLayer.empty(degree)
    spz.write_spz(tmp_path / "e.spz", empty)
    assert spz.read_spz(tmp_path / "e.spz")["means"].shape == (0, 3)


def test_bad_files_are_one_line_errors(tmp_path):
    (tmp_path / "a.spz").write_bytes(b"not gzip")
    with pytest.raises(DshgsError, match=r"a.spz: not a gzip stream"):
        spz.read_spz(tmp_path / "a.spz")
    layer = random_layer(10)
    good = spz.encode(*(t.numpy() for t in (layer.means, layer.log_scales, layer.quats,
                                            layer.opacity_logits, layer.sh)))
    import gzip

    (tmp_path / "b.spz").write_bytes(gzip.compress(gzip.decompress(good)[:-5]))
    with pytest.raises(DshgsError, match=r"b.spz: .* truncated"):
        spz.read_spz(tmp_path / "b.spz")
    with pytest.raises(DshgsError, match=r"no such SPZ file"):
        spz.read_spz(tmp_path / "missing.spz")


NODE_READ = """
import { loadSpz } from %s;
import { readFileSync } from 'fs';
const g = await loadSpz(new Uint8Array(readFileSync(process.argv[2])));
const a = (x) => Array.from(x);
console.log(JSON.stringify({n: g.numPoints, deg: g.shDegree, positions: a(g.positions), scales: a(g.scales),
  rotations: a(g.rotations), alphas: a(g.alphas).map((x) => 1 / (1 + Math.exp(-x))), colors: a(g.colors), sh: a(g.sh)}));
"""


def test_spz_js_reads_our_file(tmp_path):
    node = shutil.which("node")
    if node is None or not SPZ_JS.is_file():
        pytest.skip(f"node or spz-js absent ({SPZ_JS}); `make setup` installs spz-js with npm")
    layer = random_layer(40, 3, seed=4)
    spz.write_spz(tmp_path / "x.spz", layer)
    script = tmp_path / "read.mjs"
    script.write_text(NODE_READ % json.dumps(SPZ_JS.as_uri()))
    out = subprocess.run([node, str(script), str(tmp_path / "x.spz")], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr[-2000:]
    g = json.loads(out.stdout)
    ours = spz.read_spz(tmp_path / "x.spz")  # RDF, as our PLY; spz-js gives the file's own RUB
    assert g["n"] == 40 and g["deg"] == 3
    np.testing.assert_allclose(np.reshape(g["positions"], (-1, 3)), ours["means"] * spz.FLIP_XYZ, atol=1e-6)
    np.testing.assert_allclose(np.reshape(g["scales"], (-1, 3)), ours["log_scales"], atol=1e-6)
    q = np.reshape(g["rotations"], (-1, 4))  # spz-js: x, y, z, w
    np.testing.assert_allclose(q[:, [3, 0, 1, 2]], ours["quats"] * spz.FLIP_QUAT, atol=1e-6)
    np.testing.assert_allclose(g["alphas"], 1 / (1 + np.exp(-ours["opacity_logits"])), atol=1e-5)
    np.testing.assert_allclose(np.reshape(g["colors"], (-1, 3)), ours["sh"][:, 0], atol=1e-5)
    np.testing.assert_allclose(np.reshape(g["sh"], (40, 15, 3)), ours["sh"][:, 1:] * spz.FLIP_SH[1:, None],
                               atol=1e-6)


NODE_WRITE = """
import { serializeSpz } from %s;
import { readFileSync, writeFileSync } from 'fs';
const g = JSON.parse(readFileSync(process.argv[2], 'utf8'));
const f = (x) => new Float32Array(x);
const bytes = await serializeSpz({numPoints: g.n, shDegree: g.deg, antialiased: false, positions: f(g.positions),
  scales: f(g.scales), rotations: f(g.rotations), alphas: f(g.alphas), colors: f(g.colors), sh: f(g.sh)});
writeFileSync(process.argv[3], bytes);
"""


def test_we_read_spz_js_files(tmp_path):
    node = shutil.which("node")
    if node is None or not SPZ_JS.is_file():
        pytest.skip(f"node or spz-js absent ({SPZ_JS}); `make setup` installs spz-js with npm")
    layer = random_layer(40, 3, seed=5)
    q = layer.quats.numpy() * spz.FLIP_QUAT  # the cloud as SPZ holds it: RUB
    cloud = {"n": 40, "deg": 3, "positions": (layer.means.numpy() * spz.FLIP_XYZ).ravel().tolist(),
             "scales": layer.log_scales.numpy().ravel().tolist(), "rotations": q[:, [1, 2, 3, 0]].ravel().tolist(),
             "alphas": layer.opacity_logits.numpy().tolist(), "colors": layer.sh[:, 0].numpy().ravel().tolist(),
             "sh": (layer.sh[:, 1:].numpy() * spz.FLIP_SH[1:, None]).ravel().tolist()}
    (tmp_path / "cloud.json").write_text(json.dumps(cloud))
    script = tmp_path / "write.mjs"
    script.write_text(NODE_WRITE % json.dumps(SPZ_JS.as_uri()))
    out = subprocess.run([node, str(script), str(tmp_path / "cloud.json"), str(tmp_path / "js.spz")],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr[-2000:]
    check_round_trip(layer, spz.read_spz(tmp_path / "js.spz"), 12)  # spz-js always writes 12 fractional bits


def test_rdf_to_rub_is_a_rotation_of_the_whole_splat():
    """SPZ stores RUB (Niantic), our PLY RDF: the flips are the 180-degree turn about x, S.
    Checked against its definition: S R(q) S = R(flipped q), the covariance turns with it,
    and every SH colour of direction d equals the flipped coefficients' colour of S d."""
    from dshgs.raster.projection import quat_to_rotmat
    from dshgs.raster.sh import eval_sh

    g = torch.Generator().manual_seed(3)
    q = torch.nn.functional.normalize(torch.randn(50, 4, generator=g), dim=1)
    S = torch.diag(torch.tensor([1.0, -1.0, -1.0]))
    R = quat_to_rotmat(q)
    R_flip = quat_to_rotmat(q * torch.tensor(spz.FLIP_QUAT, dtype=torch.float32))
    torch.testing.assert_close(S @ R @ S, R_flip, atol=1e-5, rtol=0)
    coeffs = torch.randn(50, 16, 3, generator=g)
    dirs = torch.nn.functional.normalize(torch.randn(50, 3, generator=g), dim=1)
    flipped = coeffs * torch.tensor(spz.FLIP_SH, dtype=torch.float32)[None, :, None]
    torch.testing.assert_close(eval_sh(3, coeffs, dirs), eval_sh(3, flipped, dirs @ S), atol=1e-5, rtol=0)
