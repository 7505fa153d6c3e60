"""`dshgs view`: the reconstruction in the browser, on viser (nerfstudio's and gsplat's viewer).

    viewer = Viewer(load_hybrid(plan, store), host="127.0.0.1", port=7007)
    viewer.url            # where to point the browser
    viewer.set_time(3.0)  # what the time slider does (frame index)
    viewer.serve_forever()

The scene: the static Gaussians (05 plus 06's demoted ones) and the dynamic 4D Gaussians
sliced at the slider's time t (4DGS conditional Gaussians, p(t) >= 0.05, opacity x p(t)),
both as viser Gaussian splats (view-independent colour: the SH DC term, and for the dynamic
layer its value at t); the input cameras as frustums showing their frames. GUI: a time
slider (input frame index, fractional) with play / fps, and toggles for the static layer,
the dynamic layer and the cameras. Coordinates are the normalised frame the stages trained
in (a unit-ish scene), with "up" the mean up of the input cameras. viser's client is a
single bundled page served by the process itself, so it works offline.
"""
from __future__ import annotations

import contextlib
import io
import logging
import threading
import time

import numpy as np
import torch

from ..errors import DshgsError
from ..raster.sh import C0 as SH_C0
from ..gaussians4d.render import slice_with_rigid
from ..novelview.hybrid_scene import HybridScene

log = logging.getLogger("dshgs.view")
THUMB_SIDE = 160  # longer side of the frame shown in each camera frustum (pixels)


def splat_arrays(means: torch.Tensor, covars: torch.Tensor, opacities: torch.Tensor, sh: torch.Tensor
                 ) -> dict[str, np.ndarray]:
    """viser's add_gaussian_splats arrays: centers [N,3], covariances [N,3,3], rgbs [N,3]
    (0.5 + C0 * SH DC, clipped), opacities [N,1]."""
    rgb = (0.5 + SH_C0 * sh[:, 0]).clamp(0, 1)
    return {"centers": means.detach().float().numpy(), "covariances": covars.detach().float().numpy(),
            "rgbs": rgb.detach().float().numpy(), "opacities": opacities.detach().float().numpy()[:, None]}


