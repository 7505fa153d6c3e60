"""`dshgs view` in a real headless browser (Debian's chromium, WebGL through SwiftShader;
CI installs chromium with apt, and this skips with the reason when it is absent), driven
through the DevTools protocol: the page loads, the 3D canvas is not blank, dragging the
time slider with the mouse moves the server's slider and changes the dynamic layer's
pixels, while with the dynamic layer hidden the same move changes nothing in the scene."""
import socket
import time

import numpy as np
import pytest

import export_world as W
from headless_browser import devtools_page  # skips with the reason when chromium is absent

pytest.importorskip("viser", reason="dshgs view needs viser (a dependency: pip install -e .)")
pytest.importorskip("websockets.sync.client", reason="websockets comes with viser")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def browser(tmp_path_factory):
    with devtools_page(tmp_path_factory.mktemp("chromium-profile")) as page:
        yield page


@pytest.fixture(scope="module")
def viewer(tmp_path_factory):
    from dshgs.novelview.hybrid_scene import load_hybrid
    from dshgs.viewer.server import Viewer

    p, store, _ = W.real_run(tmp_path_factory)
    v = Viewer(load_hybrid(p, store), host="127.0.0.1", port=free_port())
    yield v
    v.stop()


def _wait(cond, timeout=60.0, every=0.5):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        value = cond()
        if value:
            return value
        time.sleep(every)
    return cond()


OVERLAYS = """(() => { const c = document.querySelector('canvas').getBoundingClientRect();
    return [...document.querySelectorAll('body *')].filter(e => {
        const s = getComputedStyle(e), r = e.getBoundingClientRect();
        return (s.position === 'fixed' || s.position === 'absolute') && e.tagName !== 'CANVAS'
            && !e.querySelector('canvas') && r.width * r.height > 0 && r.width * r.height < 0.5 * c.width * c.height;
    }).map(e => { const r = e.getBoundingClientRect(); return [r.left, r.top, r.width, r.height]; }); })()"""


def _overlays(page, shape) -> np.ndarray:
    """Where the page's overlays (GUI panel, notifications) are drawn over the canvas."""
    mask = np.zeros(shape[:2], bool)
    for x, y, w, h in page.js(OVERLAYS) or []:
        mask[max(int(y) - 2, 0):int(y + h) + 3, max(int(x) - 2, 0):int(x + w) + 3] = True
    return mask


def _settled(page, rounds=20, pause=1.0, calm=2):
    """A screenshot once `calm` pairs in a row agree (splat sorting runs in a worker and
    software WebGL redraws late on a busy machine), and the overlay mask at that moment."""
    prev, still = page.screenshot(), 0
    for _ in range(rounds):
        time.sleep(pause)
        cur = page.screenshot()
        still = still + 1 if np.abs(cur.astype(int) - prev).mean() < 0.05 else 0
        if still >= calm:
            break
        prev = cur
    return cur, _overlays(page, cur.shape)


