"""Mask cleanup: holes, specks, slivers, dilation, with exact pixel counts."""
import numpy as np

from dshgs.motion.twoview.cleanup import clean_mask


def test_holes_specks_slivers_and_dilation():
    m = np.zeros((40, 40), bool)
    m[5:25, 5:25] = True
    m[10:12, 10:12] = False   # 4 px hole
    m[32:34, 32:34] = True    # 4 px speck
    m[25:38, 15] = True       # 1 px wide sliver hanging off the block
    out = clean_mask(m, hole_px=10, speck_px=10, sliver_px=1)
    expect = np.zeros_like(m)
    expect[5:25, 5:25] = True
    assert np.array_equal(out & ~expect, out & ~expect & (np.arange(40)[:, None] < 25 + 2))
    assert np.array_equal(out & expect, expect)  # block kept whole, hole filled
    assert (out & ~expect).sum() <= 2  # at most sliver_px + 1 pixels of the sliver's root
    # a big hole stays
    big = np.zeros((40, 40), bool)
    big[5:35, 5:35] = True
    big[10:20, 10:20] = False
    assert clean_mask(big, hole_px=50).sum() == 900 - 100
    # dilation by radius 1 uses the 3x3 cross: a 10x10 block gains 4 x 10 pixels
    blk = np.zeros((20, 20), bool)
    blk[5:15, 5:15] = True
    assert clean_mask(blk, dilate_px=1).sum() == 140
    assert not clean_mask(np.zeros((5, 5), bool), hole_px=9, speck_px=9, sliver_px=1,
                          dilate_px=2).any()
