"""GrabCut mask redrawing (grabcut.py) on a drawn scene with an exact answer, and its limits:
it moves edges inside the band, never creates or deletes a mover."""
import numpy as np

from dshgs.motion.twoview.grabcut import grabcut_refine
from dshgs.eval.metrics import jaccard


def _scene(h=96, w=128, seed=0):
    """A red disk (radius 20) on a green/blue noise background, and its exact mask."""
    rng = np.random.default_rng(seed)
    img = np.zeros((h, w, 3), np.uint8)
    img[..., 1] = rng.integers(90, 170, (h, w))
    img[..., 2] = rng.integers(90, 170, (h, w))
    yy, xx = np.mgrid[:h, :w]
    disk = (xx - 64) ** 2 + (yy - 48) ** 2 <= 20 ** 2
    img[disk] = np.c_[rng.integers(180, 240, disk.sum()), rng.integers(0, 40, disk.sum()),
                      rng.integers(0, 40, disk.sum())]
    return img, disk, yy, xx


def test_a_shifted_leaky_mask_snaps_to_the_object():
    img, disk, yy, xx = _scene()
    rough = ((xx - 69) ** 2 + (yy - 48) ** 2 <= 20 ** 2)  # 5 px to the right ...
    rough[40:56, 84:92] = True                            # ... with a leak into the background
    assert jaccard(rough, disk) < 0.75
    # the core (eroded by 6 > the 5 px shift) is all disk; the disk is inside the band
    out = grabcut_refine(rough, img, sure_px=6, band_px=8)
    assert jaccard(out, disk) > 0.97
    # nothing is added farther than the band from the rough mask
    far = np.ones_like(rough)
    for dy in range(-8, 9):
        for dx in range(-8, 9):
            far &= ~np.roll(np.roll(rough, dy, 0), dx, 1)
    assert not (out & far).any()
    assert np.array_equal(out, grabcut_refine(rough, img, sure_px=6, band_px=8))  # seeded


def test_the_core_stays_and_nothing_appears_away_from_the_mask():
    img, disk, yy, xx = _scene(seed=1)
    # a mask on background only (a wrong verdict): the refinement must not delete it ...
    wrong = (xx - 20) ** 2 + (yy - 20) ** 2 <= 10 ** 2
    out = grabcut_refine(wrong, img, sure_px=3, band_px=6)
    core = (xx - 20) ** 2 + (yy - 20) ** 2 <= 6 ** 2
    assert out[core].all()
    # ... nor reach the disk, 30 px away
    assert not out[disk].any()


def test_masks_it_cannot_judge_come_back_unchanged():
    img, disk, _, _ = _scene()
    tiny = np.zeros_like(disk)
    tiny[10:14, 10:14] = True
    assert np.array_equal(grabcut_refine(tiny, img, sure_px=2, band_px=4), tiny)  # < min_px
    full = np.ones_like(disk)
    full[0, 0] = False
    assert np.array_equal(grabcut_refine(full, img, sure_px=2, band_px=4), full)  # no static
    assert np.array_equal(grabcut_refine(disk, img, sure_px=2, band_px=0), disk)  # band off
