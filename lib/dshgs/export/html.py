"""Small HTML building blocks for report.html: escaped text, tables, inline images.

Every image is a data: URI (base64 PNG or JPEG), so the page is one self-contained file.
"""
from __future__ import annotations

import base64
import html
import math
from pathlib import Path

import cv2
import numpy as np

THUMB_WIDTH = 320  # px: decomposition thumbnails are at most this wide
THUMB_MIN_WIDTH = 160  # px: smaller images are enlarged (nearest) to at least this


def esc(v) -> str:
    return html.escape(str(v), quote=True)


def fmt(v, digits: int = 3) -> str:
    """A number for a table cell: None -> 'n/a', floats rounded, ints as they are."""
    if v is None:
        return "n/a"
    if isinstance(v, bool):
        return str(v).lower()
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        if v != 0 and (abs(v) < 10 ** -digits or abs(v) >= 1e6):
            return f"{v:.{digits}g}"
        return f"{v:.{digits}f}"
    return str(v)


def table(header: list[str], rows: list[list], cls: str = "") -> str:
    """A <table>; cells are escaped unless they are `Raw`."""
    def cell(v, tag):
        return f"<{tag}>{v.html if isinstance(v, Raw) else esc(v)}</{tag}>"

    head = "".join(cell(h, "th") for h in header)
    body = "".join("<tr>" + "".join(cell(v, "td") for v in r) + "</tr>" for r in rows)
    return f'<table class="{esc(cls)}"><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>'


class Raw:
    """Already-built HTML for a table cell."""

    def __init__(self, html_text: str):
        self.html = html_text


def missing(text: str) -> str:
    """A visible 'this is absent and why' box."""
    return f'<div class="missing">{esc(text)}</div>'


def img_data(data: bytes, mime: str, alt: str, width: int | None = None, cls: str = "") -> str:
    w = f' width="{int(width)}"' if width else ""
    b64 = base64.b64encode(data).decode("ascii")
    return f'<img class="{esc(cls)}" alt="{esc(alt)}"{w} src="data:{mime};base64,{b64}">'


def img_file(path: Path, alt: str, max_width: int | None = None) -> str:
    """A PNG/JPEG file inline (re-encoded smaller when wider than max_width)."""
    path = Path(path)
    if max_width:
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if img is not None and img.shape[1] > max_width:
            return img_array(img, alt, max_width, bgr=True, fmt_ext=".png", cls="art")
    mime = "image/png" if path.suffix.lower() == ".png" else "image/jpeg"
    return img_data(path.read_bytes(), mime, alt, cls="art")


def img_array(img: np.ndarray, alt: str, max_width: int = THUMB_WIDTH, bgr: bool = False,
              fmt_ext: str = ".jpg", cls: str = "") -> str:
    """uint8 [H,W,3] (RGB unless bgr) inline, downscaled (area) to at most max_width."""
    if not bgr:
        img = img[:, :, ::-1]
    if img.shape[1] > max_width:
        h = max(1, round(img.shape[0] * max_width / img.shape[1]))
        img = cv2.resize(img, (max_width, h), interpolation=cv2.INTER_AREA)
    elif img.shape[1] < THUMB_MIN_WIDTH:  # a tiny frame: enlarge by a whole factor, pixels stay sharp
        k = -(-THUMB_MIN_WIDTH // img.shape[1])
        img = cv2.resize(img, (img.shape[1] * k, img.shape[0] * k), interpolation=cv2.INTER_NEAREST)
    params = [cv2.IMWRITE_JPEG_QUALITY, 88] if fmt_ext == ".jpg" else []
    ok, buf = cv2.imencode(fmt_ext, np.ascontiguousarray(img), params)
    if not ok:
        raise ValueError(f"cannot encode an image for {alt!r}")
    return img_data(buf.tobytes(), "image/jpeg" if fmt_ext == ".jpg" else "image/png", alt, cls=cls)


STYLE = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;margin:0;color:#222;background:#fafafa}
header{background:#263238;color:#fff;padding:16px 24px}
header h1{margin:0 0 4px 0;font-size:22px}
header .meta{font-size:13px;opacity:.85}
nav{padding:8px 24px;background:#eceff1;font-size:14px}
nav a{margin-right:14px;color:#1565c0;text-decoration:none}
section{padding:8px 24px 20px 24px;border-bottom:1px solid #ddd}
h2{font-size:19px;margin:16px 0 8px 0}
h3{font-size:15px;margin:12px 0 6px 0}
table{border-collapse:collapse;font-size:13px;margin:6px 0}
th,td{border:1px solid #ccc;padding:3px 7px;text-align:left;vertical-align:top}
th{background:#eceff1}
td.num{text-align:right}
.grid td{padding:2px;border:none;text-align:center;font-size:12px}
.grid img{display:block;max-width:100%}
.missing{display:inline-block;padding:10px 12px;margin:4px 0;border:1px dashed #b0bec5;color:#607d8b;
 background:#fff;font-size:13px;max-width:300px}
.warn li{margin:2px 0}
.warn .w{color:#e65100}
.ok{color:#2e7d32}
img.plot{max-width:100%;height:auto}
img.art{max-width:min(100%,900px);max-height:560px;width:auto;height:auto;display:block;margin:4px 0}
.small{font-size:12px;color:#555}
"""

# Sets <body data-images-loaded="k/n" data-images-ok="true|false"> once the page has loaded,
# so a headless browser (and a person in the dev tools) can check every image decoded.
IMAGE_CHECK_SCRIPT = """
<script>
window.__reportErrors = [];
window.addEventListener('error', function (e) { window.__reportErrors.push(String(e.message || e)); });
window.addEventListener('load', function () {
  var imgs = Array.prototype.slice.call(document.images);
  var ok = imgs.filter(function (i) { return i.complete && i.naturalWidth > 0; });
  document.body.setAttribute('data-images-loaded', ok.length + '/' + imgs.length);
  document.body.setAttribute('data-images-ok', String(ok.length === imgs.length));
  document.body.setAttribute('data-js-errors', String(window.__reportErrors.length));
});
</script>
"""


def page(title: str, header_html: str, nav: list[tuple[str, str]], sections: list[str]) -> str:
    links = "".join(f'<a href="#{esc(i)}">{esc(t)}</a>' for i, t in nav)
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\"><title>{esc(title)}</title>"
            f"<style>{STYLE}</style></head><body>\n<header>{header_html}</header>\n<nav>{links}</nav>\n"
            + "\n".join(sections) + "\n" + IMAGE_CHECK_SCRIPT + "</body></html>\n")


def section(sid: str, title: str, body: str) -> str:
    return f'<section id="{esc(sid)}"><h2>{esc(title)}</h2>\n{body}\n</section>'
