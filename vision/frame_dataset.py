"""Dataset 3: camera-like frames for the segmenter, in the YOLO-seg polygon format.

`dlo-cell dataset frames --out DIR [--n 1500] [--real REAL_DIR]` renders frames
with the mock camera's renderer (``drivers.sim.render.render_with_mask``): a
strip of one of the four food profiles (``config/dlo/*.yaml``, colour and size
jittered) in a random stage I/II/III shape from the elastica closed form, held
by the gripper, over the tray, with clutter and lighting from the renderer's
random style, seen by a random webcam pose (``drivers.camera_model``). Some
frames hold two strips (two instances) and some none (gripper only, or the
strip out of view) so the segmenter learns to count.

Layout (what ultralytics reads)::

    DIR/data.yaml                  train/val image folders, nc 1, names {0: strip}
    DIR/images/{train,val}/*.png
    DIR/labels/{train,val}/*.txt   one line per strip: "0 x1 y1 x2 y2 ..." normalised to [0, 1]
    DIR/frames.jsonl               one record per image: split, source, profile, stage, instances
    DIR/meta.json                  generator settings and counts

A folder of real labelled frames from the lab camera (``REAL_DIR/images/*``
with ``REAL_DIR/labels/<stem>.txt`` in the same polygon format) is checked and
merged into the splits (``--real-repeat`` oversamples it in train) for
fine-tuning on the lab's own camera; ``--n 0`` merges into an existing set.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import yaml

from planning import elastica
from planning.job import DLO, DLO_DIR, load_dlo_profile
from planning.validate import ConfigError
from vision.yolo_offline import REPO

N_SAMPLES = 101
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp")
DEFAULT_OUT = REPO / "runs" / "datasets" / "frames"


# ----------------------------------------------------------------------------- shapes

@dataclass(frozen=True)
class StripShape:
    stage: int
    xyphi: np.ndarray     # (101, 3) from the tip (s = 0) to the gripper (s = L_f), placement plane
    direction: str

    @property
    def gripper(self) -> np.ndarray:
        return self.xyphi[-1]


def _stage1(rng, Lf, x_tip) -> np.ndarray:
    """Straight hanging strip with a small swing, tip above the tray."""
    s = np.linspace(0.0, Lf, N_SAMPLES)
    y0 = rng.uniform(0.003, 0.5 * Lf)
    phi = np.pi / 2 + rng.normal(0.0, 0.05)
    return np.column_stack([x_tip + s * np.cos(phi), y0 + s * np.sin(phi), np.full_like(s, phi)])


def _stage2(rng, Lf, x_tip, direction) -> np.ndarray | None:
    """Tip on the tray, rolling: s0 = Lt/4 (right) or 3Lt/4 (left), phi(0) from pi/2 towards the laying side."""
    k = rng.uniform(0.02, 0.85)
    Lt = rng.uniform(1.3, 5.0) * Lf
    frac = rng.uniform(0.0, 1.0)
    if direction == "right":
        s0, phi0 = 0.25 * Lt, np.pi / 2 * (1.0 - frac)
    else:
        s0, phi0 = 0.75 * Lt, np.pi / 2 * (1.0 + frac)
    xyphi = elastica.shape(k, s0, Lt, np.linspace(0.0, Lf, N_SAMPLES), x_tip, 0.0, phi0).xyphi()
    return xyphi if xyphi[:, 1].min() > -1e-3 else None


def _stage3(rng, Lf, x_tip, direction) -> np.ndarray | None:
    """Flat tail [0, l] on the tray, then an elastica from an inflection at the lift-off point."""
    k = rng.uniform(0.526, 0.851)
    l_flat = rng.uniform(0.0, 0.8) * Lf
    Lt = rng.uniform(1.4, 4.0) * (Lf - l_flat)
    n_flat = max(2, round(N_SAMPLES * l_flat / Lf))
    sign, phi_flat = (1.0, 0.0) if direction == "right" else (-1.0, np.pi)
    s_flat = np.linspace(0.0, l_flat, n_flat)
    flat = np.column_stack([x_tip + sign * s_flat, np.zeros(n_flat), np.full(n_flat, phi_flat)])
    s0 = 0.25 * Lt if direction == "right" else 0.75 * Lt
    s_arc = np.linspace(0.0, Lf - l_flat, N_SAMPLES - n_flat + 1)
    arc = elastica.shape(k, s0, Lt, s_arc, flat[-1, 0], 0.0, phi_flat).xyphi()
    if arc[:, 1].min() < -1e-3:
        return None
    return np.vstack([flat, arc[1:]])


def sample_strip_shape(rng: np.random.Generator, free_length: float, x_tip: float = 0.0,
                       stage: int | None = None, direction: str | None = None) -> StripShape:
    """A plausible shape of the stage (random when None): looks like a placement, need not be planner-valid."""
    stage = int(rng.integers(1, 4)) if stage is None else int(stage)
    direction = direction or ("right" if rng.random() < 0.5 else "left")
    makers = {1: lambda: _stage1(rng, free_length, x_tip), 2: lambda: _stage2(rng, free_length, x_tip, direction),
              3: lambda: _stage3(rng, free_length, x_tip, direction)}
    if stage not in makers:
        raise ValueError(f"stage must be 1, 2 or 3, got {stage}")
    for _ in range(100):
        xyphi = makers[stage]()
        if xyphi is not None and np.all(np.isfinite(xyphi)):
            return StripShape(stage, xyphi, direction)
    raise RuntimeError(f"no plausible stage-{stage} shape in 100 draws (free length {free_length})")


# ----------------------------------------------------------------------------- scene

def food_profiles() -> list[DLO]:
    # not the stiff silicone mock-up: it is the steak's look (colour, size) a second time, and
    # would double the steak's share of every dataset and shift the seeded draws
    return [load_dlo_profile(p.stem) for p in sorted(DLO_DIR.glob("*.yaml")) if p.stem != "stiff_mockup"]


def jitter_dlo(dlo: DLO, rng) -> DLO:
    """Another piece of the same food: size and colour vary from strip to strip."""
    col = np.clip(np.asarray(dlo.color_bgr, float) * rng.uniform(0.8, 1.15) + rng.normal(0, 10, 3), 0, 255)
    scale = rng.uniform(0.85, 1.15)
    return dataclasses.replace(dlo, length=dlo.length * scale, thickness=dlo.thickness * rng.uniform(0.8, 1.25),
                               color_bgr=tuple(int(c) for c in col))


def random_camera(rng, xyphi: np.ndarray, size: tuple[int, int], cut_edge: bool = False):
    """A webcam pose that frames the strip, the gripper above it and the tray at random scale."""
    from drivers.camera_model import looking_at_plane

    w, h = size
    x, y = xyphi[:, 0], xyphi[:, 1]
    xmin, xmax = min(x.min(), -0.05) - 0.02, max(x.max(), 0.05) + 0.02
    ymin, ymax = -0.03, y.max() + 0.08      # tray band below, gripper body above
    span = max(xmax - xmin, (ymax - ymin) * w / h)
    cx = 0.5 * (xmin + xmax) + rng.uniform(-0.1, 0.1) * span
    cy = 0.5 * (ymin + ymax) + rng.uniform(-0.1, 0.1) * span
    zoom = rng.uniform(1.05, 1.8)
    if cut_edge:    # part of the strip out of view: the segmenter must still find (and flag) it
        zoom = rng.uniform(0.5, 0.8)
    half_w = 0.5 * span * zoom
    half_h = half_w * h / w
    fx = rng.uniform(0.85, 1.25) * w
    cam = looking_at_plane((cx - half_w, cx + half_w, cy - half_h, cy + half_h), width=w, height=h, fx=fx,
                           fy=fx * rng.uniform(0.99, 1.01), distance=0.2, elevation=rng.uniform(0.0, 0.35),
                           side=1 if rng.random() < 0.5 else -1, margin=1.0,
                           dist=(rng.uniform(-0.15, 0.1), rng.uniform(-0.2, 0.1), 0.0, 0.0, 0.0))
    return cam


def random_style(rng):
    """The renderer's style with randomised colours, clutter and optics (its own lighting draws come from rng)."""
    from drivers.sim.render import RenderStyle

    grey = int(rng.integers(150, 245))
    tray = tuple(int(np.clip(grey + rng.integers(-25, 26), 0, 255)) for _ in range(3))
    blur_hi = float(rng.uniform(0.2, 1.3))
    noise_lo = float(rng.uniform(0.5, 2.0))
    return RenderStyle(
        background_bgr=tuple(int(v) for v in rng.integers(30, 230, 3)),
        background_jitter=20,
        clutter=(int(rng.integers(0, 4)), int(rng.integers(4, 12))),
        clutter_food_like=float(rng.uniform(0.05, 0.3)),
        texture=float(rng.uniform(0.0, 0.2)),
        edge_shade=float(rng.uniform(0.0, 0.35)),
        gradient=float(rng.uniform(0.0, 0.35)),
        blur_sigma=(0.0, blur_hi),
        noise_sigma=(noise_lo, noise_lo + float(rng.uniform(0.5, 5.0))),
        tray_bgr=tray,
        tray_thickness=float(rng.uniform(0.008, 0.03)),
        gripper_bgr=tuple(int(v) for v in rng.integers(20, 90, 3)),
        finger_bgr=tuple(int(v) for v in rng.integers(90, 200, 3)),
        draw_tray=bool(rng.random() < 0.92),
    )


