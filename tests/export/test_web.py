"""`dshgs export --web` (export/web.py + the viewer in export/web/): the folder opens from
disk (file://, no server, no file-access flag) in a real headless chromium with software
GL (SwiftShader; skipped with the reason where chromium is absent), and at an input camera

- the dynamic layer moves between two times while the static one stays put,
- the view matches our own rasteriser's render of the same scene and time (PSNR >= 30 dB),

on a tiny scene built here (a static wall and a 4D blob moving across it). The frame rate
on software GL is printed, not asserted."""
import base64
import json

import cv2
import numpy as np
import pytest
import torch

from dshgs import io
from dshgs.errors import DshgsError
from dshgs.export import spz, web
from dshgs.export.splats import write_layer_ply
from dshgs.gaussians4d import slicing
from dshgs.gaussians4d.model import Gaussians4D
from dshgs.gaussians4d.render import composite, render_dynamic, render_static
from dshgs.gaussians4d.static_layer import StaticLayer

W, H, F = 96, 64, 5
K = np.array([[80.0, 0, 48.0], [0, 80.0, 32.0], [0, 0, 1]])
T0, T1 = 0.25, 0.75


def tiny_scene(degree: int = 1, time_degree: int = 1) -> tuple[StaticLayer, Gaussians4D]:
    g = torch.Generator().manual_seed(0)
    k = (degree + 1) ** 2
    ys, xs = torch.meshgrid(torch.linspace(-1.6, 1.6, 14), torch.linspace(-2.6, 2.6, 22), indexing="ij")
    n = xs.numel()
    means = torch.stack([xs.flatten(), ys.flatten(), 4.0 + torch.rand(n, generator=g)], 1)  # no depth ties
    sh = torch.zeros(n, k, 3)
    sh[:, 0] = (torch.rand(n, 3, generator=g) - 0.5) * 3
    sh[:, 1:] = (torch.rand(n, k - 1, 3, generator=g) - 0.5) * 0.3
    static = StaticLayer(means, torch.full((n, 3), float(np.log(0.15))), torch.randn(n, 4, generator=g),
                         torch.full((n,), 3.0), sh)
    m = 12  # a blob at depth 3 moving along x, visible all clip long
    spatial, time_std = torch.full((m,), 0.08), torch.full((m,), 1.5)
    vel = torch.tensor([[2.0, 0.0, 0.0]]).repeat(m, 1)
    ls, ql, qr = slicing.moving_gaussian(spatial, time_std, vel)
    centre = torch.randn(m, 3, generator=g) * torch.tensor([0.12, 0.12, 0.05]) + torch.tensor([0.0, 0.0, 3.0])
    dsh = (torch.rand(m, k * (time_degree + 1), 3, generator=g) - 0.5) * 0.2  # view- and time-dependent
    dsh[:, 0] = torch.tensor([2.0, -1.0, -1.5])  # reddish
    dsh[:, k] = torch.tensor([0.0, 0.8, 0.0])  # its colour changes in time (time band 1)
    dynamic = Gaussians4D({"means": centre, "times": torch.full((m,), 0.5), "log_scales": ls, "q_left": ql,
                           "q_right": qr, "opacity_logits": torch.full((m,), 2.0), "sh": dsh}, degree,
                          time_degree, 1.0)
    return static, dynamic


def write_export(d, static, dynamic):
    d.mkdir(parents=True, exist_ok=True)
    write_layer_ply(d / "static.ply", static)
    io.write_npz(d / "dynamic.npz", {**dynamic.to_npz(), "format": np.int32(2), "coords": np.array("world"),
                                     "n_frames": np.int32(F)})
    io.write_json(d / "cameras.json", {"width": W, "height": H, "fps": 5.0, "K": K.tolist(),
                                       "frames": [{"file": f"frames/{i:05d}.png", "world_to_camera": np.eye(4).tolist()}
                                                  for i in range(F)]})


def reference(static, dynamic, t) -> np.ndarray:
    """Our own render at the input camera (stage 06's composite), uint8 RGB [H,W,3]."""
    V, Kt = torch.eye(4), torch.tensor(K, dtype=torch.float32)
    bg = render_static(static, V, Kt, W, H)["color"]
    r = render_dynamic(dynamic, t, V, Kt, W, H)
    img = composite(r["color"].clamp_min(0), r["alpha"].clamp(0, 1), bg).clamp(0, 1)
    return (img.numpy() * 255 + 0.5).astype(np.uint8)


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = ((a.astype(np.float64) - b) ** 2).mean()
    return float(10 * np.log10(255 ** 2 / max(mse, 1e-12)))