class Viewer:
    """A viser server showing `scene` (see the module docstring)."""

    def __init__(self, scene: HybridScene, host: str = "127.0.0.1", port: int = 7007):
        try:
            import viser
        except ImportError as e:
            raise DshgsError("dshgs view needs viser (pip install viser, or pip install -e . again)") from e
        self.scene = scene
        try:
            with contextlib.redirect_stdout(io.StringIO()):  # viser's banner: `dshgs view` prints one line
                self.server = viser.ViserServer(host=host, port=port, verbose=False)
        except OSError as e:
            raise DshgsError(f"--port {port}: cannot listen on {host}:{port} ({e.strerror}); pick another "
                             "--port") from None
        self.host, self.port = host, int(self.server.get_port())
        self._lock = threading.Lock()
        self._dynamic_stale = False
        self._add_scene()
        self._add_gui()

    @property
    def url(self) -> str:
        host = "localhost" if self.host in ("0.0.0.0", "::") else self.host
        return f"http://{host}:{self.port}"

    # -- scene ------------------------------------------------------------------------
    def _add_scene(self) -> None:
        sc, server = self.scene, self.server
        R = sc.viewmats[:, :3, :3].double()
        up = -R[sc.registered][:, 1].mean(0)
        up = up / up.norm()
        server.scene.set_up_direction(tuple(up.tolist()))
        st = sc.static
        self.static = server.scene.add_gaussian_splats(
            "/static", **splat_arrays(st.means, st.covars, st.opacities, st.sh))
        self.dynamic = None
        self.frames_layer = server.scene.add_frame("/cameras", show_axes=False)
        fov = 2 * float(np.arctan2(sc.height / 2, float(sc.K[1, 1])))
        centers = torch.linalg.inv(sc.viewmats.double())[:, :3, 3]
        extent = float((centers - centers.mean(0)).norm(dim=1).max()) or 0.1
        self.frustum_scale = max(0.05 * extent, 0.02)
        for i in range(sc.n_frames):
            if not bool(sc.registered[i]):
                continue
            c2w = torch.linalg.inv(sc.viewmats[i].double()).numpy()  # OpenCV camera axes, as viser's frustums
            server.scene.add_camera_frustum(
                f"/cameras/{i:05d}", fov=fov, aspect=sc.width / sc.height, scale=self.frustum_scale,
                thickness=1.5, thickness_units="screen", color=(255, 140, 0),
                image=_thumbnail(sc.frames[i]), wxyz=_wxyz(c2w[:3, :3]), position=c2w[:3, 3])
        self.set_time(0.0)
        self._initial_view(up.numpy())

    def _initial_view(self, up: np.ndarray) -> None:
        """Each browser starts a little behind the mean input camera, looking at the focus
        point (the median depth of the static scene ahead of it)."""
        from ..novelview.paths import focus_point

        sc = self.scene
        center, focus, dist = focus_point(sc.viewmats[sc.registered].double().numpy(), sc.static.means.numpy())
        fwd = (focus - center) / max(np.linalg.norm(focus - center), 1e-12)
        eye = center - 0.35 * dist * fwd + 0.1 * dist * up

        @self.server.on_client_connect
        def _(client) -> None:
            client.camera.up_direction = tuple(up.tolist())
            client.camera.position = tuple(eye.tolist())
            client.camera.look_at = tuple(focus.tolist())

    def set_time(self, frame: float) -> int:
        """Show the dynamic layer at (fractional) input frame `frame`; returns its Gaussian count."""
        sc = self.scene
        with self._lock:
            if sc.dynamic is None:
                return 0
            s = slice_with_rigid(sc.dynamic, sc.time_of(frame))
            visible = self.dynamic.visible if self.dynamic is not None else True
            if not visible:  # a hidden layer is not re-sent: every new splat node makes each
                self._dynamic_stale = True  # browser re-sort all splats (static ones too)
                return int(s["means"].shape[0])
            self._dynamic_stale = False
            arrays = splat_arrays(s["means"], s["covars"], s["opacities"], s["sh"])
            if len(arrays["centers"]) == 0:  # viser wants at least one splat: a transparent one
                arrays = {"centers": np.zeros((1, 3), np.float32), "covariances": np.eye(3, dtype=np.float32)[None] * 1e-8,
                          "rgbs": np.zeros((1, 3), np.float32), "opacities": np.zeros((1, 1), np.float32)}
            self.dynamic = self.server.scene.add_gaussian_splats("/dynamic", **arrays, visible=visible)
            return int(s["index"].numel())

    # -- GUI --------------------------------------------------------------------------
    def _add_gui(self) -> None:
        gui, sc = self.server.gui, self.scene
        gui.configure_theme(show_share_button=False, control_width="medium")  # offline: no share link
        last = max(sc.n_frames - 1, 1)
        self.time_slider = gui.add_slider("time (frame)", min=0.0, max=float(last), step=0.1, initial_value=0.0)
        self.play = gui.add_checkbox("play", initial_value=False)
        self.fps = gui.add_slider("play fps", min=1.0, max=30.0, step=1.0, initial_value=float(min(sc.fps, 30.0)))
        self.show_static = gui.add_checkbox("static layer", initial_value=True)
        self.show_dynamic = gui.add_checkbox("dynamic layer", initial_value=sc.dynamic is not None,
                                             disabled=sc.dynamic is None)
        self.show_cameras = gui.add_checkbox("cameras", initial_value=True)
        gui.add_markdown(f"{sc.n_frames} frames, {len(sc.static)} static and "
                         f"{len(sc.dynamic) if sc.dynamic is not None else 0} dynamic Gaussians")

        @self.time_slider.on_update
        def _(_event) -> None:
            self.set_time(self.time_slider.value)

        @self.show_static.on_update
        def _(_event) -> None:
            self.static.visible = self.show_static.value

        @self.show_dynamic.on_update
        def _(_event) -> None:
            if self.dynamic is not None:
                self.dynamic.visible = self.show_dynamic.value
                if self.show_dynamic.value and self._dynamic_stale:  # catch up with the slider
                    self.set_time(self.time_slider.value)

        @self.show_cameras.on_update
        def _(_event) -> None:
            self.frames_layer.visible = self.show_cameras.value

    def step_play(self, dt: float) -> None:
        """Advance the slider by dt seconds of playback when `play` is on (wrapping)."""
        if self.play.value and self.scene.n_frames > 1:
            t = self.time_slider.value + dt * self.fps.value
            last = self.scene.n_frames - 1
            self.time_slider.value = round(t % last if t > last else t, 1)

    def serve_forever(self, tick: float = 0.1) -> None:
        while True:
            time.sleep(tick)
            self.step_play(tick)

    def stop(self) -> None:
        self.server.stop()


def _wxyz(R: np.ndarray) -> np.ndarray:
    from ..gaussians4d.demote import rotmat_to_quat

    return rotmat_to_quat(torch.from_numpy(np.asarray(R, np.float64)[None]))[0].numpy()


def _thumbnail(path) -> np.ndarray:
    import cv2

    from ..io import read_image

    img = read_image(path)
    s = THUMB_SIDE / max(img.shape[:2])
    if s < 1:
        img = cv2.resize(img, (max(1, round(img.shape[1] * s)), max(1, round(img.shape[0] * s))),
                         interpolation=cv2.INTER_AREA)
    return img
