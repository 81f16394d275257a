"""Datasets 1 and 2 of the paper: synthetic strip shapes from valid planner nodes.

Dataset 1 (``shapes``): nodes sampled on the planner's grid (DESIGN §5:
dphi = 2 deg, dk = 0.005, dL~ = 0.02 L, dl = 0.05 L) for the four food
profiles, both rolling directions and tip positions on the tray, kept only
where every batched planner constraint holds (planning.constraints.batch_codes:
stability with c_PC, friction, self-intersection, penetration, fingers,
workspace, reach), rendered by the mock camera's renderer. Folder format of
DESIGN §6: camera.yaml, images/NNNNNN.png, labels.jsonl.

Dataset 2 (``skeleton``): the same nodes processed to reduce noise: the
rendered strip's mask -> medial axis -> plane metres -> the rotated skeleton
image the regressor sees (vision.skeleton_image), with the label's regression
targets (q, k, p) added. Same folder format; camera.yaml is the camera the
frames were rendered with.
"""
from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from planning import constraints, stages
from planning.frames import CellGeometry
from planning.job import Job, Target, load_job
from planning.validate import ConfigError

REPO = Path(__file__).resolve().parent.parent
JOBS_DIR = REPO / "config" / "jobs"
DPHI = math.radians(2.0)
DK = 0.005


# ----------------------------------------------------------------------------- nodes

def default_jobs() -> list[Job]:
    """The bundled jobs, each in both rolling directions."""
    jobs = [load_job(p) for p in sorted(JOBS_DIR.glob("*.yaml"))]
    out = []
    for j in jobs:
        for d in ("right", "left"):
            out.append(dataclasses.replace(j, target=Target(j.target.x, d), name=f"{j.name}-{d}"))
    return out


def _grid_batch(setup: stages.Setup, stage: int, n: int, rng, q_range=(0.15, 0.95), k_max=0.9):
    L = setup.job.dlo.length
    Lf = setup.L_f
    if stage == 1:
        touch = setup.touch_gripper_tray()
        g = np.tile(touch, (n, 1))
        yaw = setup.job.plane.yaw
        dx = np.round(rng.uniform(-0.3, 0.3, n) * L / (0.01 * L)) * 0.01 * L
        dz = np.round(rng.uniform(0.02, 0.6, n) * L / (0.01 * L)) * 0.01 * L
        g[:, 0] += dx * math.cos(yaw)
        g[:, 1] += dx * math.sin(yaw)
        g[:, 2] += dz
        return stages.stage1(setup, g)
    k = np.round(rng.uniform(DK, k_max, n) / DK) * DK
    if stage == 2:
        phi0 = math.pi / 2 - setup.sign * np.round(rng.uniform(0, math.pi / 2, n) / DPHI) * DPHI
        arc = np.full(n, Lf)
        l = None
    else:
        dl = 0.05 * L
        l = np.round(rng.uniform(0.0, Lf - 0.02 * L, n) / dl) * dl
        arc = Lf - l
    q = rng.uniform(*q_range, n)
    dLt = 0.02 * L
    Lt = np.maximum(np.round(arc / q / dLt), 1) * dLt
    if stage == 2:
        return stages.stage2(setup, phi0, k, Lt)
    return stages.stage3(setup, l, k, Lt)


