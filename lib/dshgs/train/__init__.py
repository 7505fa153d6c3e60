"""Training of the static Gaussian model (stage 05, paper §3.3).

    cameras.py       04_sfm cameras in the normalised frame (Normalization, Cameras, load_cameras)
    data.py          frames, static-pixel weights, the SfM points
    losses.py        masked L1 + masked D-SSIM (differentiable; masked pixels are inert)
    static.py        the training loop (TrainConfig, TrainData, train_static)
    outputs.py       world-unit model for the PLY, per-frame metrics, curves plot
    run.py           stage 05 end to end (run_static)
    ground_truth.py  stage 05 inputs made from a synth scene's ground truth (tests, bench)

Import the submodules directly; this package imports nothing heavy itself.
"""
