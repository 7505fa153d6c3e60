"""report.html of fake runs (tests/export_fakes.py): every section is there and
drawn from the artifacts, warnings carry the degenerate cases the stages logged, missing
stages are named, the metrics are the evaluation's, and the helpers are exact."""
import base64
import html as html_lib
import re
import shutil

import cv2
import numpy as np
import pytest

import export_fakes as F
from dshgs.eval.score_export import evaluate
from dshgs.export import plots
from dshgs.export.html import fmt
from dshgs.export.report import over_checkerboard, overlay_mask, sample_indices, write_report

SECTIONS = ("overview", "warnings", "decomposition", "classify", "sfm", "training", "timings", "eval", "videos")
DATA_URI = re.compile(r'<img[^>]*src="data:image/(png|jpeg);base64,([^"]+)"')


def section_html(html: str, sid: str) -> str:
    m = re.search(rf'<section id="{sid}">(.*?)</section>', html, re.S)
    assert m, f"section {sid} missing"
    return m.group(1)


def decoded_images(html: str) -> list[np.ndarray]:
    out = []
    for _, b64 in DATA_URI.findall(html):
        img = cv2.imdecode(np.frombuffer(base64.b64decode(b64), np.uint8), cv2.IMREAD_UNCHANGED)
        assert img is not None and img.size > 0
        out.append(img)
    return out


@pytest.fixture(scope="module")
def full(tmp_path_factory):
    return F.built(tmp_path_factory, "full")


def test_full_report_has_every_section_and_every_image_decodes(full):
    p, store, out, scene = full
    html = (out / "report.html").read_text()
    for sid in SECTIONS:
        section_html(html, sid)
    assert "has not run" not in html and "could not be drawn" not in html
    imgs = decoded_images(html)
    # 4 sampled frames x 5 columns, contact sheet, matches, densities, trajectory, curves, camera
    # corrections, timings, per-frame
    assert len(imgs) == 4 * 5 + 8 == html.count("<img ")
    deco = section_html(html, "decomposition")
    assert len(DATA_URI.findall(deco)) == 20
    assert [int(v) for v in re.findall(r"<td>frame (\d+)</td>", deco)] == sample_indices(F.FRAMES) == [0, 2, 3, 5]
    assert "http://" not in html and "https://" not in html  # self-contained


def test_warnings_carry_the_logged_degenerate_cases(full):
    p, store, out, scene = full
    warn = html_lib.unescape(section_html((out / "report.html").read_text(), "warnings"))
    # an undecided instance (too few matches) is no warning: no evidence is not motion
    assert "FAKE-UNDECIDED" not in warn
    for needle in ("FAKE-DEGENERATE", "FAKE-LOGWARN",
                   "1 of 6 frames not registered", "1 of 3 pairs were unusable",
                   "1 of 3 pairs had degenerate camera motion", "K guessed",
                   "from the 'fake' backend, not SAM2", "from the 'fake' matcher, not RoMa"):
        assert needle in warn, needle
    assert "essential, 300 inliers" not in warn  # an ordinary note is not a warning
    n = len(re.findall(r"<li>", warn))
    assert re.search(r"<h2>Warnings \((\d+)\)</h2>", warn).group(1) == str(n) == "8"


def test_metrics_timings_and_classification_are_the_artifacts(full):
    p, store, out, scene = full
    html = (out / "report.html").read_text()
    res = evaluate(out, scene)
    ev = section_html(html, "eval")
    assert f"<td>{fmt(res['background']['psnr'], 2)}</td>" in ev
    assert f"<td>{fmt(res['render']['psnr'], 2)}</td>" in ev
    assert "<td>masks J (mean IoU)</td><td>1.0000</td>" in ev
    assert "<td>5 / 6</td>" in ev
    tim = section_html(html, "timings")
    for s in p.steps:
        man = store.manifest(p.dataset, s.folder_name, s.key)
        assert f"<td>{s.name}</td><td>done</td><td>{s.key}</td><td>{fmt(man['wall_seconds'], 1)}</td>" in tim
    cls = section_html(html, "classify")
    assert "τ (tau_density) = <b>0.0100</b>" in cls and "2 of 4 instances dynamic" in cls
    assert "2 dynamic, 1 static, <b>1 undecided</b>" in cls
    assert "backend <b>fake</b>, 4 instances" in cls
    tr = section_html(html, "training")
    assert "<td>train.psnr</td><td>28.2500</td>" in tr and "<td>psnr</td><td>30.5000</td>" in tr
    # the cameras 05 moved most, from its metrics: frame 5 (0.6 deg, trained) first, frame 4 fitted
    rows = re.findall(r"<tr><td>(\d+)</td><td>(trained|fitted)</td><td>([0-9.]+)</td>", tr)
    assert rows[:2] == [("5", "trained", "0.600"), ("4", "fitted", "0.500")], rows
    assert "median rotation 0.200 deg (max 0.700)" in tr


def test_partial_report_names_every_stage_that_has_not_run(tmp_path_factory):
    p, store, out, scene = F.built(tmp_path_factory, "partial")
    html = (out / "report.html").read_text()
    assert "could not be drawn" not in html
    sfm, tr = section_html(html, "sfm"), section_html(html, "training")
    assert "stage 04_sfm has not run (no artifact yet)" in sfm
    assert "stage 05_static has not run" in tr and "stage 06_dynamic has not run" in tr
    deco = section_html(html, "decomposition")
    assert deco.count("stage 06_dynamic has not run") >= 4 * 3  # background, foreground, render cells
    assert len(DATA_URI.findall(deco)) == 4 * 2  # input and mask overlay
    assert "masks J (mean IoU)</td><td>1.0000" in section_html(html, "eval")
    decoded_images(html)


