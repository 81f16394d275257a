"""Domain randomisation for the rendered datasets: a seeded scene spec from named distributions.

``draw_scene(seed, split)`` is a pure function of (seed, split): it returns a
``RandomScene`` (food appearance, lighting, background, tray, clutter, camera,
optics) that ``scene_style`` turns into the renderer's ``RenderStyle``,
``scene_dlo`` into the strip's colour and thickness, and ``scene_camera`` into a
``PinholeCamera`` framing a plane region.

Two splits:

- ``train``: the families and ranges the segmenter and regressor are trained on;
- ``holdout``: food texture families, food colour bands, background and tray
  families that ``train`` never draws (``HOLDOUT_*`` below, disjoint from
  ``TRAIN_*``), and its own seed stream, so a held-out set measures how
  perception does on appearances it has not seen. Camera, optics and light
  ranges are shared (they are physical ranges of a webcam cell, not families).

It is still our renderer (``drivers.sim.render``): a held-out set from it is a
harder test than the old protocol set, not a stand-in for real frames.
"""
from __future__ import annotations

import colorsys
import math
from dataclasses import asdict, dataclass, replace

import numpy as np

SPLITS = ("train", "holdout")
_SPLIT_ID = {"train": 11, "holdout": 29}     # separate seed streams per split

TRAIN_TEXTURES = ("plain", "stripes", "marbling", "speckle", "holes", "fat_edges", "skin")
HOLDOUT_TEXTURES = ("fibres", "mottled", "crust")
TRAIN_BACKGROUNDS = ("flat", "gradient", "noise", "checker", "wood")
HOLDOUT_BACKGROUNDS = ("fabric", "tiles")
TRAIN_TRAYS = ("plain", "brushed", "dark", "coloured")
HOLDOUT_TRAYS = ("board", "parchment")
LIGHTS = ("normal", "low", "specular", "coloured")

# food colour: hue bands in degrees (0-360). Off-profile colours are drawn in the train bands;
# the held-out bands are never drawn in training (green and blue-violet foods: herbs, coatings, dyes).
TRAIN_HUE_BANDS = ((0.0, 70.0), (160.0, 200.0), (300.0, 360.0))
HOLDOUT_HUE_BANDS = ((85.0, 145.0), (215.0, 285.0))
P_PROFILE_COLOUR = 0.4       # train: share of strips in a jittered profile colour


@dataclass(frozen=True)
class FoodLook:
    texture: str                       # one of the texture families
    color_bgr: tuple[int, int, int]    # the strip's base colour
    second_bgr: tuple[int, int, int]   # fat / skin / vein / speck colour
    scale: float                       # pattern period relative to the strip thickness
    amount: float                      # pattern strength (0..1)
    thickness_scale: float             # thickness relative to the profile's
    from_profile: bool                 # base colour is a jittered profile colour


@dataclass(frozen=True)
class Light:
    kind: str
    gain: tuple[float, float]
    tint_bgr: tuple[float, float, float]   # per-channel gain (coloured light)
    specular: float                        # highlight strength along the strip (0: matte)
    gradient: float


@dataclass(frozen=True)
class CameraSpec:
    min_distance: float        # m; moved back when the region does not fit
    fx_640: float              # focal length in px for a 640-px-wide image (scaled with the width)
    elevation: float           # rad, pitch down towards the tray
    azimuth: float             # rad, pan about the plane's vertical axis
    roll: float                # rad, about the optical axis
    dist: tuple[float, float, float, float, float]
    side: int


@dataclass(frozen=True)
class Optics:
    blur_sigma: float          # px, Gaussian defocus
    motion_px: float           # px, linear motion blur length (0: none)
    motion_angle: float        # rad
    noise_sigma: float         # grey levels
    jpeg_quality: int          # 0: no compression


