"""Stage 06: 4D Gaussians for what moves over the frozen static layer (paper §3.2-3.3).

    config.py          DynamicConfig: every param, its default, doc and range (the stage's PARAMS)
    training_views.py  what 06 trains on: every frame, its mask and camera (DynamicScene, load_scene)
    train.py           the training loop (train_dynamic: init, background loss, densify, demote)
    outputs.py         dynamic.npz, the layers (render/, background/, foreground/, alpha/), metrics
    run.py             stage 06 end to end (run(inputs, out, cfg, ctx): the one contract, dshgs.stage)

The representation is `dshgs.gaussians4d`, the rasterizer `dshgs.raster`, the pieces shared
with stage 05 `dshgs.train`. Import the submodules directly; this imports nothing heavy.
"""
