"""The synthetic scenes: geometry, textures, light, and the camera and object paths.

World frame: x right, y forward (away from the starting camera), z up, metres; the
ground is z = 0. The courtyard is a room 16 m wide (x in [-8, 8]) and 30 m deep
(y in [-16, 14]) with textured ground and four walls (open to the sky, but every
ray that is not exactly vertical hits a wall), three static boxes, and, depending
on the scene, up to two moving boxes.

Motion is a function of the path parameter s in [0, 1] (s = i / (frames - 1)), so a
scene with fewer frames samples the same paths more coarsely. The seed draws the
textures and colours only; geometry and motion are fixed by the scene name.

Hard cases for the motion classifier (motion-notes.md), same room and light:
  parallel  the courtyard's camera (dolly and pan); a box slides exactly along the camera's
            horizontal travel at half its speed, so every frame pair sees it move along its
            epipolar lines (a two-view test cannot see it); the orbiter moves as usual.
  parallax  the camera dollies sideways without turning, 2.5 m past two small static blocks
            ("rocks") that sweep across the view (strong parallax); only the orbiter moves.
  street    a wide lens (focal 0.67 x the width, ~74 deg) driving 10 m down the
            room, the static boxes parked along it: a car ahead drives away in the camera's
            lane (its motion is along the epipolar lines through the epipole at the image
            centre) and a car in the other lane comes towards the camera.
  openair   the still scene with walls OPENAIR_WALL_M high under a clear sky: a uniform,
            textureless colour at infinity over the top of every frame. Nothing moves;
            the sky gives no matches to judge, and that must never read as motion.
  rigidbox  the courtyard's camera; a textured box ("cart") slides 4.5 m across the ground
            turning 60 deg (a rigid mover), and beside it a "blob": a base that squashes and
            stretches in place (per-frame half extents) with a head swaying and turning on it
            (a part, `part_of`): a non-rigid mover. The rigidity fit's case
            (motion/rigidity.py): one SE(3) per frame explains the cart, none the blob.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from ..errors import DshgsError
from .geometry import intrinsics, look_at, yaw_pose
from .textures import LATTICE, Texture, random_texture

SCENES = ("courtyard", "still", "tripod", "parallel", "parallax", "street", "openair", "rigidbox")
FPS = 10.0
HFOV_DEG = 60.0
STREET_FOCAL = 0.67  # x the width: the wide lens of a dash or phone camera (~74 deg across)
# Direction *towards* the light (world, unit): 35 degrees up on the left, a little
# behind the camera, so shadows fall to the right of the objects (about 1.3 times
# their height long), beside them in the view instead of hidden behind them.
OPENAIR_WALL_M = 3.0  # the openair scene's wall height (metres)
SKY_RGB = np.array([0.55, 0.70, 0.90])  # its clear sky: one flat colour, no texture at all
LIGHT = np.array([-0.8, -0.15, 0.6]) / np.linalg.norm([-0.8, -0.15, 0.6])
AMBIENT = 0.45  # radiance = albedo * (AMBIENT + DIFFUSE * max(n . light, 0) * lit)
DIFFUSE = 0.9


@dataclass
class Plane:
    """A textured plane: points p with (p - point) . normal = 0, up to z <= z_max.

    normal [3] faces into the room (towards the camera); u_axis, v_axis [3] span the
    plane and define texture coordinates (metres from `point`). z_max: a wall's height
    (inf: the plane is infinite; above it a ray goes on, to the sky).
    """

    name: str
    point: np.ndarray
    normal: np.ndarray
    u_axis: np.ndarray
    v_axis: np.ndarray
    texture: Texture
    z_max: float = float("inf")


@dataclass
class Box:
    """A textured oriented box, |p_local| <= half, with a pose per frame.

    half [3]: half extents (metres). poses [F,4,4]: object_to_world per frame (a static
    box has F = 1, the same pose in every frame). The texture is in the box frame,
    so it moves rigidly with the box. halves [F,3]: per-frame half extents of a box
    that deforms (None: `half` in every frame); its texture stays in box-frame metres.
    part_of: the name of the mover this box is a part of (the matches' instances merge them).
    """

    name: str
    half: np.ndarray
    poses: np.ndarray
    texture: Texture
    moving: bool = False
    halves: np.ndarray | None = None
    part_of: str | None = None  # the mover this box is a part of (one object, one instance)

    def pose(self, frame: int) -> np.ndarray:
        return self.poses[0] if len(self.poses) == 1 else self.poses[frame]

    def half_at(self, frame: int) -> np.ndarray:
        return self.half if self.halves is None else self.halves[frame]

    def at(self, frame: int) -> "Box":
        """This box as it is in `frame` (one pose, that frame's half extents)."""
        return Box(self.name, self.half_at(frame), self.pose(frame)[None], self.texture, self.moving)


@dataclass
class SceneSpec:
    """Everything needed to render every frame of a scene.

    K [3,3] (COLMAP pixel convention); world_to_camera [F,4,4] (OpenCV axes);
    light [3] unit direction towards the light (world).
    """

    name: str
    seed: int
    width: int
    height: int
    fps: float
    K: np.ndarray
    world_to_camera: np.ndarray
    light: np.ndarray
    ambient: float
    diffuse: float
    planes: list[Plane]
    static_boxes: list[Box]
    movers: list[Box] = field(default_factory=list)
    sky: np.ndarray | None = None  # RGB [3] in [0,1] of a ray that hits nothing (None: black)

    @property
    def frames(self) -> int:
        return len(self.world_to_camera)


def build_scene(name: str, frames: int = 40, size: tuple[int, int] = (256, 144),
                seed: int = 0, focal: float | None = None) -> SceneSpec:
    """The scene `name` (one of SCENES) with `frames` frames of size (width, height).
    focal: the lens as a multiple of the width (0.6: a wide phone or dash camera), in place
    of the scene's own (HFOV_DEG; street: STREET_FOCAL)."""
    if name not in SCENES:
        raise DshgsError(f"synth: unknown scene {name!r}; use one of {', '.join(SCENES)}")
    if int(frames) < 1:
        raise DshgsError(f"synth: --frames must be at least 1, got {frames}")
    width, height = (int(size[0]), int(size[1]))
    if width < 2 or height < 2:
        raise DshgsError(f"synth: --size must be at least 2x2, got {width}x{height}")
    if int(seed) < 0:
        raise DshgsError(f"synth: --seed must be 0 or more, got {seed}")
    if focal is not None and not 0.1 <= float(focal) <= 10.0:
        raise DshgsError(f"synth: --focal is a multiple of the width in [0.1, 10], got {focal}")
    frames = int(frames)
    s = np.linspace(0.0, 1.0, frames) if frames > 1 else np.zeros(1)

    rng = np.random.default_rng([int(seed), 20240601])
    table = rng.uniform(0.0, 1.0, size=(LATTICE, LATTICE))
    planes = _room(rng, table)
    static_boxes = _static_boxes(rng, table)
    movers = _movers(rng, table, s, count={"courtyard": 2, "still": 0, "tripod": 1, "parallel": 2,
                                           "parallax": 2, "street": 0, "openair": 0,
                                           "rigidbox": 0}[name])
    sky = None
    if name == "openair":
        planes = [p if p.name == "ground" else replace(p, z_max=OPENAIR_WALL_M) for p in planes]
        sky = SKY_RGB.copy()
    if name == "parallel":
        movers = [_parallel_mover(rng, table, s), movers[1]]
    elif name == "parallax":
        movers = movers[1:]
        static_boxes = static_boxes + _rocks(rng, table)
    elif name == "rigidbox":
        movers = _rigidbox_movers(rng, table, s)
    elif name == "street":
        movers = _street_cars(rng, table, s)
        static_boxes = static_boxes + _parked(rng, table)
    hfov = HFOV_DEG
    if name == "street":
        hfov = float(np.degrees(2 * np.arctan(0.5 / STREET_FOCAL)))
        w2c = np.stack([_street_camera(si) for si in s])
    elif name == "parallax":
        w2c = np.stack([_dolly_camera(si) for si in s])
    elif name == "tripod":
        # centred on the slider's path so it stays in view from start to end
        w2c = np.repeat(look_at([-0.75, -6.5, 1.6], [-0.75, 3.0, 0.7])[None], frames, axis=0)
    else:
        w2c = np.stack([_courtyard_camera(si) for si in s])
    if focal is not None:
        hfov = float(np.degrees(2 * np.arctan(0.5 / float(focal))))
    return SceneSpec(name=name, seed=int(seed), width=width, height=height, fps=FPS,
                     K=intrinsics(width, height, hfov), world_to_camera=w2c,
                     light=LIGHT.copy(), ambient=AMBIENT, diffuse=DIFFUSE, planes=planes,
                     static_boxes=static_boxes, movers=movers, sky=sky)


def _courtyard_camera(s: float) -> np.ndarray:
    """Sideways (5 m) and forward (2 m) dolly with a little bob, looking at a target
    that itself pans, so the view both translates (parallax) and rotates (~30 deg yaw)."""
    eye = np.array([-2.5 + 5.0 * s, -7.0 + 2.0 * s, 1.6 + 0.1 * np.sin(2 * np.pi * s)])
    target = np.array([-0.4 + 0.8 * s, 3.0, 0.7])
    return look_at(eye, target)


def _parallel_mover(rng: np.random.Generator, table: np.ndarray, s: np.ndarray) -> Box:
    """A box sliding along the courtyard camera's horizontal travel (eye from (-2.5, -7) to
    (2.5, -5)) at half its speed, 6 m ahead of it, without turning: its motion lies in
    the epipolar planes of every pair (up to the camera's 0.1 m bob)."""
    tex = random_texture(rng, table, kind="tiles", cell=0.25, hue=0.1)  # orange
    half = np.array([0.6, 0.5, 0.5])
    start = np.array([-3.0, -1.0])
    travel = 0.5 * np.array([5.0, 2.0])  # half the camera's horizontal displacement
    yaw = float(np.arctan2(travel[1], travel[0]))
    poses = np.stack([yaw_pose(np.array([*(start + travel * si), half[2]]), yaw) for si in s])
    return Box("parallel_box", half, poses, tex, moving=True)


def _rigidbox_movers(rng: np.random.Generator, table: np.ndarray, s: np.ndarray) -> list[Box]:
    """cart: a box sliding 4.5 m diagonally in the foreground while it turns 60 degrees
    about z (rigid). blob: one object of two parts (`part_of`), a base whose half extents
    pulse (width and depth out of phase with the height, +-25 %) and a head on it that
    sways +-0.35 m sideways and turns +-25 deg: articulated and deforming, so no single
    SE(3) maps it from one frame to the next (a person's or an animal's kind of motion)."""
    cart_tex = random_texture(rng, table, kind="tiles", cell=0.25, hue=0.1)    # orange
    blob_tex = random_texture(rng, table, kind="stripes", cell=0.2, hue=0.75)  # purple
    cart_half = np.array([0.6, 0.4, 0.45])
    cart = np.stack([yaw_pose(np.array([-3.0 + 4.5 * si, 0.5 + 1.0 * si, cart_half[2]]),
                              0.2 + np.radians(60.0) * si) for si in s])
    base = np.array([0.55, 0.55, 0.45])
    phase = 2 * np.pi * 1.5 * s
    halves = np.stack([base * [1 + 0.25 * np.sin(p), 1 + 0.25 * np.sin(p), 1 - 0.25 * np.sin(p)]
                       for p in phase])
    body = np.stack([yaw_pose(np.array([2.2, 5.0, h[2]]), 0.4) for h in halves])
    head_half = np.array([0.35, 0.35, 0.35])
    head = np.stack([yaw_pose(np.array([2.2 + 0.35 * np.sin(p), 5.0, 2 * h[2] + head_half[2]]),
                              0.4 + np.radians(25.0) * np.sin(p)) for p, h in zip(phase, halves)])
    return [Box("cart", cart_half, cart, cart_tex, moving=True),
            Box("blob", base, body, blob_tex, moving=True, halves=halves),
            Box("blob_head", head_half, head, blob_tex, moving=True, part_of="blob")]


def _rocks(rng: np.random.Generator, table: np.ndarray) -> list[Box]:
    """Two small static blocks 2.5-3 m in front of the dolly's path (parallax scene)."""
    specs = [("rock_left", (-1.3, -4.3), (0.35, 0.3, 0.55), 0.4),
             ("rock_right", (1.1, -4.5), (0.3, 0.35, 0.7), -0.3)]
    return [Box(name, np.asarray(half, float),
                yaw_pose(np.array([cx, cy, half[2]]), yaw)[None],
                random_texture(rng, table, kind="bricks", cell=0.12))
            for name, (cx, cy), half, yaw in specs]


def _dolly_camera(s: float) -> np.ndarray:
    """Sideways dolly (4 m along x), looking straight ahead and a little down, no turn."""
    eye = np.array([-2.0 + 4.0 * s, -7.0, 1.3])
    return look_at(eye, eye + np.array([0.0, 10.0, -0.6]))


def _street_camera(s: float) -> np.ndarray:
    """Driving 10 m forward along y at 1.3 m height in the right lane, looking ahead and a
    little down, with a slight sway (a real car is not on rails): 0.15 m sideways, and the
    car's heading follows its path as a car's does (yaw atan(dx/dy), +-2.7 deg). A camera
    that never turns would leave its focal undetermined (sfm/focal_profile.py)."""
    eye = np.array([1.2 + 0.15 * np.sin(np.pi * s), -13.0 + 10.0 * s, 1.3])
    yaw = np.arctan2(0.15 * np.pi * np.cos(np.pi * s), 10.0)  # heading from +y towards +x
    c, si = np.cos(yaw), np.sin(yaw)
    ahead = np.array([-0.05, 10.0, -0.8])
    look = np.array([c * ahead[0] + si * ahead[1], -si * ahead[0] + c * ahead[1], ahead[2]])
    return look_at(eye, eye + look)


def _street_cars(rng: np.random.Generator, table: np.ndarray, s: np.ndarray) -> list[Box]:
    """Ahead: a car in the camera's lane, 6 m in front at the start, driving away at 1.4 x
    the camera's speed (the gap grows from 6 to 10 m). Oncoming: a car in the left lane
    from 14 m ahead, driving towards the camera at its speed (they pass at s ~ 0.7)."""
    half = np.array([0.8, 1.9, 0.7])  # a car's footprint, long along y (the road)
    ahead_tex = random_texture(rng, table, kind="tiles", cell=0.3, hue=0.0)      # red
    oncoming_tex = random_texture(rng, table, kind="stripes", cell=0.25, hue=0.6)  # blue
    ahead = np.stack([yaw_pose(np.array([1.2, -7.0 + 14.0 * si, half[2]]), 0.0) for si in s])
    oncoming = np.stack([yaw_pose(np.array([-1.6, 1.0 - 10.0 * si, half[2]]), np.pi) for si in s])
    return [Box("car_ahead", half, ahead, ahead_tex, moving=True),
            Box("car_oncoming", half, oncoming, oncoming_tex, moving=True)]


def _parked(rng: np.random.Generator, table: np.ndarray) -> list[Box]:
    """Parked cars along both kerbs (static, near the camera's path: strong parallax)."""
    specs = [("parked_right_1", (3.6, -8.0)), ("parked_right_2", (3.6, -1.5)),
             ("parked_left_1", (-4.4, -6.0)), ("parked_left_2", (-4.4, -1.0))]
    half = np.array([0.8, 1.9, 0.7])
    return [Box(name, half, yaw_pose(np.array([cx, cy, half[2]]), 0.0)[None],
                random_texture(rng, table, kind="bricks", cell=0.2))
            for name, (cx, cy) in specs]


def _room(rng: np.random.Generator, table: np.ndarray) -> list[Plane]:
    x, y, z = np.eye(3)
    specs = [  # name, point, inward normal, u axis, v axis, pattern, cell
        ("ground", [0, 0, 0], z, x, y, "tiles", 0.5),
        ("wall_back", [0, 14, 0], -y, x, z, "bricks", 0.6),
        ("wall_left", [-8, 0, 0], x, y, z, "bricks", 0.5),
        ("wall_right", [8, 0, 0], -x, y, z, "stripes", 0.35),
        ("wall_front", [0, -16, 0], y, x, z, "tiles", 0.6),
    ]
    return [Plane(name, np.asarray(p, float), n, u, v,
                  random_texture(rng, table, kind=kind, cell=cell))
            for name, p, n, u, v, kind, cell in specs]


def _static_boxes(rng: np.random.Generator, table: np.ndarray) -> list[Box]:
    specs = [  # name, centre (x, y), half extents, yaw
        ("crate", (-3.3, 3.0), (0.7, 0.7, 0.7), 0.35),
        ("block", (4.2, 8.5), (1.0, 0.8, 1.3), -0.25),
        ("pillar", (-1.5, 10.0), (0.45, 0.45, 2.0), 0.1),
    ]
    boxes = []
    for name, (cx, cy), half, yaw in specs:
        pose = yaw_pose(np.array([cx, cy, half[2]]), yaw)[None]
        boxes.append(Box(name, np.asarray(half, float), pose, random_texture(rng, table)))
    return boxes


def _movers(rng: np.random.Generator, table: np.ndarray, s: np.ndarray, count: int
            ) -> list[Box]:
    """Moving boxes on the ground, the first `count` of (slider, orbiter).

    Drawn after the static textures, so those are the same whatever the scene; both
    textures are drawn so the slider looks the same in `courtyard` and `tripod`.
    """
    slider_tex = random_texture(rng, table, kind="tiles", cell=0.3, hue=0.0)   # red
    orbiter_tex = random_texture(rng, table, kind="stripes", cell=0.2, hue=0.6)  # blue
    # slider: slides diagonally across the foreground, turning slowly
    slider_half = np.array([0.5, 0.5, 0.45])
    slider = np.stack([yaw_pose(np.array([-3.0 + 4.5 * si, 1.5 * si, slider_half[2]]),
                                0.3 + 0.5 * si) for si in s])
    # orbiter: drives three quarters of a circle in the middle ground, facing along it
    orbiter_half = np.array([0.55, 0.35, 0.6])
    theta = -0.5 * np.pi + 1.5 * np.pi * s
    orbiter = np.stack([yaw_pose(np.array([1.0 + 1.6 * np.cos(t), 4.5 + 1.6 * np.sin(t),
                                           orbiter_half[2]]), t + 0.5 * np.pi)
                        for t in theta])
    movers = [Box("slider", slider_half, slider, slider_tex, moving=True),
              Box("orbiter", orbiter_half, orbiter, orbiter_tex, moving=True)]
    return movers[:count]
