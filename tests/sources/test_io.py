"""lib/dshgs/io.py: exact round trips, conversions, and clear errors on broken files."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from dshgs import io
from dshgs.errors import DshgsError

RNG = np.random.default_rng(1234)


def _rgb(h=24, w=32):
    return RNG.integers(0, 256, (h, w, 3), dtype=np.uint8)


def _leftovers(folder):
    return sorted(p.name for p in folder.iterdir() if ".tmp" in p.name)


# --------------------------------------------------------------------------- atomic


def test_atomic_write_renames_into_place_and_leaves_no_temp(tmp_path):
    target = tmp_path / "sub" / "a.bin"
    with io.atomic_write(target) as tmp:
        assert tmp.parent == target.parent and tmp.suffix == ".bin" and tmp != target
        tmp.write_bytes(b"hello")
        assert not target.exists()  # invisible under its final name until the block ends
    assert target.read_bytes() == b"hello"
    assert _leftovers(target.parent) == []


def test_atomic_write_on_exception_leaves_no_file(tmp_path):
    target = tmp_path / "a.json"
    with pytest.raises(RuntimeError, match="boom"):
        with io.atomic_write(target) as tmp:
            tmp.write_bytes(b"half a fi")
            raise RuntimeError("boom")
    assert not target.exists()
    assert list(tmp_path.iterdir()) == []


def test_atomic_write_on_exception_keeps_the_old_file(tmp_path):
    target = tmp_path / "a.txt"
    target.write_text("old")
    with pytest.raises(KeyError):
        with io.atomic_write(target) as tmp:
            tmp.write_text("new")
            raise KeyError("x")
    assert target.read_text() == "old"
    assert _leftovers(tmp_path) == []


def test_atomic_write_gives_umask_permissions_not_0600(tmp_path):
    io.write_json(tmp_path / "p.json", {"a": 1})
    plain = tmp_path / "plain.txt"
    plain.write_text("x")
    assert (tmp_path / "p.json").stat().st_mode & 0o777 == plain.stat().st_mode & 0o777


# --------------------------------------------------------------------------- images


def test_png_round_trip_exact_and_rgb_order(tmp_path):
    img = _rgb()
    io.write_image(tmp_path / "a.png", img)
    np.testing.assert_array_equal(io.read_image(tmp_path / "a.png"), img)
    # on disk it is a normal BGR-ordered PNG: OpenCV reads the channels reversed
    np.testing.assert_array_equal(cv2.imread(str(tmp_path / "a.png"))[:, :, ::-1], img)


def test_write_image_float_is_rounded_and_clipped(tmp_path):
    f = np.array([[[0.0, 0.5, 1.0], [-0.2, 1.7, 0.25]]], np.float32)  # [1,2,3]
    io.write_image(tmp_path / "f.png", f)
    np.testing.assert_array_equal(io.read_image(tmp_path / "f.png"),
                                  [[[0, 128, 255], [0, 255, 64]]])


def test_jpeg_round_trip_is_close(tmp_path):
    # smooth content: JPEG at quality 95 stays within a few levels
    y, x = np.mgrid[0:48, 0:64]
    img = np.stack([x * 4, y * 5, (x + y) * 2], -1).astype(np.uint8)
    io.write_image(tmp_path / "a.jpg", img)
    back = io.read_image(tmp_path / "a.jpg")
    assert back.shape == img.shape and back.dtype == np.uint8
    assert np.abs(back.astype(int) - img).mean() < 2.0


def test_grayscale_is_repeated_to_three_channels(tmp_path):
    g = RNG.integers(0, 256, (10, 12), dtype=np.uint8)
    cv2.imwrite(str(tmp_path / "g.png"), g)
    out = io.read_image(tmp_path / "g.png")
    assert out.shape == (10, 12, 3)
    for c in range(3):
        np.testing.assert_array_equal(out[:, :, c], g)


def test_rgba_drops_alpha(tmp_path):
    bgra = RNG.integers(0, 256, (10, 12, 4), dtype=np.uint8)
    cv2.imwrite(str(tmp_path / "a.png"), bgra)
    np.testing.assert_array_equal(io.read_image(tmp_path / "a.png"), bgra[:, :, 2::-1])


def test_16bit_is_scaled_to_8bit(tmp_path):
    v = np.array([[0, 257, 32896, 65535, 128, 129]], np.uint16)  # 128/257=0.498, 129/257=0.502
    cv2.imwrite(str(tmp_path / "d.png"), v)
    out = io.read_image(tmp_path / "d.png")
    np.testing.assert_array_equal(out[0, :, 0], [0, 1, 128, 255, 0, 1])


def test_write_read_rgba(tmp_path):
    rgba = RNG.integers(0, 256, (6, 7, 4), dtype=np.uint8)
    io.write_rgba(tmp_path / "r.png", rgba)
    np.testing.assert_array_equal(io.read_rgba(tmp_path / "r.png"), rgba)
    with pytest.raises(DshgsError, match="png"):
        io.write_rgba(tmp_path / "r.jpg", rgba)


def test_masks(tmp_path):
    m = RNG.random((9, 11)) > 0.5
    io.write_mask(tmp_path / "m.png", m)
    raw = cv2.imread(str(tmp_path / "m.png"), cv2.IMREAD_UNCHANGED)
    assert raw.ndim == 2 and set(np.unique(raw)) == {0, 255}
    np.testing.assert_array_equal(io.read_mask(tmp_path / "m.png"), m)
    # a 0/1 label mask is read as value > 0
    cv2.imwrite(str(tmp_path / "l.png"), m.astype(np.uint8))
    np.testing.assert_array_equal(io.read_mask(tmp_path / "l.png"), m)


@pytest.mark.parametrize("ext", [".png", ".jpg"])
@pytest.mark.parametrize("cut", [2, 200, "half"])
def test_truncated_image_raises_naming_the_file(tmp_path, ext, cut):
    good = tmp_path / f"good{ext}"
    io.write_image(good, _rgb(64, 80))
    data = good.read_bytes()
    n = len(data) // 2 if cut == "half" else len(data) - cut
    bad = tmp_path / f"cut{ext}"
    bad.write_bytes(data[:n])
    with pytest.raises(DshgsError, match=f"cut{ext}"):
        io.read_image(bad)


def test_jpeg_without_end_marker_is_caught_by_the_marker_check(tmp_path):
    good = tmp_path / "g.jpg"
    io.write_image(good, _rgb(64, 80))
    data = good.read_bytes()
    assert data.endswith(b"\xff\xd9")
    bad = tmp_path / "noeoi.jpg"
    bad.write_bytes(data[:-2])
    with pytest.raises(DshgsError,
                       match=r"noeoi\.jpg is truncated \(JPEG has no end-of-image marker\)"):
        io.read_image(bad)


def test_png_without_iend_is_caught_by_the_marker_check(tmp_path):
    good = tmp_path / "g.png"
    io.write_image(good, _rgb())
    bad = tmp_path / "noiend.png"
    bad.write_bytes(good.read_bytes()[:-12])  # the IEND chunk is the last 12 bytes
    with pytest.raises(DshgsError, match=r"noiend\.png.*IEND"):
        io.read_image(bad)


def test_garbage_empty_and_missing_images(tmp_path):
    (tmp_path / "junk.png").write_bytes(b"not an image at all")
    (tmp_path / "empty.jpg").write_bytes(b"")
    with pytest.raises(DshgsError, match="junk.png"):
        io.read_image(tmp_path / "junk.png")
    with pytest.raises(DshgsError, match="empty.jpg"):
        io.read_image(tmp_path / "empty.jpg")
    with pytest.raises(DshgsError, match="nope.png.*does not exist"):
        io.read_image(tmp_path / "nope.png")
    with pytest.raises(DshgsError, match="junk.png"):
        io.read_mask(tmp_path / "junk.png")


# --------------------------------------------------------------------------- EXR


def _exr_channels(h=33, w=21):
    ids = RNG.integers(0, 2**32, (h, w), dtype=np.uint64).astype(np.uint32)
    ids[0, 0], ids[0, 1] = 0, 2**32 - 1  # the extremes survive
    alpha = RNG.random((h, w)).astype(np.float16)
    alpha[0, 0] = np.float16(65504.0)  # largest finite half
    depth = (RNG.standard_normal((h, w)) * 1e3).astype(np.float32)
    depth[0, 0] = np.float32(1e-30)
    return {"instance": ids, "alpha": alpha, "depth": depth}


def test_exr_round_trip_is_exact_and_keeps_dtypes(tmp_path):
    ch = _exr_channels()
    io.write_exr(tmp_path / "a.exr", ch)
    back = io.read_exr(tmp_path / "a.exr")
    assert set(back) == set(ch)
    for k in ch:
        assert back[k].dtype == ch[k].dtype, k
        assert back[k].shape == ch[k].shape, k
        np.testing.assert_array_equal(back[k], ch[k])
    assert _leftovers(tmp_path) == []


@pytest.mark.parametrize("keep", [0.5, 0.9, 0.99])
def test_truncated_exr_raises(tmp_path, keep):
    io.write_exr(tmp_path / "a.exr", _exr_channels(64, 48))
    data = (tmp_path / "a.exr").read_bytes()
    (tmp_path / "cut.exr").write_bytes(data[: int(len(data) * keep)])
    with pytest.raises(DshgsError, match=r"cut\.exr.*(corrupt|truncated)"):
        io.read_exr(tmp_path / "cut.exr")


def test_garbage_and_missing_exr(tmp_path):
    (tmp_path / "junk.exr").write_bytes(b"\x76\x2f\x31\x01garbage")
    with pytest.raises(DshgsError, match="junk.exr"):
        io.read_exr(tmp_path / "junk.exr")
    with pytest.raises(DshgsError, match="does not exist"):
        io.read_exr(tmp_path / "none.exr")


def test_write_exr_refuses_implicit_conversions(tmp_path):
    with pytest.raises(ValueError, match="float64"):
        io.write_exr(tmp_path / "x.exr", {"a": np.zeros((2, 2))})
    with pytest.raises(ValueError, match="shape|\\[H,W\\]|others"):
        io.write_exr(tmp_path / "x.exr", {"a": np.zeros((2, 2), np.float32),
                                         "b": np.zeros((3, 2), np.float32)})
    assert not (tmp_path / "x.exr").exists()


def test_check_finite_names_file_and_channel(tmp_path):
    ch = _exr_channels()
    ch["depth"][3, 4] = np.nan
    ch["depth"][5, 6] = np.inf
    io.write_exr(tmp_path / "nan.exr", ch)
    back = io.read_exr(tmp_path / "nan.exr")
    assert np.isnan(back["depth"][3, 4])  # NaN is stored faithfully, checking is explicit
    with pytest.raises(DshgsError, match=r"nan\.exr channel 'depth' holds 2 NaN/Inf"):
        io.check_finite(back, tmp_path / "nan.exr")
    ok = _exr_channels()
    assert io.check_finite(ok, "x.exr") is ok
    with pytest.raises(DshgsError, match="y.npy holds 1"):
        io.check_finite(np.array([1.0, -np.inf]), "y.npy")


# --------------------------------------------------------------------------- NPZ / JSON


def test_npz_round_trip(tmp_path):
    arrays = {"a": RNG.standard_normal((5, 3)).astype(np.float32),
              "ids": np.arange(7, dtype=np.int64), "flag": np.array(True)}
    io.write_npz(tmp_path / "x.npz", arrays)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.npz"]  # no "x.npz.npz"
    back = io.read_npz(tmp_path / "x.npz")
    assert set(back) == set(arrays)
    for k in arrays:
        assert back[k].dtype == arrays[k].dtype
        np.testing.assert_array_equal(back[k], arrays[k])


@pytest.mark.parametrize("keep", [0.3, 0.8, 0.98])
def test_truncated_npz_raises(tmp_path, keep):
    io.write_npz(tmp_path / "x.npz", {"a": RNG.standard_normal((50, 50))})
    data = (tmp_path / "x.npz").read_bytes()
    (tmp_path / "cut.npz").write_bytes(data[: int(len(data) * keep)])
    with pytest.raises(DshgsError, match=r"cut\.npz"):
        io.read_npz(tmp_path / "cut.npz")


def test_json_round_trip_with_numpy_and_pretty(tmp_path):
    obj = {"K": np.eye(3), "n": np.int64(3), "f": np.float32(0.5), "path": tmp_path / "a"}
    io.write_json(tmp_path / "a.json", obj)
    text = (tmp_path / "a.json").read_text()
    assert text.endswith("\n") and "\n  " in text  # indented
    back = io.read_json(tmp_path / "a.json")
    assert back == {"K": np.eye(3).tolist(), "n": 3, "f": 0.5, "path": str(tmp_path / "a")}
    assert json.loads(text) == back


def test_invalid_json_names_file_and_line(tmp_path):
    (tmp_path / "bad.json").write_text('{\n  "a": 1,\n  "b": \n}\n')
    with pytest.raises(DshgsError, match=r"bad\.json is invalid at line 4"):
        io.read_json(tmp_path / "bad.json")


def test_write_json_refuses_nan(tmp_path):
    with pytest.raises(ValueError):
        io.write_json(tmp_path / "n.json", {"x": float("nan")})
    assert list(tmp_path.iterdir()) == []


# --------------------------------------------------------------------------- COLMAP


def test_colmap_round_trip_and_errors(tmp_path):
    import pycolmap

    rec = pycolmap.Reconstruction()
    rec.add_camera(pycolmap.Camera(model="PINHOLE", width=40, height=30,
                                   params=[50.0, 51.0, 20.0, 15.0], camera_id=1))
    rec.add_point3D([1.0, 2.0, 3.0], pycolmap.Track(), [255, 0, 0])
    io.write_colmap(tmp_path / "sparse", rec)
    back = io.read_colmap(tmp_path / "sparse")
    assert back.num_cameras() == 1 and back.num_points3D() == 1
    np.testing.assert_array_equal(back.cameras[1].params, [50.0, 51.0, 20.0, 15.0])
    np.testing.assert_array_equal(next(iter(back.points3D.values())).xyz, [1.0, 2.0, 3.0])
    assert [p.name for p in tmp_path.iterdir()] == ["sparse"]

    with pytest.raises(DshgsError, match="does not exist"):
        io.read_colmap(tmp_path / "nothing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DshgsError, match="not a COLMAP model"):
        io.read_colmap(tmp_path / "empty")
    (tmp_path / "sparse" / "images.bin").write_bytes(b"\x01\x02")
    with pytest.raises(DshgsError, match="corrupt"):
        io.read_colmap(tmp_path / "sparse")


# --------------------------------------------------------------------------- decoder limits (issue 21)


def _png_declaring(path, width, height):
    """A valid small PNG whose IHDR (with a correct CRC) declares width x height."""
    import struct
    import zlib

    assert cv2.imwrite(str(path), _rgb())
    data = path.read_bytes()
    ihdr = b"IHDR" + struct.pack(">II", width, height) + data[24:29]
    path.write_bytes(data[:12] + ihdr + struct.pack(">I", zlib.crc32(ihdr)) + data[33:])
    return path


def _no_decoding(monkeypatch):
    def refuse(*a, **k):
        raise AssertionError("the decoder was called: the size limit must come first")
    monkeypatch.setattr(io.cv2, "imdecode", refuse)


@pytest.mark.parametrize("width,height", [(100_000, 100_000), (2 ** 31 - 1, 1), (30_000, 30_000)])
def test_png_declaring_a_huge_size_is_refused_before_decoding(tmp_path, monkeypatch, width, height):
    f = _png_declaring(tmp_path / "big.png", width, height)
    _no_decoding(monkeypatch)
    with pytest.raises(DshgsError) as e:
        io.read_image(f)
    msg = str(e.value)
    assert str(f) in msg and f"{width}x{height}" in msg and "MP limit" in msg and "DSHGS_MAX_IMAGE_PIXELS" in msg
    assert "\n" not in msg


def test_png_declaring_zero_size_is_refused(tmp_path, monkeypatch):
    f = _png_declaring(tmp_path / "flat.png", 0, 24)
    _no_decoding(monkeypatch)
    with pytest.raises(DshgsError, match=r"flat.png declares an empty size 0x24"):
        io.read_image(f)


def test_jpeg_declaring_a_huge_size_is_refused_before_decoding(tmp_path, monkeypatch):
    import struct

    f = tmp_path / "big.jpg"
    assert cv2.imwrite(str(f), _rgb())
    data = bytearray(f.read_bytes())
    i = data.index(b"\xff\xc0")
    data[i + 5:i + 9] = struct.pack(">HH", 60_000, 60_000)
    f.write_bytes(bytes(data))
    assert io.declared_image_size(bytes(data)) == (60_000, 60_000)
    _no_decoding(monkeypatch)
    with pytest.raises(DshgsError, match=r"big.jpg declares 60000x60000 pixels \(3600 MP\), over the 268 MP limit"):
        io.read_image(f)


def test_the_pixel_limit_is_exact_and_set_by_the_environment(tmp_path, monkeypatch):
    small, big = tmp_path / "small.png", tmp_path / "big.png"
    assert cv2.imwrite(str(small), _rgb(10, 10)) and cv2.imwrite(str(big), _rgb(10, 11))
    monkeypatch.setenv("DSHGS_MAX_IMAGE_PIXELS", "100")
    assert io.read_image(small).shape == (10, 10, 3)  # exactly at the limit: read
    with pytest.raises(DshgsError, match=r"big.png declares 11x10 pixels"):
        io.read_image(big)
    monkeypatch.setenv("DSHGS_MAX_IMAGE_PIXELS", "lots")
    with pytest.raises(DshgsError, match=r"DSHGS_MAX_IMAGE_PIXELS='lots' must be an integer"):
        io.read_image(small)


def test_a_frames_folder_over_the_limit_is_refused_when_the_source_opens(tmp_path, monkeypatch):
    from dshgs.sources import open_source

    for i in range(3):
        assert cv2.imwrite(str(tmp_path / f"{i:05d}.png"), _rgb())
    _png_declaring(tmp_path / "00001.png", 100_000, 100_000)
    _no_decoding(monkeypatch)
    with pytest.raises(DshgsError, match=r"00001.png declares 100000x100000 pixels"):
        open_source(tmp_path)


def test_a_video_over_the_limit_is_refused_before_its_frames_are_decoded(tmp_path, monkeypatch):
    from dshgs.sources import open_source

    f = tmp_path / "clip.mp4"
    w = cv2.VideoWriter(str(f), cv2.VideoWriter_fourcc(*"mp4v"), 10, (64, 48))
    for _ in range(3):
        w.write(_rgb(48, 64))
    w.release()
    monkeypatch.setenv("DSHGS_MAX_IMAGE_PIXELS", str(64 * 48 - 1))
    with pytest.raises(DshgsError, match=r"video .*clip.mp4 declares 64x48 pixels"):
        open_source(f)
    monkeypatch.setenv("DSHGS_MAX_IMAGE_PIXELS", str(64 * 48))
    assert open_source(f).num_frames == 3


def test_exr_declaring_a_huge_window_is_refused_before_reading_pixels(tmp_path):
    import struct

    f = tmp_path / "ids.exr"
    io.write_exr(f, {"id": np.zeros((24, 32), np.uint32)})
    data = bytearray(f.read_bytes())
    i = data.index(b"dataWindow\x00box2i\x00") + len(b"dataWindow\x00box2i\x00") + 4
    data[i:i + 16] = struct.pack("<iiii", 0, 0, 99_999, 99_999)
    f.write_bytes(bytes(data))
    with pytest.raises(DshgsError, match=r"EXR .*ids.exr declares 100000x100000 pixels \(10000 MP\)"):
        io.read_exr(f)


def test_npz_declaring_more_than_it_stores_is_refused_before_allocating(tmp_path):
    import io as _pyio
    import zipfile

    f = tmp_path / "pair.npz"
    member = _pyio.BytesIO()
    np.lib.format.write_array_header_1_0(member, {"descr": "<f4", "fortran_order": False,
                                                  "shape": (10 ** 12, 2)})
    member.write(np.zeros((5, 2), np.float32).tobytes())  # 40 bytes behind a header declaring 8 TB
    with zipfile.ZipFile(f, "w") as z:
        z.writestr("ptsA.npy", member.getvalue())
    with pytest.raises(DshgsError, match=r"pair.npz: array 'ptsA' declares shape \(1000000000000, 2\) "
                                         r"\(8000000000000 bytes\) but stores"):
        io.read_npz(f)


def test_colmap_bin_declaring_more_records_than_it_holds_is_refused(tmp_path):
    import struct

    import pycolmap

    txt = tmp_path / "txt"
    txt.mkdir()
    (txt / "cameras.txt").write_text("1 PINHOLE 32 24 30 30 16 12\n")
    (txt / "images.txt").write_text("1 1 0 0 0 0 0 0 1 00000.png\n10 12 -1\n")
    (txt / "points3D.txt").write_text("")
    model = tmp_path / "sparse"
    model.mkdir()
    pycolmap.Reconstruction(str(txt)).write(str(model))
    assert len(io.read_colmap(model).images) == 1
    f = model / "points3D.bin"
    f.write_bytes(struct.pack("<Q", 2 ** 63))
    with pytest.raises(DshgsError, match=r"points3D.bin is corrupt or truncated \(declares 9223372036854775808 "
                                         r"entries of 51 bytes"):
        io.read_colmap(model)
    f.write_bytes(b"")
    with pytest.raises(DshgsError, match=r"points3D.bin is corrupt or truncated"):
        io.read_colmap(model)