def test_strided_run_is_scored_against_the_right_frames_and_plots_fill_in(tmp_path_factory):
    """source.start=1 keeps frames 1..5: the report aligns the ground truth through the
    source options (a by-index `dshgs eval` against the raw scene does not); 03 without
    densities.png gets a plot drawn from scores.json; an odd SfM mode is a warning."""
    p, store, out, scene = F.built(tmp_path_factory, "offset", until="04_sfm",
                                   sets=["source.start=1", "04_sfm.null_frame=2", "04_sfm.mode=fixed-camera",
                                         "03_classify.densities_png=false"])
    html = (out / "report.html").read_text()
    ev = section_html(html, "eval")
    assert "masks J (mean IoU)</td><td>1.0000</td><td>5 frames" in ev
    assert "<td>4 / 5</td>" in ev
    m = re.search(r"pose rotation error \(deg\)</td><td>([^<]+)</td>", ev)
    assert float(m.group(1)) < 1e-6
    assert evaluate(out, scene)["masks"]["J"] < 0.99  # frame i against GT frame i: off by one
    assert "registration mode 'fixed-camera'" in html_lib.unescape(section_html(html, "warnings"))
    cls_imgs = decoded_images(section_html(html, "classify"))
    assert len(cls_imgs) == 3 and cls_imgs[-1].shape[1] >= 600  # contact, matches, drawn densities plot


def test_a_failing_section_is_reported_not_fatal(full, tmp_path, monkeypatch):
    p, store, out, scene = full
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)

    def broken(r):
        raise ValueError("curves are garbage")

    monkeypatch.setattr("dshgs.export.report._training", broken)
    write_report(copy, p, store, evaluate=False)
    html = (copy / "report.html").read_text()
    assert "this section could not be drawn: ValueError: curves are garbage" in section_html(html, "training")
    assert "could not be drawn: ValueError" in section_html(html, "warnings")
    assert "evaluation was not requested" in section_html(html, "eval")


# --------------------------------------------------------------------------- helpers
def test_parse_curves_reads_every_shape_alike():
    steps, loss, psnr = [0, 10, 20], [1.0, 0.5, 0.25], [10.0, 20.0, 30.0]
    want = {"loss": (steps, loss), "psnr": (steps, psnr)}
    shapes = [
        {"step": steps, "loss": loss, "psnr": psnr},
        {"loss": {"step": steps, "value": loss}, "psnr": {"step": steps, "value": psnr}},
        [{"step": s, "loss": a, "psnr": b} for s, a, b in zip(steps, loss, psnr)],
        {"curves": [{"iteration": s, "loss": a, "psnr": b} for s, a, b in zip(steps, loss, psnr)]},
    ]
    for obj in shapes:
        assert plots.parse_curves(obj) == want, obj
    # missing / non-finite values are dropped, not plotted as zero
    got = plots.parse_curves([{"step": 0, "loss": 1.0}, {"step": 1, "loss": float("nan")}, {"step": 2, "psnr": 9.0}])
    assert got == {"loss": ([0], [1.0]), "psnr": ([2], [9.0])}
    assert plots.parse_curves(None) == {} and plots.parse_curves({"note": "x"}) == {}
    png = plots.plot_curves({"05_static": want})
    assert cv2.imdecode(np.frombuffer(png, np.uint8), 1).shape[1] >= 800
    assert plots.plot_curves({"05_static": {"other": (steps, loss)}}) is None


def test_sample_indices():
    assert sample_indices(0) == [] and sample_indices(1) == [0] and sample_indices(3) == [0, 1, 2]
    assert sample_indices(100) == [0, 33, 66, 99]


def test_overlay_and_checkerboard_are_exact():
    rgb = np.full((20, 30, 3), 100, np.uint8)
    mask = np.zeros((20, 30), bool)
    mask[5:15, 10:20] = True
    out = overlay_mask(rgb, mask)
    inner = out[7:13, 12:18].astype(int)
    assert np.all(inner == np.array([np.uint8(0.45 * 100 + 0.55 * c) for c in (255, 40, 40)]))
    assert np.all(out[:3] == 100) and np.all(out[:, :8] == 100)  # away from the outline: unchanged
    assert np.all(out[5, 10:20] == (255, 255, 0))  # the outline
    rgba = np.zeros((16, 16, 4), np.uint8)
    rgba[..., :3] = (10, 20, 30)
    rgba[:8, :, 3] = 255
    comp = over_checkerboard(rgba, cell=8)
    assert np.all(comp[:8] == (10, 20, 30))
    assert np.all(comp[8:, :8] == 150) and np.all(comp[8:, 8:] == 200)


def test_fmt():
    assert fmt(None) == "n/a" and fmt(3) == "3" and fmt(0.5) == "0.500" and fmt(float("inf")) == "inf"
    assert fmt(1.5e-7) == "1.5e-07" and fmt(True) == "true" and fmt(32.5678, 2) == "32.57"
