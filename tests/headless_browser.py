"""The headless browser the browser tests drive (report.html, `dshgs view`): Debian's chromium,
which CI installs with apt (.ci/run). Where none is installed, the test asking is skipped with
the reason."""
import shutil

import pytest


def chromium() -> str:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        path = shutil.which(name)
        if path:
            return path
    pytest.skip("chromium not installed (CI installs Debian's chromium with apt: .ci/run); "
                "the browser tests need it")
