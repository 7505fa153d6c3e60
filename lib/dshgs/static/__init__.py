"""Stage 05: static 3D Gaussian splatting on the static pixels (paper §3.3).

    config.py    StaticConfig: every param, its default, doc and range (the stage's PARAMS)
    train.py     the training loop (TrainData, train_static, render_frames)
    outputs.py   world-unit model for the PLY, per-frame metrics, curves plot
    run.py       stage 05 end to end (run(inputs, out, cfg, ctx): the one contract, dshgs.stage)

The representation is `dshgs.gaussians`, the rasterizer `dshgs.raster`, the pieces shared
with stage 06 `dshgs.train`. Import the submodules directly; this imports nothing heavy.
"""