def decode_png(url: str) -> np.ndarray:
    data = base64.b64decode(url.split(",", 1)[1])
    return cv2.cvtColor(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


def open_viewer(page, index) -> None:
    """Open index.html from disk (file://) and wait until the viewer has drawn (or failed)."""
    page.call("Page.navigate", url=index.resolve().as_uri())
    for _ in range(300):
        state = page.js("[document.body.dataset.ready || '', document.body.dataset.error || '']")
        if state and (state[0] or state[1]):
            break
        page.call("Runtime.evaluate", expression="new Promise(r => setTimeout(r, 100))", awaitPromise=True)
    assert state and state[0] == "1" and not state[1], state


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    static, dynamic = tiny_scene()
    d = tmp_path_factory.mktemp("export")
    write_export(d, static, dynamic)
    info = web.write_web(d, d / "web")
    return static, dynamic, d, info


def test_web_folder_is_self_contained(folder):
    _, dynamic, d, info = folder
    files = sorted(p.name for p in (d / "web").iterdir())
    assert files == ["index.html", "scene.js", "viewer.js"]
    assert info["dynamic"] == len(dynamic) and info["static"] == 14 * 22
    html = (d / "web" / "index.html").read_text()
    js = (d / "web" / "viewer.js").read_text()
    for text in (html, js):  # classic scripts, nothing from the network, no fetch (blocked on file://)
        assert 'type="module"' not in text and "http://" not in text and "https://" not in text
        assert "fetch(" not in text and "import " not in text
    (d / "web" / "scene.js").read_text(encoding="ascii")  # pure ASCII: no host charset can change it


def test_ascii7_round_trip():
    data = bytes(range(256)) * 3 + b'\x00\n\r"\\'
    text = web.ascii7(data)
    decoded = json.loads('"' + text.replace("\\x00", "\\u0000") + '"', strict=False)  # the JS literal, parsed
    bits = "".join(f"{ord(c):07b}" for c in decoded)
    assert bytes(int(bits[i:i + 8], 2) for i in range(0, 8 * len(data), 8)) == data
    assert len(text) < 1.25 * len(data)


def test_missing_inputs_are_one_line_errors(tmp_path):
    with pytest.raises(DshgsError, match=r"static.ply: missing; --web needs"):
        web.write_web(tmp_path, tmp_path / "web")


def test_viewer_from_disk_moves_the_dynamic_layer_and_matches_our_render(folder, tmp_path):
    from headless_browser import devtools_page  # skips with the reason when chromium is absent

    static, dynamic, d, _ = folder
    index = d / "web" / "index.html"
    with devtools_page(tmp_path / "profile") as page:
        open_viewer(page, index)
        assert page.js("location.protocol") == "file:"
        assert page.js("window.dshgsViewer.counts") == [14 * 22, len(dynamic)]
        shots = {t: decode_png(page.js(f"window.dshgsViewer.show({t}, 0)")) for t in (T0, T1)}
        static_only = decode_png(page.js(f"window.dshgsViewer.show({T0}, 0, {{dynamic: false}})"))
        fps = page.js("window.dshgsViewer.bench(10)")
        lost = page.js("document.body.dataset.contextLost || 0")
    print(f"web viewer on software GL: {fps:.1f} frames/s ({W}x{H}, {len(static)} + {len(dynamic)} Gaussians; "
          f"WebGL contexts lost and restored: {lost})")

    refs = {t: reference(static, dynamic, t) for t in (T0, T1)}
    ref_static = reference(static, dynamic.subset(torch.zeros(0, dtype=torch.long)), T0)
    for t in (T0, T1):
        assert shots[t].shape == (H, W, 3)
        p = psnr(shots[t], refs[t])
        print(f"PSNR against our render at t={t}: {p:.1f} dB")
        assert p >= 30.0
    assert psnr(static_only, ref_static) >= 30.0  # the static layer, as decoded from SPZ
    # where the blob is at either time (our render differs from the static layer there)
    moving = np.zeros((H, W), bool)
    for t in (T0, T1):
        moving |= np.abs(refs[t].astype(int) - ref_static).max(-1) > 20
    assert moving.any()
    near = cv2.dilate(moving.astype(np.uint8), np.ones((9, 9), np.uint8)).astype(bool)
    diff = np.abs(shots[T0].astype(int) - shots[T1]).max(-1)
    assert (diff[moving] > 20).mean() > 0.5  # the dynamic layer moved ...
    assert diff[~near].max() <= 2  # ... and the static one did not


def test_spz_files_open_in_the_viewers_loader(folder, tmp_path):
    """The export's .spz (write_spz) as the viewer's static layer renders as the PLY does,
    also after the WebGL context is lost and restored."""
    from headless_browser import devtools_page

    static, _, d, _ = folder
    spz.write_spz(tmp_path / "static.spz", static)
    data = (tmp_path / "static.spz").read_bytes()
    scene = {**web.scene_dict(d)[0], "dynamic": None, "static_spz": {"bytes": len(data), "ascii7": web.ascii7(data)}}
    out = tmp_path / "web"
    out.mkdir()
    for name in web.ASSETS:
        (out / name).write_text((d / "web" / name).read_text())
    (out / "scene.js").write_text(web.scene_js(scene))
    with devtools_page(tmp_path / "profile") as page:
        open_viewer(page, out / "index.html")
        # a lost context (a GPU process restart) is restored and drawn again
        page.js("""(() => { const x = document.getElementById('view').getContext('webgl2')
                   .getExtension('WEBGL_lose_context'); x.loseContext();
                   setTimeout(() => x.restoreContext(), 300); })()""")
        shot = decode_png(page.js("window.dshgsViewer.show(0, 0)"))
        assert page.js("document.body.dataset.contextLost") == "1"
    nothing = folder[1].subset(torch.zeros(0, dtype=torch.long))
    assert psnr(shot, reference(static, nothing, 0.0)) >= 30.0


def test_higher_sh_and_time_degrees_match_our_render(tmp_path):
    """SH degree 3 (both layers) and 4D SH of time degree 2: the viewer's colours as ours."""
    from headless_browser import devtools_page

    static, dynamic = tiny_scene(degree=3, time_degree=2)
    write_export(tmp_path / "export", static, dynamic)
    web.write_web(tmp_path / "export", tmp_path / "web")
    with devtools_page(tmp_path / "profile") as page:
        open_viewer(page, tmp_path / "web" / "index.html")
        shot = decode_png(page.js(f"window.dshgsViewer.show({T1}, 0)"))
    p = psnr(shot, reference(static, dynamic, T1))
    print(f"PSNR against our render, SH degree 3, time degree 2: {p:.1f} dB")
    assert p >= 30.0


def rigid_mover(sh_degree: int = 1, time_degree: int = 2):
    """A rigid object (gaussians4d/rigid.py) of 30 Gaussians at depth ~3, sliding and turning
    about its vertical axis over the F frames, with band-1 SH and a DC that changes in time."""
    from dshgs.gaussians4d.rigid import RigidLayer
    from dshgs.train.pose_opt import axis_angle_to_matrix

    g = torch.Generator().manual_seed(3)
    n = 30
    P = torch.eye(4).repeat(1, F, 1, 1)
    for f in range(F):
        P[0, f, :3, :3] = axis_angle_to_matrix(torch.tensor([0.0, 0.35 * f, 0.1 * f]))
        P[0, f, :3, 3] = torch.tensor([-0.6 + 0.3 * f, 0.1, 3.0])
    layer = RigidLayer.from_points([5], P, torch.ones(1, F, dtype=torch.bool),
                                   torch.randn(n, 3, generator=g) * torch.tensor([0.25, 0.15, 0.1]),
                                   torch.zeros(n), torch.rand(n, 3, generator=g), torch.full((n,), 0.06),
                                   opacity=0.8, sh_degree=sh_degree, time_degree=time_degree)
    layer.params["sh"][:, 1:] = (torch.rand(n, 3, 3, generator=g) - 0.5) * 0.6
    layer.params["dc_time"] = (torch.rand(n, time_degree, 3, generator=g) - 0.5) * 0.8
    layer.params["quats"] = torch.randn(n, 4, generator=g)
    layer.params["log_scales"] = torch.log(torch.rand(n, 3, generator=g) * 0.08 + 0.02)
    return layer


def test_rigid_movers_are_posed_as_our_render_poses_them(tmp_path):
    """The viewer draws 06's rigid movers (dynamic.npz's rigid section) with the 4D layer: at a
    frame time and between two frames (slerped pose) its image matches our render."""
    from headless_browser import devtools_page

    static, dynamic = tiny_scene()
    dynamic.extra["rigid"] = rigid_mover()
    d = tmp_path / "export"
    d.mkdir()
    write_layer_ply(d / "static.ply", static)
    io.write_npz(d / "dynamic.npz", {**dynamic.to_npz(), **dynamic.rigid.to_npz(), "format": np.int32(2),
                                     "coords": np.array("world"), "n_frames": np.int32(F)})
    io.write_json(d / "cameras.json", {"width": W, "height": H, "fps": 5.0, "K": K.tolist(),
                                       "frames": [{"file": f"frames/{i:05d}.png", "world_to_camera": np.eye(4).tolist()}
                                                  for i in range(F)]})
    web.write_web(d, tmp_path / "web")
    times = (0.25, 0.6, 1.0)  # frame 1; between frames 2 and 3; the last frame
    with devtools_page(tmp_path / "profile") as page:
        open_viewer(page, tmp_path / "web" / "index.html")
        assert page.js("window.dshgsViewer.counts") == [14 * 22, len(dynamic) + 30]
        shots = {t: decode_png(page.js(f"window.dshgsViewer.show({t}, 0)")) for t in times}
    for t in times:
        p = psnr(shots[t], reference(static, dynamic, t))
        print(f"PSNR against our render with a rigid mover at t={t}: {p:.1f} dB")
        assert p >= 30.0
    no_rigid = reference(static, Gaussians4D(dynamic.params, 1, 1, 1.0), 0.6)
    assert psnr(shots[0.6], no_rigid) < 28.0  # the mover is there, and drawn
