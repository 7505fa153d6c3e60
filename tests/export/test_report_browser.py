"""report.html in a real headless browser (Debian's chromium; CI installs it with apt in
.ci/run): the page loads without script errors, every image decodes (the page's own
script sets data-images-ok once naturalWidth > 0 for all), and a screenshot is not blank.
Skipped with the reason when chromium is absent."""
import re
import subprocess

import cv2
import numpy as np
import pytest

import export_fakes as F
from headless_browser import chromium

FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--disable-dev-shm-usage", "--hide-scrollbars"]


def browse(report, tmp_path, *args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    cmd = [chromium(), *FLAGS, f"--user-data-dir={tmp_path / 'profile'}", *args, report.resolve().as_uri()]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)


@pytest.mark.parametrize("variant", ["full", "partial"])
def test_report_loads_every_image_and_renders(tmp_path_factory, tmp_path, variant):
    p, store, out, scene = F.built(tmp_path_factory, variant)
    report = out / "report.html"
    n_img = report.read_text().count("<img ")
    assert n_img >= 8

    png = tmp_path / "shot.png"  # one browser start: the DOM after load, and a screenshot
    dom = browse(report, tmp_path, "--dump-dom", f"--screenshot={png}", "--window-size=1280,2000")
    assert dom.returncode == 0, dom.stderr[-2000:]
    body = re.search(r"<body[^>]*>", dom.stdout)
    assert body, dom.stdout[:500]
    attrs = dict(re.findall(r'([\w-]+)="([^"]*)"', body.group(0)))
    assert attrs.get("data-images-loaded") == f"{n_img}/{n_img}", attrs
    assert attrs.get("data-images-ok") == "true" and attrs.get("data-js-errors") == "0", attrs
    for sid in ("overview", "warnings", "decomposition", "classify", "sfm", "training", "timings", "eval"):
        assert f'id="{sid}"' in dom.stdout

    assert png.is_file(), dom.stderr[-2000:]
    img = cv2.imread(str(png), cv2.IMREAD_COLOR)
    assert img.shape[:2] == (2000, 1280)
    assert img.astype(np.float64).std() > 20  # a blank (or error) page is nearly uniform
    # the header band is the report's dark header colour (#263238), i.e. our page rendered
    assert np.abs(img[10, 640].astype(int) - (0x38, 0x32, 0x26)).max() < 12