@dataclass(frozen=True)
class RandomScene:
    split: str
    seed: int
    food: FoodLook
    light: Light
    background: str
    background_bgr: tuple[int, int, int]
    background2_bgr: tuple[int, int, int]
    tray: str
    tray_bgr: tuple[int, int, int]
    clutter: tuple[int, int]
    clutter_food_like: float   # share of clutter shapes in the strip's own colour
    camera: CameraSpec
    optics: Optics

    def to_dict(self) -> dict:
        return asdict(self)


def families(split: str) -> dict[str, tuple]:
    """The named families a split draws from."""
    _check_split(split)
    if split == "train":
        return {"texture": TRAIN_TEXTURES, "background": TRAIN_BACKGROUNDS, "tray": TRAIN_TRAYS,
                "hue_bands": TRAIN_HUE_BANDS}
    return {"texture": HOLDOUT_TEXTURES, "background": HOLDOUT_BACKGROUNDS, "tray": HOLDOUT_TRAYS,
            "hue_bands": HOLDOUT_HUE_BANDS}


def _check_split(split: str) -> None:
    if split not in SPLITS:
        from planning.validate import ConfigError

        raise ConfigError(f"randomize split: must be one of {', '.join(SPLITS)}, got {split!r}")


def hue_of_bgr(bgr) -> float:
    b, g, r = (float(v) / 255.0 for v in bgr)
    return 360.0 * colorsys.rgb_to_hsv(r, g, b)[0]


def in_bands(hue: float, bands) -> bool:
    return any(lo <= hue < hi for lo, hi in bands)


def _bgr_from_hsv(h_deg: float, s: float, v: float) -> tuple[int, int, int]:
    r, g, b = colorsys.hsv_to_rgb((h_deg % 360.0) / 360.0, s, v)
    return tuple(int(round(255 * c)) for c in (b, g, r))


def _hue_in(rng, bands) -> float:
    widths = np.array([hi - lo for lo, hi in bands])
    i = int(rng.choice(len(bands), p=widths / widths.sum()))
    lo, hi = bands[i]
    return float(rng.uniform(lo, hi))


def _colour_in_bands(rng, bands) -> tuple[int, int, int]:
    """A saturated-enough colour whose hue lies in the bands (so the split's colour is well defined)."""
    for _ in range(50):
        c = _bgr_from_hsv(_hue_in(rng, bands), float(rng.uniform(0.3, 0.95)), float(rng.uniform(0.3, 0.98)))
        if in_bands(hue_of_bgr(c), bands):      # rounding can move a hue across a band edge
            return c
    raise RuntimeError("no colour in the hue bands after 50 draws")


def food_colour(rng, split: str, profile_bgr) -> tuple[tuple[int, int, int], bool]:
    """(base colour, whether it is the jittered profile colour). Holdout never uses profile colours."""
    bands = families(split)["hue_bands"]
    if split == "train" and rng.random() < P_PROFILE_COLOUR:
        c = np.clip(np.asarray(profile_bgr, float) * rng.uniform(0.75, 1.2) + rng.normal(0, 12, 3), 0, 255)
        return tuple(int(v) for v in c), True
    return _colour_in_bands(rng, bands), False


def _second_colour(rng, texture: str, base) -> tuple[int, int, int]:
    base = np.asarray(base, float)
    if texture in ("fat_edges", "marbling", "fibres"):        # fat: pale, a little warm
        c = np.array([200, 215, 235], float) * rng.uniform(0.8, 1.1) + rng.normal(0, 10, 3)
    elif texture == "skin":                                   # silver, dark grey or brown skin
        c = np.array([[180, 180, 170], [70, 70, 75], [40, 70, 110]], float)[int(rng.integers(3))] \
            + rng.normal(0, 12, 3)
    elif texture == "crust":                                  # seared brown
        c = np.array([30, 55, 95], float) * rng.uniform(0.6, 1.3)
    else:                                                     # darker or lighter than the base
        c = base * (rng.uniform(0.4, 0.75) if rng.random() < 0.6 else rng.uniform(1.2, 1.6))
    return tuple(int(v) for v in np.clip(c, 0, 255))


