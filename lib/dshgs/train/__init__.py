"""What both trainers (stage 05 in `dshgs.static`, stage 06 in `dshgs.dynamic`) share.

    cameras.py   04_sfm cameras in the normalised frame (Normalization, Cameras, load_cameras)
    inputs.py    frames, the final dynamic masks, static-pixel weights, the SfM points
    losses.py    masked L1 + masked D-SSIM (differentiable; masked pixels are inert)
    holdout.py   the hold-out rule (every k-th frame kept for evaluation)
    budget.py    the steps a run plans (planned_iterations)

Import the submodules directly; this package imports nothing heavy itself.
"""
