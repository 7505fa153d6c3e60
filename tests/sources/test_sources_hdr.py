"""Frame sequences in the formats VFX and camera tools write: scene-linear float EXR,
16-bit TIFF and 16-bit PNG (written here by OpenImageIO itself), read as the pipeline's
8-bit RGB frames against a float64 reference of the conversion; bad files are one-line
errors naming the file."""
from __future__ import annotations

import numpy as np
import pytest

from dshgs import io
from dshgs.errors import DshgsError
from dshgs.sources import ingest, open_source

oiio = pytest.importorskip("OpenImageIO", reason="OpenImageIO is a dependency (pip install -e .)")

H, W, N = 18, 30, 3


def _write(path, pixels: np.ndarray, fmt) -> None:
    out = oiio.ImageOutput.create(str(path))
    assert out is not None, oiio.geterror()
    spec = oiio.ImageSpec(pixels.shape[1], pixels.shape[0], pixels.shape[2], fmt)
    assert out.open(str(path), spec), out.geterror()
    assert out.write_image(pixels), out.geterror()
    out.close()


def _srgb64(x: np.ndarray) -> np.ndarray:
    """IEC 61966-2-1 in float64: the reference the reader's float32 path must match."""
    x = np.clip(x.astype(np.float64), 0, 1)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055)


def _linear_frames(seed=0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    # scene-linear values, some over 1 (highlights) and a few below 0 (noise), as renders have
    return [rng.uniform(-0.05, 1.4, (H, W, 3)).astype(np.float32) for _ in range(N)]


def test_linear_exr_frames_are_srgb_encoded_to_8_bit(tmp_path):
    lin = _linear_frames()
    for i, f in enumerate(lin):
        _write(tmp_path / f"shot.{i + 1:04d}.exr", f, "half")
    src = open_source(tmp_path)
    assert src.kind == "frames" and src.frame_names == [f"shot.{i + 1:04d}" for i in range(N)]
    assert (src.width, src.height) == (W, H)
    for i in range(N):
        half = lin[i].astype(np.float16).astype(np.float64)  # what the file holds
        want = np.round(_srgb64(half) * 255)
        got = src.read_frame(i).astype(np.float64)
        assert got.shape == (H, W, 3)
        assert np.abs(got - want).max() <= 1  # float32 against float64 at a rounding edge
        assert (got == want).mean() > 0.99
        assert got[half.max(-1) > 1.0].size and (got[half > 1.0] == 255).all()


@pytest.mark.parametrize("ext", ["tif", "png"])
def test_16_bit_frames_keep_their_levels(tmp_path, ext):
    rng = np.random.default_rng(1)
    frames = [rng.integers(0, 65536, (H, W, 3), dtype=np.uint16) for _ in range(N)]
    for i, f in enumerate(frames):
        _write(tmp_path / f"{i:03d}.{ext}", f, "uint16")
    src = open_source(tmp_path)
    for i in range(N):
        want = np.round(frames[i].astype(np.float64) / 257.0)
        np.testing.assert_array_equal(src.read_frame(i), want.astype(np.uint8))


def test_an_exr_sequence_ingests_into_the_pipelines_frames(tmp_path):
    lin = _linear_frames(seed=2)
    folder = tmp_path / "exr"
    folder.mkdir()
    for i, f in enumerate(lin):
        _write(folder / f"{i:04d}.exr", f, "float")
    src = open_source(folder, {"max_side": 20})
    ingest(src, tmp_path / "out")
    frames = io.list_images(tmp_path / "out" / "frames")
    assert len(frames) == N
    assert io.read_image(frames[0]).shape == (12, 20, 3)
    cam = io.read_json(tmp_path / "out" / "camera.json")
    assert (cam["width"], cam["height"]) == (20, 12)


def test_a_truncated_or_fake_exr_is_one_line_naming_the_file(tmp_path):
    good = tmp_path / "a.exr"
    _write(good, _linear_frames()[0], "half")
    data = good.read_bytes()
    bad = tmp_path / "b.exr"
    bad.write_bytes(data[: len(data) // 2])
    with pytest.raises(DshgsError) as e:
        io.read_image(bad)
    msg = str(e.value)
    assert "\n" not in msg and str(bad) in msg and "re-export" in msg
    fake = tmp_path / "c.tif"
    fake.write_bytes(b"not a tiff at all")
    with pytest.raises(DshgsError, match="c.tif cannot be opened"):
        io.read_image(fake)