def draw_food(rng, split: str, profile_bgr=(80, 140, 250)) -> FoodLook:
    tex = str(rng.choice(families(split)["texture"]))
    base, from_prof = food_colour(rng, split, profile_bgr)
    return FoodLook(texture=tex, color_bgr=base, second_bgr=_second_colour(rng, tex, base),
                    scale=float(rng.uniform(0.6, 4.0)), amount=float(rng.uniform(0.35, 1.0)),
                    thickness_scale=float(rng.uniform(0.7, 2.5)), from_profile=from_prof)


def draw_light(rng) -> Light:
    kind = str(rng.choice(LIGHTS, p=(0.4, 0.2, 0.2, 0.2)))
    gain = (0.35, 0.6) if kind == "low" else (0.8, 1.2)
    tint = (1.0, 1.0, 1.0)
    if kind == "coloured":
        t = rng.uniform(0.7, 1.25, 3)
        tint = tuple(float(v) for v in t / t.max() * 1.1)
    spec = float(rng.uniform(0.4, 0.9)) if kind == "specular" else float(rng.uniform(0.0, 0.15))
    return Light(kind, gain, tint, spec, float(rng.uniform(0.0, 0.45)))


def draw_camera(rng) -> CameraSpec:
    k1 = float(rng.uniform(-0.3, 0.1))
    return CameraSpec(min_distance=float(rng.uniform(0.3, 1.0)), fx_640=float(rng.uniform(500.0, 1000.0)),
                      elevation=float(rng.uniform(0.0, math.radians(15.0))),
                      azimuth=float(rng.uniform(-1.0, 1.0) * math.radians(15.0)),
                      roll=float(rng.uniform(-1.0, 1.0) * math.radians(15.0)),
                      dist=(k1, float(rng.uniform(-0.1, 0.1) * abs(k1) * 3), float(rng.normal(0, 0.002)),
                            float(rng.normal(0, 0.002)), 0.0),
                      side=1 if rng.random() < 0.5 else -1)


def draw_optics(rng) -> Optics:
    moving = rng.random() < 0.25
    return Optics(blur_sigma=float(rng.uniform(0.0, 2.0)), motion_px=float(rng.uniform(2.0, 7.0)) if moving else 0.0,
                  motion_angle=float(rng.uniform(0, math.pi)), noise_sigma=float(rng.uniform(0.5, 8.0)),
                  jpeg_quality=int(rng.integers(30, 96)) if rng.random() < 0.7 else 0)


def draw_scene(seed: int, split: str = "train", profile_bgr=(80, 140, 250)) -> RandomScene:
    """The scene spec for (seed, split); the same arguments give the same spec."""
    _check_split(split)
    rng = np.random.default_rng([_SPLIT_ID[split], int(seed)])
    fam = families(split)
    food = draw_food(rng, split, profile_bgr)
    bg = str(rng.choice(fam["background"]))
    tray = str(rng.choice(fam["tray"]))
    return RandomScene(
        split=split, seed=int(seed), food=food, light=draw_light(rng), background=bg,
        background_bgr=tuple(int(v) for v in rng.integers(15, 240, 3)),
        background2_bgr=tuple(int(v) for v in rng.integers(15, 240, 3)),
        tray=tray, tray_bgr=_tray_colour(rng, tray),
        clutter=(int(rng.integers(0, 4)), int(rng.integers(4, 14))),
        clutter_food_like=float(rng.uniform(0.1, 0.5)),
        camera=draw_camera(rng), optics=draw_optics(rng))