def random_tray(rng, x_tip: float) -> tuple[float, tuple[float, float]]:
    """(surface height, (x_min, x_max)) of a tray under the tip: the renderer's tray argument."""
    lo = x_tip - rng.uniform(0.08, 0.3)
    return 0.0, (lo, lo + rng.uniform(0.25, 0.5))


@dataclass
class Frame:
    image: np.ndarray
    masks: list[np.ndarray]     # one boolean mask per visible strip instance
    info: dict


def randomized_camera(rng, spec, xyphi: np.ndarray, size: tuple[int, int], cut_edge: bool = False):
    """The randomised scene's webcam (vision.randomize.CameraSpec) framing the strip and gripper."""
    from vision.randomize import scene_camera

    x, y = xyphi[:, 0], xyphi[:, 1]
    xmin, xmax = min(x.min(), -0.05) - 0.02, max(x.max(), 0.05) + 0.02
    ymin, ymax = -0.03, y.max() + 0.08
    sx, sy = rng.uniform(-0.1, 0.1, 2) * (xmax - xmin)
    zoom = rng.uniform(0.5, 0.8) if cut_edge else 1.0
    cx, cy, hw, hh = 0.5 * (xmin + xmax) + sx, 0.5 * (ymin + ymax) + sy, 0.5 * (xmax - xmin) * zoom, \
        0.5 * (ymax - ymin) * zoom
    return scene_camera(spec, (cx - hw, cx + hw, cy - hh, cy + hh), width=size[0], height=size[1])


