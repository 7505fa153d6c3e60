"""The motion verdict, in one room: which regions of a clip move, from geometry alone.

    twoview/    stage 03: each instance's matches against the frame pairs' epipolar geometry
                (paper §3.1, Eq. 1), then bias set, propagation and GrabCut edges
    multiview/  stage 04's verification of 03's regions against the first SfM's static scene
                over many frames (reprojection, depth order, ground contact), and the new masks

The DAG runs the two halves in stages 03 and 04 (the second needs 04's poses); the loop that
re-maps after the masks change is SfM's (dshgs.sfm.verified).
"""
