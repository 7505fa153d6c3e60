"""`dshgs synth`: synthetic scenes with exact ground truth, from a small numpy ray caster.

Independent of the Gaussian rasterizer, so tests of later stages are not circular.

    generate(scene, out, frames=40, size=(256, 144), seed=0) -> Path   # writes the layout
    SCENES                                # courtyard, still, tripod, parallel, parallax, street, openair, rigidbox
    build_scene(...) -> SceneSpec; render_frame(spec, i) -> FrameRender   # in memory

Scenes: `courtyard` (moving camera with parallax, two moving boxes that cast shadows),
`still` (the same place and camera path, nothing else moves), `tripod` (fixed camera,
one moving box). See generate.py for the files written.
"""
from .generate import generate, scene_description
from .render import FrameRender, render_frame
from .scenes import SCENES, SceneSpec, build_scene

__all__ = ["SCENES", "FrameRender", "SceneSpec", "build_scene", "generate", "render_frame",
           "scene_description"]