def render_frame(rng: np.random.Generator, profiles: list[DLO], size=(320, 240), n_strips: int = 1,
                 stage: int | None = None, cut_edge: bool = False, scene_spec=None) -> Frame:
    """One frame with ``n_strips`` strips (0: the gripper alone over the tray); masks from the renderer.

    ``scene_spec`` (a ``vision.randomize.RandomScene``): the frame's food look, light, background,
    tray, clutter, camera and optics come from it instead of ``random_style``/``random_camera``.
    """
    from drivers.sim.render import SceneRenderer

    dlo = jitter_dlo(profiles[int(rng.integers(len(profiles)))], rng)
    if scene_spec is not None:
        from vision.randomize import scene_dlo, scene_style

        dlo = scene_dlo(scene_spec, dlo)
    shape = sample_strip_shape(rng, dlo.free_length, x_tip=rng.uniform(-0.06, 0.06), stage=stage)
    # the draws in their former order (camera, tray, style): a seed renders the frame it always did
    if scene_spec is None:
        cam = random_camera(rng, shape.xyphi, size, cut_edge=cut_edge)
        tray = random_tray(rng, shape.xyphi[0, 0])
        style = random_style(rng)
    else:
        cam = randomized_camera(rng, scene_spec.camera, shape.xyphi, size, cut_edge=cut_edge)
        tray = random_tray(rng, shape.xyphi[0, 0])
        style = scene_style(scene_spec)
    scene = SceneRenderer(cam, dlo, tray=tray, style=style, rng=np.random.default_rng(int(rng.integers(2 ** 31))))
    photo = int(rng.integers(2 ** 31))     # the same lighting and noise draws for every layer of this frame
    info = {"profile": dlo.name, "stage": shape.stage, "direction": shape.direction,
            "fx": round(float(cam.K[0, 0]), 2), "instances": 0}
    if scene_spec is not None:
        from vision.randomize import strip_px

        info.update(scene_split=scene_spec.split, scene_seed=scene_spec.seed, texture=scene_spec.food.texture,
                    background=scene_spec.background, tray=scene_spec.tray, light=scene_spec.light.kind,
                    strip_px=round(strip_px(cam, dlo.thickness, shape.xyphi), 1))
    if n_strips == 0:
        img, mask = scene.render(None, shape.gripper, rng=np.random.default_rng(photo))
        return Frame(img, [], info)
    img, mask = scene.render(shape.xyphi, shape.gripper, rng=np.random.default_rng(photo))
    masks = [mask]
    if n_strips >= 2:
        # a second strip and gripper beside the first in the same scene: paste what it changes
        dlo2 = jitter_dlo(profiles[int(rng.integers(len(profiles)))], rng)
        if scene_spec is not None:
            dlo2 = dataclasses.replace(dlo2, color_bgr=dlo.color_bgr, thickness=dlo.thickness)
        shift = rng.choice([-1.0, 1.0]) * rng.uniform(0.05, 0.09)
        shape2 = sample_strip_shape(rng, dlo2.free_length, x_tip=shape.xyphi[0, 0] + shift)
        scene.dlo = dlo2
        img2, mask2 = scene.render(shape2.xyphi, shape2.gripper, rng=np.random.default_rng(photo))
        bare, _ = scene.render(None, None, rng=np.random.default_rng(photo))
        changed = np.any(img2 != bare, axis=2) | mask2
        img = img.copy()
        img[changed] = img2[changed]
        masks = [mask & ~changed, mask2]
        info["profile2"], info["stage2"] = dlo2.name, shape2.stage
    masks = [m for m in masks if m.sum() >= 15]
    info["instances"] = len(masks)
    return Frame(img, masks, info)