def sample_nodes(jobs: list[Job], n: int, rng: np.random.Generator, geometry: CellGeometry | None = None,
                 stage_mix=(0.15, 0.45, 0.40), tip_range: float = 0.03) -> list[tuple[Job, stages.PlanNode]]:
    """n valid planner nodes, stages drawn by ``stage_mix``, jobs and tip positions at random."""
    geometry = geometry or CellGeometry()
    out: list = []
    want = rng.choice(3, size=n, p=np.asarray(stage_mix) / np.sum(stage_mix)) + 1
    for stage in (1, 2, 3):
        need = int(np.sum(want == stage))
        tries = 0
        while need > 0:
            tries += 1
            if tries > 200:
                raise ConfigError(f"dataset: could not sample valid stage {stage} nodes "
                                  f"(fix: check the jobs in {JOBS_DIR})")
            job = jobs[int(rng.integers(len(jobs)))]
            tip = job.target.x + float(np.round(rng.uniform(-tip_range, tip_range) / 0.002) * 0.002)
            setup = stages.Setup(job, geometry, tip_x=tip)
            m = min(4 * need + 16, 2000)
            batch = _grid_batch(setup, stage, m, rng)
            ok = np.nonzero(constraints.batch_codes(setup, batch) == constraints.OK)[0]
            if len(ok) == 0:
                continue
            take = ok[: min(len(ok), need, max(8, need // len(jobs) + 1))]   # spread over jobs
            Lt_link = 4.0 * setup.L_f
            sub = _take(batch, take)
            for node in stages.nodes_from_batch(setup, sub, Lt_link):
                out.append((job, node))
            need -= len(take)
    order = rng.permutation(len(out))
    return [out[i] for i in order]


def sample_paths(jobs: list[Job], n_paths: int, n_shapes: int, rng: np.random.Generator,
                 geometry: CellGeometry | None = None, target_range: float = 0.03, log=print):
    """The paper's protocol: ``n_paths`` planned placement paths (planning.planner), ``n_shapes``
    nodes spread evenly along them. Returns [(job, node, path index)] and a note on the source."""
    from planning.planner import Planner, PlanningError

    geometry = geometry or CellGeometry()
    paths, fails = [], 0
    while len(paths) < n_paths:
        base = jobs[int(rng.integers(len(jobs)))]
        tx = base.target.x + float(rng.uniform(-target_range, target_range))
        job = dataclasses.replace(base, target=Target(tx, base.direction), name=f"{base.name}-p{len(paths)}")
        try:
            plan = Planner(job, geometry).plan()
        except (PlanningError, ConfigError, ValueError) as e:
            fails += 1
            if fails > 4 * n_paths:
                raise ConfigError(f"dataset: the planner failed {fails} times (last: {e}) "
                                  f"(fix: check the jobs in {JOBS_DIR})") from None
            continue
        paths.append((job, plan.nodes))
        if log:
            log(f"path {len(paths)}/{n_paths}: {job.name} ({len(plan.nodes)} nodes)")
    total = sum(len(p) for _, p in paths)
    out = []
    for i, (job, nodes) in enumerate(paths):
        m = max(2, int(round(n_shapes * len(nodes) / total)))
        idx = np.unique(np.round(np.linspace(0, len(nodes) - 1, m)).astype(int))
        out.extend((job, nodes[j], i) for j in idx)
    return out[:n_shapes] if len(out) >= n_shapes else out


def _take(batch: stages.Batch, idx) -> stages.Batch:
    f = {}
    for fld in dataclasses.fields(batch):
        v = getattr(batch, fld.name)
        f[fld.name] = v[idx] if isinstance(v, np.ndarray) else v
    return stages.Batch(**f)


def regression_targets(node, L_f: float) -> dict:
    """q = L_arc / L~, k, p = s0 / L~ of the node's elastica part (relative to its base)."""
    l = float(node.l) if int(node.stage) == 3 else 0.0
    Lt = float(node.Ltilde)
    return {"q": (L_f - l) / Lt, "k": float(node.k), "p": (float(node.s0) / Lt) % 1.0}


def label_of(job: Job, node, image: str) -> dict:
    sh = np.asarray(node.shape, float)
    d = {"image": image, "L": job.dlo.free_length, "k": float(node.k), "s0": float(node.s0),
         "Ltilde": float(node.Ltilde), "l": float(node.l), "base": [float(v) for v in node.base],
         "shape": sh.round(7).tolist(), "stage": int(node.stage), "gripper": [float(v) for v in node.gripper],
         "direction": job.direction, "dlo": job.dlo.name, "surface_h": job.surface.height,
         "thickness": job.dlo.thickness, "color_bgr": list(job.dlo.color_bgr), "psi": float(node.psi)}
    d.update(regression_targets(node, job.dlo.free_length))
    return d


@dataclass
class LabelNode:
    """A PlanNode-like view of a label (what Perception.process needs of a node)."""

    stage: int
    k: float
    s0: float
    Ltilde: float
    l: float
    base: list
    gripper: list
    shape: np.ndarray

    @classmethod
    def from_label(cls, d: dict) -> LabelNode:
        return cls(int(d["stage"]), float(d["k"]), float(d["s0"]), float(d["Ltilde"]), float(d["l"]),
                   list(d["base"]), list(d["gripper"]), np.asarray(d["shape"], float))


# ----------------------------------------------------------------------------- camera and rendering

def dataset_camera(nodes, width: int = 640, height: int = 480, margin: float = 0.03):
    """One webcam in profile that sees every node's strip and gripper."""
    from drivers.camera_model import looking_at_plane

    pts = np.concatenate([np.asarray(n.shape)[:, :2] for _, n in nodes])
    xmin, ymin = pts.min(0) - margin
    xmax, ymax = pts.max(0) + margin
    return looking_at_plane((xmin, xmax, min(ymin, -0.02), ymax + 0.03), width=width, height=height,
                            fx=0.9 * width, distance=0.3, elevation=0.05, margin=1.05)


def render(camera, job: Job, node, rng, image: bool = True, style=None) -> tuple[np.ndarray | None, np.ndarray]:
    """(BGR image, strip mask) from the mock camera's renderer, or a plain fallback drawing.

    ``image=False``: only the mask is needed (the fallback then skips the picture).
    """
    try:
        from drivers.sim.render import render_with_mask
    except ImportError:
        return _fallback_render(camera, np.asarray(node.shape), job.dlo, np.asarray(node.gripper), rng,
                                job.surface.height, image)
    tray = (job.surface.height, (-1.0, 1.0))
    img, mask = render_with_mask(camera, np.asarray(node.shape), job.dlo, tray=tray, style=style,
                                 gripper_xyphi=np.asarray(node.gripper), rng=rng)
    return np.asarray(img, np.uint8), np.asarray(mask).astype(bool)


def _fallback_render(camera, xyphi, dlo, gripper, rng, surface_h=0.0, image=True):
    """Strip as a polygon of its thickness (square ends), the tray below, the fingers over the end."""
    W, H = camera.width, camera.height
    xyphi = np.asarray(xyphi, float)
    nrm_s = np.stack([-np.sin(xyphi[:, 2]), np.cos(xyphi[:, 2])], axis=1)
    half = 0.5 * dlo.thickness
    outline = np.concatenate([xyphi[:, :2] + half * nrm_s, (xyphi[:, :2] - half * nrm_s)[::-1]])
    mask = np.zeros((H, W), np.uint8)
    cv2.fillPoly(mask, [np.round(camera.project(outline) * 16).astype(np.int32)], 1, lineType=cv2.LINE_8,
                 shift=4)   # square ends, like a cut strip
    g = np.asarray(gripper, float)
    t = np.array([math.cos(g[2]), math.sin(g[2])])
    nrm = np.array([-t[1], t[0]])
    w = 0.5 * dlo.thickness + 0.006
    fing = np.array([g[:2] + w * nrm, g[:2] + w * nrm + 0.04 * t, g[:2] - w * nrm + 0.04 * t, g[:2] - w * nrm])
    fpx = np.round(camera.project(fing)).astype(np.int32)
    fm = np.zeros((H, W), np.uint8)
    cv2.fillPoly(fm, [fpx], 1)
    mask = (mask > 0) & (fm == 0)
    if not image:
        return None, mask
    img = np.full((H, W, 3), (110, 90, 70), np.uint8)
    tray = camera.project(np.array([[-2.0, surface_h], [2.0, surface_h], [2.0, surface_h - 0.5],
                                    [-2.0, surface_h - 0.5]]))
    cv2.fillPoly(img, [np.round(tray).astype(np.int32)], (150, 150, 150))
    col = np.clip(np.asarray(dlo.color_bgr) + rng.normal(0, 4, 3), 0, 255).astype(np.uint8)
    img[mask] = col
    img[fm > 0] = (40, 40, 40)
    # from the caller's generator, not OpenCV's process-wide RNG: the same seed gives the same image
    # whatever else ran in the process
    noise = np.round(rng.normal(0.0, 2.0, img.shape)).astype(np.int16)
    img = np.clip(img.astype(np.int16) + noise, 0, 255).astype(np.uint8)
    return img, mask


# ----------------------------------------------------------------------------- writers

def _write_labels(path: Path, labels: list[dict]) -> None:
    with open(path, "w") as f:
        f.writelines(json.dumps(d) + "\n" for d in labels)


def read_labels(folder: str | Path) -> list[dict]:
    folder = Path(folder)
    p = folder / "labels.jsonl"
    if not p.is_file():
        raise ConfigError(f"{folder}: not a dataset (no labels.jsonl) (fix: make one with `dlo-cell dataset shapes`)")
    out = []
    for i, line in enumerate(p.read_text().splitlines()):
        if not line.strip():
            continue
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            raise ConfigError(f"{p}: line {i + 1}: not JSON (fix: regenerate the dataset)") from None
    if not out:
        raise ConfigError(f"{p}: no labels (fix: regenerate the dataset)")
    return out


def _progress(it, total, desc, quiet):
    if quiet:
        return it
    from tqdm import tqdm

    return tqdm(it, total=total, desc=desc, unit="img", mininterval=1.0)


def node_region(nodes, margin: float = 0.03) -> tuple[float, float, float, float]:
    """(xmin, xmax, ymin, ymax) in the plane around every node's strip and gripper."""
    pts = np.concatenate([np.asarray(n.shape)[:, :2] for _, n in nodes])
    xmin, ymin = pts.min(0) - margin
    xmax, ymax = pts.max(0) + margin
    return float(xmin), float(xmax), float(min(ymin, -0.02)), float(ymax + 0.03)


def randomized_frame(job: Job, node, scene_seed: int, split: str):
    """(job with the scene's strip colour and thickness, RenderStyle, scene summary) for one frame."""
    from vision import randomize as rz

    spec = rz.draw_scene(scene_seed, split, job.dlo.color_bgr)
    job2 = dataclasses.replace(job, dlo=rz.scene_dlo(spec, job.dlo))
    summary = {"split": split, "seed": int(scene_seed), "texture": spec.food.texture,
               "background": spec.background, "tray": spec.tray, "light": spec.light.kind,
               "blur_px": round(spec.optics.blur_sigma, 2), "motion_px": round(spec.optics.motion_px, 2),
               "noise": round(spec.optics.noise_sigma, 2), "jpeg": spec.optics.jpeg_quality,
               "from_profile_colour": spec.food.from_profile}
    return job2, rz.scene_style(spec), summary


def generate_shapes(out: str | Path, n: int, seed: int = 0, jobs: list[Job] | None = None,
                    width: int = 640, height: int = 480, quiet: bool = False, paths: int = 0,
                    clean: bool = False, randomize: str | None = None) -> dict:
    """Dataset 1: rendered frames of valid planner nodes (``paths`` > 0: along planned paths).

    ``randomize`` ('train' | 'holdout'): the folder's one camera comes from
    ``vision.randomize.draw_scene(seed, split)`` (distance, focal length, tilt, distortion) and
    each frame's food look, light, background, tray, clutter and optics from
    ``draw_scene(seed * 1000003 + i, split)``; each label then also carries ``scene`` (the
    families drawn) and ``strip_px`` (the strip's width in pixels), and its ``thickness`` and
    ``color_bgr`` are the rendered strip's.
    """
    out = Path(out)
    if randomize is not None and clean:
        raise ConfigError("--clean and --randomize exclude each other (fix: drop one)")
    rng = np.random.default_rng(seed)
    jobs = jobs or default_jobs()
    t0 = time.perf_counter()
    if paths > 0:
        triples = sample_paths(jobs, paths, n, rng, log=None if quiet else print)
        nodes = [(j, nd) for j, nd, _ in triples]
        path_of = [p for _, _, p in triples]
    else:
        nodes = sample_nodes(jobs, n, rng)
        path_of = [None] * len(nodes)
    if randomize is None:
        cam = dataset_camera(nodes, width, height)
    else:
        from vision import randomize as rz

        cam = rz.scene_camera(rz.draw_scene(seed, randomize).camera, node_region(nodes), width, height)
    (out / "images").mkdir(parents=True, exist_ok=True)
    cam.to_yaml(out / "camera.yaml")
    style = None
    if clean:
        from drivers.sim.render import RenderStyle

        style = RenderStyle.clean()
    labels = []
    for i, (job, node) in _progress(enumerate(nodes), len(nodes), "shapes", quiet):
        scene = None
        if randomize is not None:
            job, style, scene = randomized_frame(job, node, seed * 1_000_003 + i, randomize)
        img, _ = render(cam, job, node, np.random.default_rng(seed * 1_000_003 + i), style=style)
        name = f"images/{i:06d}.png"
        cv2.imwrite(str(out / name), img, [cv2.IMWRITE_PNG_COMPRESSION, 1])
        d = label_of(job, node, name)
        if path_of[i] is not None:
            d["path"] = int(path_of[i])
        if scene is not None:
            from vision.randomize import strip_px

            d["scene"] = scene
            d["strip_px"] = round(strip_px(cam, job.dlo.thickness, np.asarray(node.shape)), 2)
        labels.append(d)
    _write_labels(out / "labels.jsonl", labels)
    meta = {"kind": "shapes", "n": len(labels), "seed": seed, "paths": int(paths), "clean": bool(clean),
            "randomize": randomize, "renderer": "drivers.sim.render",
            "source": "planning.planner paths" if paths > 0 else "valid grid nodes",
            "seconds": round(time.perf_counter() - t0, 1)}
    (out / "meta.json").write_text(json.dumps(meta, indent=1))
    return meta


def skeleton_from_mask(mask: np.ndarray, camera, job: Job, node, spec, rng=None,
                       base_noise=(0.0, 0.0)) -> np.ndarray:
    """The regressor input for a rendered strip: mask -> centreline -> base frame -> image."""
    from vision import characterize as ch
    from vision import medial_axis
    from vision.skeleton_image import skeleton_image

    g_px = camera.project(np.asarray(node.gripper, float)[None, :2])[0]
    cl = medial_axis.centreline(mask, gripper_px=g_px)
    xy = camera.pixel_to_plane(cl.points)[::-1]
    ctx = ch.Context(L_f=job.dlo.free_length, surface_h=job.surface.height, direction=job.direction,
                     thickness=job.dlo.thickness)
    base = ch.elastica_base(node, ctx)
    l = float(node.l) if int(node.stage) == 3 else 0.0
    if rng is not None and (base_noise[0] > 0 or base_noise[1] > 0):
        base = base + np.array([*rng.normal(0, base_noise[0], 2), rng.normal(0, base_noise[1])])
    pts, _ = ch.resample_arclength(xy, 200)
    arc = pts[int(round(l / ctx.L_f * 199)):]
    return skeleton_image(arc, base, ctx.L_f - l, spec)


def analytic_skeleton(job: Job, node, spec, rng, base_noise=(0.0005, 0.01), line_noise: float = 0.0003,
                      end_noise: float = 0.001) -> np.ndarray:
    """The skeleton image drawn from the node's own shape with measurement-like noise: a smooth
    random offset of the centreline, its ends a little long or short, a jittered base."""
    from scipy.ndimage import gaussian_filter1d

    from vision import characterize as ch
    from vision.skeleton_image import skeleton_image

    ctx = ch.Context(L_f=job.dlo.free_length, surface_h=job.surface.height, direction=job.direction,
                     thickness=job.dlo.thickness)
    xy = np.asarray(node.shape, float)[:, :2].copy()
    wob = gaussian_filter1d(rng.normal(0.0, 1.0, xy.shape), 6.0, axis=0, mode="nearest")
    xy += wob / max(np.std(wob), 1e-12) * line_noise
    pts, _L = ch.resample_arclength(xy, 200)
    a, b = rng.uniform(-end_noise, end_noise, 2)
    t0, t1 = pts[1] - pts[0], pts[-1] - pts[-2]
    pts = np.vstack([pts[0] - t0 / np.hypot(*t0) * a, pts, pts[-1] + t1 / np.hypot(*t1) * b])
    base = ch.elastica_base(node, ctx) + np.array([*rng.normal(0, base_noise[0], 2), rng.normal(0, base_noise[1])])
    l = float(node.l) if int(node.stage) == 3 else 0.0
    pts, _ = ch.resample_arclength(pts, 200)
    arc = pts[int(round(l / ctx.L_f * 199)):]
    return skeleton_image(arc, base, ctx.L_f - l, spec)


def generate_skeleton(out: str | Path, n: int, seed: int = 0, jobs: list[Job] | None = None,
                      size: int = 64, line_px: float = 1.5, width: int = 640, height: int = 480,
                      base_noise=(0.0005, 0.01), quiet: bool = False, source: str = "render",
                      randomize: str | None = None) -> dict:
    """Dataset 2: the noise-reduced skeleton images of valid nodes (frames not kept).

    ``source="render"``: each node is rendered and goes through the medial axis (what the
    pipeline sees); ``"analytic"``: drawn from the node's shape with measurement-like noise
    (50x faster; for big sets on a small CPU)."""
    from vision.medial_axis import MedialAxisError
    from vision.skeleton_image import ImageSpec

    out = Path(out)
    rng = np.random.default_rng(seed)
    jobs = jobs or default_jobs()
    spec = ImageSpec(size, line_px)
    t0 = time.perf_counter()
    nodes = sample_nodes(jobs, n, rng)
    cam = dataset_camera(nodes, width, height)
    if randomize is not None and source != "render":
        raise ConfigError("--randomize needs --source render (the analytic skeletons have no image)")
    (out / "images").mkdir(parents=True, exist_ok=True)
    cam.to_yaml(out / "camera.yaml")
    (out / "meta.json").write_text(json.dumps({"kind": "skeleton", "n": None, "seed": seed, "size": size,
                                               "line_px": line_px, "partial": True}))
    labels, skipped = [], 0
    with open(out / "labels.jsonl", "w") as f:     # line by line: an interrupted run keeps its part
        for i, (job, node) in _progress(enumerate(nodes), len(nodes), "skeleton", quiet):
            r = np.random.default_rng(seed * 1_000_003 + i)
            if source == "analytic":
                img = analytic_skeleton(job, node, spec, r, base_noise)
            else:
                fcam, style = cam, None
                if randomize is not None:
                    # a camera and a look per frame: the regressor's input is in plane metres, so the
                    # folder's camera.yaml only names the default one; what varies is the mask it comes from
                    from vision import randomize as rz

                    job, style, _ = randomized_frame(job, node, seed * 1_000_003 + i, randomize)
                    fcam = rz.scene_camera(rz.draw_scene(seed * 1_000_003 + i, randomize).camera,
                                           node_region([(job, node)]), width, height)
                _, mask = render(fcam, job, node, r, image=False, style=style)
                if randomize is not None:
                    # the segmenter's polygon has no holes: fill them as the pipeline's mask would be
                    mask = _fill_holes(mask)
                try:
                    img = skeleton_from_mask(mask, fcam, job, node, spec, r, base_noise)
                except MedialAxisError:
                    skipped += 1
                    continue
            name = f"images/{len(labels):06d}.png"
            cv2.imwrite(str(out / name), np.round(img * 255).astype(np.uint8))
            labels.append(label_of(job, node, name))
            f.write(json.dumps(labels[-1]) + "\n")
            f.flush()
    meta = {"kind": "skeleton", "source": source, "randomize": randomize, "n": len(labels), "skipped": skipped,
            "seed": seed, "size": size,
            "line_px": line_px, "base_noise": list(base_noise), "seconds": round(time.perf_counter() - t0, 1)}
    (out / "meta.json").write_text(json.dumps(meta, indent=1))
    return meta


def _fill_holes(mask: np.ndarray) -> np.ndarray:
    m = mask.astype(np.uint8)
    cs, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    out = np.zeros_like(m)
    cv2.drawContours(out, cs, -1, 1, -1)
    return (out > 0) | mask.astype(bool)


def dataset_kind(folder: str | Path) -> str:
    p = Path(folder) / "meta.json"
    if p.is_file():
        try:
            return str(json.loads(p.read_text()).get("kind", "shapes"))
        except json.JSONDecodeError:
            pass
    return "shapes"