def test_viewer_page_shows_the_scene_and_the_time_slider_moves_the_dynamic_layer(browser, viewer):
    page = browser
    page.call("Page.navigate", url=viewer.url)
    assert _wait(lambda: page.js("document.querySelectorAll('canvas').length") or 0), "no canvas on the page"
    slider_rect = """(() => { const s = document.querySelector('.mantine-Slider-root');
        if (!s) return null; const r = s.getBoundingClientRect(); return [r.left, r.top, r.width, r.height]; })()"""
    assert _wait(lambda: page.js(slider_rect)), "the time slider is not on the page"
    assert _wait(lambda: len(viewer.server.get_clients()) > 0), "the page never connected to the viewer"
    canvas = page.js("""(() => { const c = [...document.querySelectorAll('canvas')].sort((p, q) =>
        q.width * q.height - p.width * p.height)[0]; const r = c.getBoundingClientRect();
        return [r.left, r.top, r.width, r.height]; })()""")
    x0, y0, cw, ch = (int(round(v)) for v in canvas)

    def view_std():  # the 3D view only: the GUI panel over the canvas is not the scene
        shot = page.screenshot()
        keep = ~_overlays(page, shot.shape)[y0:y0 + ch, x0:x0 + cw]
        return shot[y0:y0 + ch, x0:x0 + cw][keep].astype(np.float64).std()

    # the scene fades in (software WebGL on a busy machine: up to tens of seconds); blank = uniform
    assert _wait(lambda: view_std() > 8, timeout=180, every=1.0), "the 3D view stays blank"
    a, ma = _settled(page)
    view = a[y0:y0 + ch, x0:x0 + cw][~ma[y0:y0 + ch, x0:x0 + cw]].astype(np.float64)
    assert view.std() > 8, "the 3D view is blank"

    left, top, width, height = page.js(slider_rect)  # where it is now that the panel is laid out
    page.click(left + 0.9 * width, top + height / 2)  # drag-free: a click moves a Mantine slider
    assert _wait(lambda: viewer.time_slider.value > 0.5 * (W.FRAMES - 1), timeout=30), viewer.time_slider.value
    b, mb = _settled(page)
    page.click(left + 0.02 * width, top + height / 2)
    assert _wait(lambda: viewer.time_slider.value < 0.5, timeout=30)
    # the same slider move with the dynamic layer hidden: only the GUI itself changes
    shown, _ = _settled(page)
    viewer.show_dynamic.value = False

    def view_changed(p, q):
        return int((np.abs(p.astype(int) - q).max(-1)[y0:y0 + ch, x0:x0 + cw] > 24).sum())

    # the toggle reaches the page asynchronously: compare only once the layer is really gone
    assert _wait(lambda: view_changed(shown, page.screenshot()) > 50, timeout=60), "hiding the dynamic layer changed nothing"
    c, mc = _settled(page)
    page.click(left + 0.9 * width, top + height / 2)
    assert _wait(lambda: viewer.time_slider.value > 0.5 * (W.FRAMES - 1), timeout=30)
    d, md = _settled(page)
    inside = np.zeros(a.shape[:2], bool)
    inside[y0:y0 + ch, x0:x0 + cw] = True
    inside &= ~(ma | mb | mc | md)  # the 3D view only: not the GUI panel or a notification over it

    def changed(p, q):
        return int(((np.abs(p.astype(int) - q).max(-1) > 24) & inside).sum())

    with_dynamic, without = changed(a, b), changed(c, d)
    print(f"3D-view pixels changed by the slider move: {with_dynamic} with the dynamic layer, {without} without")
    assert with_dynamic > 50 and without <= 0.05 * with_dynamic, (with_dynamic, without)


def test_a_hidden_dynamic_layer_is_not_resent_and_catches_up_when_shown(viewer):
    """Each new splat node makes every browser re-sort all splats (static ones too): while the
    dynamic layer is hidden the slider changes nothing in the scene, and showing the layer
    again sends it at the slider's current time."""
    viewer.show_dynamic.value = True
    viewer.time_slider.value = 0.0
    assert _wait(lambda: not viewer._dynamic_stale, timeout=10)
    viewer.show_dynamic.value = False
    assert _wait(lambda: viewer.dynamic.visible is False, timeout=10)
    node = viewer.dynamic
    viewer.time_slider.value = float(W.FRAMES - 1)
    assert _wait(lambda: viewer._dynamic_stale, timeout=10), "the hidden layer never noticed the slider move"
    assert viewer.dynamic is node, "a hidden layer was sent again"
    viewer.show_dynamic.value = True
    assert _wait(lambda: viewer.dynamic is not node and not viewer._dynamic_stale, timeout=10)
    assert viewer.dynamic.visible
    sc = viewer.scene
    want = sc.dynamic.at_time(sc.time_of(float(W.FRAMES - 1)))
    from dshgs.viewer.server import splat_arrays
    got = splat_arrays(want["means"], want["covars"], want["opacities"], want["sh"])
    # the node holds the slice at the last frame, not the one at frame 0 it showed before
    np.testing.assert_array_equal(np.asarray(viewer.dynamic.centers), got["centers"])
    before = sc.dynamic.at_time(sc.time_of(0.0))["means"].detach().float().numpy()
    assert before.shape != got["centers"].shape or not np.array_equal(before, got["centers"])