# ----------------------------------------------------------------------------- labels

UPSAMPLE = 4  # contours traced on a 4x nearest-upsampled mask lie within 1/8 px of the pixel edges


def mask_to_polygon(mask: np.ndarray, min_area: float = 4.0, eps_px: float = 0.3) -> np.ndarray | None:
    """One polygon (N, 2) in edge-based pixel coordinates (pixel i spans [i, i+1]) around the mask.

    Tracing boundary pixel centres would shrink a 3-px strip by a third, so the
    outline follows the pixel edges instead; disjoint pieces are bridged into one outline.
    """
    f = UPSAMPLE
    m = np.ascontiguousarray(mask.astype(np.uint8))
    if not m.any():
        return None
    big = cv2.resize(m, (m.shape[1] * f, m.shape[0] * f), interpolation=cv2.INTER_NEAREST)
    contours, _ = cv2.findContours(big, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    pieces = [c for c in contours if cv2.contourArea(c) >= min_area * f * f]
    pieces = [cv2.approxPolyDP(c, eps_px * f, True).reshape(-1, 2).astype(float) for c in pieces]
    pieces = [(p + 0.5) / f for p in pieces if len(p) >= 3]
    if not pieces:
        return None
    if len(pieces) == 1:
        return pieces[0]
    from ultralytics.data.converter import merge_multi_segment  # bridge pieces the way COCO conversion does

    merged = merge_multi_segment([p.reshape(-1).tolist() for p in pieces])
    return np.concatenate(merged, axis=0).reshape(-1, 2)


def polygon_line(poly_px: np.ndarray, width: int, height: int) -> str:
    xy = np.clip(poly_px / np.array([width, height], float), 0.0, 1.0)
    return "0 " + " ".join(f"{v:.5f}" for v in xy.reshape(-1))


def frame_labels(masks: list[np.ndarray], width: int, height: int) -> list[str]:
    lines = []
    for m in masks:
        poly = mask_to_polygon(m)
        if poly is not None:
            lines.append(polygon_line(poly, width, height))
    return lines


def read_label_file(path: Path) -> list[np.ndarray]:
    """Polygons (normalised, (N, 2)) of a YOLO-seg label file; ConfigError naming file:line when malformed."""
    polys = []
    for i, line in enumerate(path.read_text().splitlines(), 1):
        parts = line.split()
        if not parts:
            continue
        try:
            vals = [float(v) for v in parts]
        except ValueError:
            raise ConfigError(f"{path}:{i}: not numbers (fix: 'class x1 y1 x2 y2 ...' normalised)") from None
        if vals[0] != 0:
            raise ConfigError(f"{path}:{i}: class {parts[0]} (fix: the strip is class 0, the only class)")
        coords = vals[1:]
        if len(coords) < 6 or len(coords) % 2:
            raise ConfigError(f"{path}:{i}: a polygon needs >= 3 x y pairs, got {len(coords)} numbers")
        xy = np.asarray(coords).reshape(-1, 2)
        if not np.all(np.isfinite(xy)) or xy.min() < 0.0 or xy.max() > 1.0:
            raise ConfigError(f"{path}:{i}: coordinates must be normalised to [0, 1] (fix: divide by width/height)")
        polys.append(xy)
    return polys


def polygons_to_mask(polys: list[np.ndarray], width: int, height: int) -> np.ndarray:
    """Pixels whose centres lie inside the (edge-based, normalised) polygons."""
    m = np.zeros((height, width), np.uint8)
    shift = 4
    for p in polys:
        pts = np.round((p * np.array([width, height]) - 0.5) * (1 << shift)).astype(np.int32)
        cv2.fillPoly(m, [pts], 1, lineType=cv2.LINE_8, shift=shift)
    return m.astype(bool)


# ----------------------------------------------------------------------------- writing

def _layout(out: Path) -> None:
    for split in ("train", "val"):
        (out / "images" / split).mkdir(parents=True, exist_ok=True)
        (out / "labels" / split).mkdir(parents=True, exist_ok=True)


def write_data_yaml(out: Path) -> None:
    # no 'path' key: ultralytics then resolves the splits relative to this file's folder
    doc = {"train": "images/train", "val": "images/val", "nc": 1, "names": {0: "strip"}}
    (out / "data.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))


def generate(out: Path, n: int, seed: int = 0, val_fraction: float = 0.15, size=(320, 240),
             p_two: float = 0.08, p_empty: float = 0.05, p_cut: float = 0.04, progress: bool = True,
             randomize: str | None = None, p_plain: float = 0.0) -> dict:
    """Render ``n`` frames into ``out`` (YOLO-seg layout); deterministic for a seed.

    ``randomize`` ('train' or 'holdout'): each frame's scene is ``vision.randomize.draw_scene``
    of (seed, frame) in that split, except a ``p_plain`` share kept in the old random style
    (so a fine-tune keeps seeing the scenes the shipped model was trained on).
    """
    if randomize is not None:
        from vision.randomize import _check_split

        _check_split(randomize)
    _layout(out)
    profiles = food_profiles()
    rng = np.random.default_rng(seed)
    n_val = round(n * val_fraction)
    records = []
    t0 = time.time()
    it = range(n)
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc="frames", unit="frame")
    for i in it:
        split = "val" if i < n_val else "train"
        r = rng.random()
        n_strips = 0 if r < p_empty else 2 if r < p_empty + p_two else 1
        cut = n_strips == 1 and rng.random() < p_cut
        spec = None
        if randomize is not None and rng.random() >= p_plain:
            from vision.randomize import draw_scene

            spec = draw_scene(seed * 1_000_003 + i, randomize)
        fr = render_frame(np.random.default_rng([seed, i]), profiles, size=size, n_strips=n_strips, cut_edge=cut,
                          scene_spec=spec)
        name = f"{i:06d}"
        cv2.imwrite(str(out / "images" / split / f"{name}.png"), fr.image)
        lines = frame_labels(fr.masks, size[0], size[1])
        (out / "labels" / split / f"{name}.txt").write_text("\n".join(lines) + ("\n" if lines else ""))
        records.append({"image": f"images/{split}/{name}.png", "split": split, "source": "synthetic",
                        **fr.info, "instances": len(lines)})
    with open(out / "frames.jsonl", "a") as f:
        f.writelines(json.dumps(rec) + "\n" for rec in records)
    write_data_yaml(out)
    meta = {"generator": "vision.frame_dataset", "seed": seed, "n_synthetic": n, "n_val": n_val,
            "size": list(size), "p_two": p_two, "p_empty": p_empty, "p_cut": p_cut,
            "profiles": [p.name for p in profiles], "render_s": round(time.time() - t0, 1),
            "randomize": randomize, "p_plain": p_plain if randomize else None}
    _update_meta(out, meta)
    return meta


def _update_meta(out: Path, new: dict) -> None:
    p = out / "meta.json"
    meta = json.loads(p.read_text()) if p.is_file() else {}
    meta.update(new)
    p.write_text(json.dumps(meta, indent=1))


def find_real_frames(real: Path) -> list[tuple[Path, Path]]:
    """(image, label) pairs of a real labelled folder: images/* and labels/<stem>.txt."""
    img_dir, lab_dir = real / "images", real / "labels"
    if not img_dir.is_dir() or not lab_dir.is_dir():
        raise ConfigError(f"--real: {real} needs images/ and labels/ folders (YOLO polygon format)")
    pairs = []
    for img in sorted(p for p in img_dir.rglob("*") if p.suffix.lower() in IMAGE_SUFFIXES):
        lab = lab_dir / img.relative_to(img_dir).with_suffix(".txt")
        if not lab.is_file():
            raise ConfigError(f"--real: {img.name} has no label file {lab} (fix: add one; empty for no strip)")
        read_label_file(lab)   # validates
        if cv2.imread(str(img), cv2.IMREAD_UNCHANGED) is None:
            raise ConfigError(f"--real: {img} is not a readable image")
        pairs.append((img, lab))
    if not pairs:
        raise ConfigError(f"--real: no images in {img_dir}")
    return pairs


def merge_real(out: Path, real: Path, val_fraction: float = 0.2, repeat: int = 1, seed: int = 0) -> dict:
    """Copy real labelled frames into the splits (train copies repeated ``repeat`` times)."""
    pairs = find_real_frames(real)
    _layout(out)
    order = np.random.default_rng(seed).permutation(len(pairs))
    n_val = round(len(pairs) * val_fraction) if len(pairs) > 1 else 0
    records = []
    for rank, j in enumerate(order):
        img, lab = pairs[j]
        split = "val" if rank < n_val else "train"
        copies = 1 if split == "val" else max(1, repeat)
        for c in range(copies):
            name = f"real_{j:05d}_{c}"
            shutil.copyfile(img, out / "images" / split / f"{name}{img.suffix.lower()}")
            shutil.copyfile(lab, out / "labels" / split / f"{name}.txt")
            records.append({"image": f"images/{split}/{name}{img.suffix.lower()}", "split": split,
                            "source": f"real:{img.name}", "instances": len(read_label_file(lab))})
    with open(out / "frames.jsonl", "a") as f:
        f.writelines(json.dumps(rec) + "\n" for rec in records)
    write_data_yaml(out)
    info = {"real_dir": str(real), "n_real": len(pairs), "n_real_val": n_val, "real_repeat": repeat}
    _update_meta(out, info)
    return info


# ----------------------------------------------------------------------------- CLI

def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", default=str(DEFAULT_OUT), help="dataset folder (YOLO-seg layout)")
    parser.add_argument("--n", type=int, default=1500, help="synthetic frames to render (0: only merge --real)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--val-fraction", type=float, default=0.15)
    parser.add_argument("--width", type=int, default=320)
    parser.add_argument("--height", type=int, default=240)
    parser.add_argument("--p-two", type=float, default=0.08, help="fraction of frames with two strips")
    parser.add_argument("--p-empty", type=float, default=0.05, help="fraction of frames without a strip")
    parser.add_argument("--real", default=None, help="folder of real labelled frames (images/, labels/) to merge")
    parser.add_argument("--real-repeat", type=int, default=3, help="copies of each real train frame")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing dataset folder")
    parser.add_argument("--randomize", default=None, choices=("train", "holdout"),
                        help="domain-randomised scenes (vision.randomize) from this split")
    parser.add_argument("--p-plain", type=float, default=0.0,
                        help="with --randomize: share of frames kept in the old random style")


def run(args) -> int:
    out = Path(args.out)
    if args.n < 0:
        raise ConfigError(f"--n: must be >= 0, got {args.n}")
    if not 0.0 <= args.val_fraction < 1.0:
        raise ConfigError(f"--val-fraction: must be in [0, 1), got {args.val_fraction}")
    if args.width < 64 or args.height < 64:
        raise ConfigError(f"--width/--height: must be >= 64 px, got {args.width}x{args.height}")
    for key in ("p_two", "p_empty"):
        if not 0.0 <= getattr(args, key) <= 0.5:
            raise ConfigError(f"--{key.replace('_', '-')}: must be in [0, 0.5], got {getattr(args, key)}")
    if args.n == 0 and not args.real:
        raise ConfigError("--n 0 without --real does nothing (fix: give --n > 0 or --real DIR)")
    if args.n > 0 and (out / "data.yaml").exists():
        if not args.overwrite:
            raise ConfigError(f"--out: {out} already holds a dataset (fix: --overwrite, or --n 0 --real to add to it)")
        for sub in ("images", "labels"):
            shutil.rmtree(out / sub, ignore_errors=True)
        for f in ("frames.jsonl", "meta.json", "data.yaml"):
            (out / f).unlink(missing_ok=True)
    out.mkdir(parents=True, exist_ok=True)
    if args.n > 0:
        p_plain = getattr(args, "p_plain", 0.0)
        if not 0.0 <= p_plain <= 1.0:
            raise ConfigError(f"--p-plain: must be in [0, 1], got {p_plain}")
        meta = generate(out, args.n, seed=args.seed, val_fraction=args.val_fraction,
                        size=(args.width, args.height), p_two=args.p_two, p_empty=args.p_empty,
                        randomize=getattr(args, "randomize", None), p_plain=p_plain)
        print(f"frames: {args.n} synthetic ({meta['n_val']} val) in {meta['render_s']} s -> {out}")
    if args.real:
        info = merge_real(out, Path(args.real), repeat=args.real_repeat, seed=args.seed)
        print(f"frames: merged {info['n_real']} real frames ({info['n_real_val']} val, x{args.real_repeat} train)")
    return 0


def main(argv=None) -> int:
    import sys

    p = argparse.ArgumentParser(prog="frame_dataset")
    configure_parser(p)
    try:
        return run(p.parse_args(argv))
    except ConfigError as e:
        print(f"dataset frames: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
