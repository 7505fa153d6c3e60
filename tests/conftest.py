"""Shared fixtures. Data tests read DSHGS_DATA (default ../shared/data beside the repo)."""
import os
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch: see lib/dshgs/cli.py
# One thread per test process (torch, our kernel, OpenMP; subprocesses inherit it): two xdist
# workers on two cores are the parallelism, and one thread makes training and COLMAP
# bit-reproducible, so no test passes or fails with the machine's load. The threaded paths
# are tested on purpose where it matters (test_raster_reference, test_sfm_determinism).
os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("DSHGS_DATA", REPO.parent / "shared" / "data"))
# Tests see no installed models, whatever `make setup` fetched here, so the masks backend `auto`
# picks the same backend on every machine; a data test that wants the real ISNet model sets
# DSHGS_MODELS back to INSTALLED_MODELS ("" = the default ~/.cache/dshgs/models).
INSTALLED_MODELS = os.environ.get("DSHGS_MODELS", "")
os.environ["DSHGS_MODELS"] = str(REPO / "tests" / "no-models-installed")


def data_path(*parts: str) -> Path:
    """A path under the shared data folder, or skip the test with the reason."""
    p = DATA.joinpath(*parts)
    if not p.exists():
        pytest.skip(f"{p} absent: set DSHGS_DATA to the shared data folder (../shared/data) to run this test")
    return p


@pytest.fixture
def tiny_frames(tmp_path) -> Path:
    """A folder of 3 small RGB PNG frames."""
    import cv2

    d = tmp_path / "frames_in"
    d.mkdir()
    rng = np.random.default_rng(0)
    for i in range(3):
        cv2.imwrite(str(d / f"{i:05d}.png"), rng.integers(0, 255, (24, 32, 3), dtype=np.uint8))
    return d


@pytest.fixture
def one_thread():
    """torch on one thread for the test (small tensors: one thread is faster, and far
    faster on a loaded machine); the previous count is restored after."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