def _tray_colour(rng, tray: str) -> tuple[int, int, int]:
    if tray == "dark":
        g = int(rng.integers(25, 70))
        return tuple(int(np.clip(g + rng.integers(-8, 9), 0, 255)) for _ in range(3))
    if tray == "coloured":
        return _bgr_from_hsv(float(rng.uniform(0, 360)), float(rng.uniform(0.3, 0.8)), float(rng.uniform(0.4, 0.9)))
    if tray == "board":
        return tuple(int(v) for v in np.array([90, 150, 200]) * rng.uniform(0.7, 1.1))
    if tray == "parchment":
        return tuple(int(v) for v in np.array([200, 225, 235]) * rng.uniform(0.85, 1.05))
    g = int(rng.integers(150, 245))
    return tuple(int(np.clip(g + rng.integers(-20, 21), 0, 255)) for _ in range(3))


# ----------------------------------------------------------------------------- to the renderer

def scene_style(scene: RandomScene):
    """The renderer's RenderStyle for this scene."""
    from drivers.sim.render import RenderStyle

    f, li, op = scene.food, scene.light, scene.optics
    return RenderStyle(
        background_bgr=scene.background_bgr, background_jitter=15, clutter=scene.clutter,
        clutter_food_like=scene.clutter_food_like, texture=0.08, edge_shade=0.15,
        gain=li.gain, offset=(-12.0, 12.0), gradient=li.gradient,
        blur_sigma=(op.blur_sigma, op.blur_sigma), noise_sigma=(op.noise_sigma, op.noise_sigma),
        tray_bgr=scene.tray_bgr, draw_tray=True,
        texture_family=f.texture, second_bgr=f.second_bgr, pattern_scale=f.scale, pattern_amount=f.amount,
        specular=li.specular, light_tint=li.tint_bgr, background_family=scene.background,
        background2_bgr=scene.background2_bgr, tray_family=scene.tray,
        motion_blur=(op.motion_px, op.motion_angle), jpeg_quality=op.jpeg_quality)


def scene_dlo(scene: RandomScene, dlo):
    """The strip in this scene's colour and thickness (other fields, the mechanics, unchanged)."""
    return replace(dlo, color_bgr=tuple(int(v) for v in scene.food.color_bgr),
                   thickness=float(dlo.thickness) * scene.food.thickness_scale)


def _rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def scene_camera(spec: CameraSpec, region, width: int = 640, height: int = 480, margin: float = 1.1):
    """A webcam framing ``region`` (xmin, xmax, ymin, ymax in the plane) with the spec's pose and lens.

    The camera stands at least ``min_distance`` away (farther when the region would not fit),
    pitched by ``elevation``, panned by ``azimuth`` about the vertical through the region's
    centre and rolled about its optical axis.
    """
    from drivers.camera_model import PinholeCamera, looking_at_plane

    fx = spec.fx_640 * width / 640.0
    base = looking_at_plane(region, width=width, height=height, fx=fx, distance=spec.min_distance,
                            elevation=spec.elevation, side=spec.side, margin=margin * 1.15, dist=spec.dist)
    T = base.plane_to_camera
    R, t = T[:3, :3], T[:3, 3]
    centre = -R.T @ t
    xmin, xmax, ymin, ymax = (float(v) for v in region)
    p0 = np.array([0.5 * (xmin + xmax), 0.5 * (ymin + ymax), 0.0])
    Ry = _rot_y(spec.azimuth)
    c2 = p0 + Ry @ (centre - p0)
    R2 = _rot_z(spec.roll) @ R @ Ry.T
    T2 = np.eye(4)
    T2[:3, :3] = R2
    T2[:3, 3] = -R2 @ c2
    return PinholeCamera(width, height, base.K, base.dist, T2)


def strip_px(camera, thickness: float, points) -> float:
    """The strip's width in pixels at the given plane points (median): fx * thickness / depth."""
    pts = np.asarray(points, float)[:, :2]
    depth = camera.depth(pts)
    return float(np.median(camera.K[0, 0] * thickness / np.maximum(depth, 1e-6)))
