"""The job's appearance, learned in the cell it runs in: a colour model of this strip against
this scene, so that a food or a light the networks never saw still segments.

At LOAD the strip hangs from the fingers at a pose the robot knows (the stage-I node, or the shape
LOAD's confident frames measured). ``learn(images, shapes, camera, dlo)`` seeds GrabCut with the
projected band of that shape (probably strip), its corridor (probably background) and the rest of
the window (background), and fits two Gaussian mixtures in CIELAB to what GrabCut separates: the
strip's and the background's. ``AppearanceModel`` keeps the mixtures (a few numbers: the session
records them, replay rebuilds the same model from them) and a lookup table of the log-likelihood
ratio over the quantized BGR cube, so that a frame costs one table look-up per pixel.
``AdaptedSegmenter`` is vision.pipeline.ColorSegmenter with that table in place of the fixed
colour threshold: the same corridor, pieces and "two strips" logic.

The model is only used when it separates the strip from the scene on the frames it was learned
from (``ok``: its own mask overlaps GrabCut's by IOU_MIN and takes at most BG_FALSE_MAX of the
background); ``note`` says why not otherwise.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from planning.validate import ConfigError
from vision.pipeline import ColorSegmenter

BITS = 5                 # the look-up table's levels per BGR channel (32: 8 grey levels a bin)
K_STRIP, K_BG = 3, 5     # mixture components: a textured strip has a few shades, a scene more
IOU_MIN = 0.5            # the model's mask against GrabCut's on the learning frames
BG_FALSE_MAX = 0.03      # of the window's background pixels the model may call strip
SCHEMA = 1


def _lab(bgr: np.ndarray) -> np.ndarray:
    """(N, 3) uint8 BGR -> (N, 3) float CIELAB (OpenCV's 8-bit scaling, as vision.pipeline uses)."""
    import cv2

    return cv2.cvtColor(np.ascontiguousarray(bgr, np.uint8).reshape(-1, 1, 3), cv2.COLOR_BGR2LAB
                        ).reshape(-1, 3).astype(np.float64)


@dataclass
class Mixture:
    """A Gaussian mixture in CIELAB: weights (K,), means (K, 3), covariances (K, 3, 3)."""

    weights: np.ndarray
    means: np.ndarray
    covs: np.ndarray

    def log_pdf(self, x: np.ndarray) -> np.ndarray:
        """log p(x) of the rows of ``x`` (N, 3)."""
        comp = np.stack([_comp_logpdf(x, w, mu, C) for w, mu, C in zip(self.weights, self.means, self.covs)], 1)
        m = comp.max(1, keepdims=True)
        return m[:, 0] + np.log(np.exp(comp - m).sum(1))

    def to_dict(self) -> dict:
        return {"weights": np.round(self.weights, 6).tolist(), "means": np.round(self.means, 4).tolist(),
                "covs": np.round(self.covs, 4).tolist()}

    @classmethod
    def from_dict(cls, d: dict, where: str) -> Mixture:
        try:
            w, mu, C = (np.asarray(d[k], float) for k in ("weights", "means", "covs"))
        except (KeyError, TypeError, ValueError):
            raise ConfigError(f"{where}: needs weights, means and covs lists (fix: write it with "
                              f"'dlo-cell adapt')") from None
        K = len(w)
        if K < 1 or mu.shape != (K, 3) or C.shape != (K, 3, 3) or not np.all(np.isfinite(C)):
            raise ConfigError(f"{where}: weights (K,), means (K, 3), covs (K, 3, 3) expected "
                              f"(fix: write it with 'dlo-cell adapt')")
        if np.any(np.linalg.eigvalsh(C) <= 0):
            raise ConfigError(f"{where}: a covariance is not positive definite (fix: write it with 'dlo-cell adapt')")
        if np.any(w < 0) or abs(w.sum() - 1.0) > 1e-3:
            raise ConfigError(f"{where}.weights: must be >= 0 and sum to 1 (fix: write it with 'dlo-cell adapt')")
        return cls(w, mu, C)      # as recorded: the record gives the very same table


def fit_mixture(x: np.ndarray, k: int, iters: int = 30, reg: float = 4.0, seed: int = 0) -> Mixture:
    """EM for a ``k``-component full-covariance Gaussian mixture of the rows of ``x`` (N, 3), from
    a farthest-point start (deterministic for a seed). ``reg`` (Lab units^2) on each diagonal:
    a flat render has near-zero variance in a channel."""
    x = np.asarray(x, float)
    k = max(1, min(k, len(x) // 20))
    rng = np.random.default_rng(seed)
    c = [x[rng.integers(len(x))]]
    for _ in range(1, k):
        d = np.min([((x - ci) ** 2).sum(1) for ci in c], axis=0)
        c.append(x[int(np.argmax(d))])
    mu = np.array(c)
    lab = np.argmin(((x[:, None, :] - mu[None]) ** 2).sum(2), axis=1)
    resp = np.eye(k)[lab]
    eye = np.eye(3) * reg
    prev = -np.inf
    for _ in range(iters):
        nk = resp.sum(0) + 1e-9
        w = nk / nk.sum()
        mu = (resp.T @ x) / nk[:, None]
        covs = np.stack([((resp[:, j, None] * (x - mu[j])).T @ (x - mu[j])) / nk[j] + eye for j in range(k)])
        comp = np.stack([_comp_logpdf(x, w[j], mu[j], covs[j]) for j in range(k)], axis=1)
        m = comp.max(1, keepdims=True)
        ll_n = m[:, 0] + np.log(np.exp(comp - m).sum(1))
        resp = np.exp(comp - ll_n[:, None])
        ll = float(ll_n.mean())
        if ll - prev < 1e-4:
            break
        prev = ll
    return Mixture(w, mu, covs)


def _comp_logpdf(x, w, mu, C):
    d = x - mu
    inv = np.linalg.inv(C)
    return (math.log(max(w, 1e-12)) - 0.5 * ((d @ inv) * d).sum(1)
            - 0.5 * (np.linalg.slogdet(C)[1] + 3 * math.log(2 * math.pi)))


def _cube_lab() -> np.ndarray:
    """The CIELAB colour of each bin centre of the quantized BGR cube, (2^(3 BITS), 3)."""
    n = 1 << BITS
    step = 256 // n
    v = np.arange(n) * step + step // 2
    b, g, r = np.meshgrid(v, v, v, indexing="ij")
    return _lab(np.stack([b, g, r], -1).reshape(-1, 3).astype(np.uint8))


def lut_index(bgr: np.ndarray) -> np.ndarray:
    """The look-up table's index of each pixel of an (..., 3) uint8 BGR image."""
    s = 8 - BITS
    p = np.asarray(bgr, np.uint8)
    return ((p[..., 0].astype(np.int32) >> s) << (2 * BITS)) | ((p[..., 1].astype(np.int32) >> s) << BITS) \
        | (p[..., 2].astype(np.int32) >> s)


@dataclass
class AppearanceModel:
    """This strip's colour against this scene (see the module's doc)."""

    dlo: str                    # the strip profile it was learned for ("" : any)
    strip: Mixture
    background: Mixture
    strip_bgr: tuple            # the strip's mean colour (the look-alike check's reference)
    source: str = ""            # where it was learned ("LOAD frames", a session's path)
    n_frames: int = 0
    fit_iou: float = math.nan   # its mask against GrabCut's on the learning frames
    bg_false: float = math.nan  # fraction of the background it calls strip there
    ok: bool = False
    note: str = ""
    prior: float = 0.0          # log prior ratio strip:background added to the likelihood ratio
    _lut: np.ndarray | None = field(default=None, repr=False, compare=False)

    @property
    def lut(self) -> np.ndarray:
        """float32 log p(strip | colour) - log p(background | colour) per bin of the BGR cube."""
        if self._lut is None:
            lab = _cube_lab()
            self._lut = (self.strip.log_pdf(lab) - self.background.log_pdf(lab) + self.prior).astype(np.float32)
        return self._lut

    def score(self, bgr: np.ndarray) -> np.ndarray:
        """The log-likelihood ratio of each pixel of an (H, W, 3) uint8 BGR image."""
        return self.lut[lut_index(bgr)]

    def applies_to(self, job) -> bool:
        return self.ok and (not self.dlo or self.dlo == getattr(job.dlo, "name", ""))

    def to_dict(self) -> dict:
        return {"schema": SCHEMA, "dlo": self.dlo, "strip": self.strip.to_dict(),
                "background": self.background.to_dict(), "strip_bgr": [round(float(v), 2) for v in self.strip_bgr],
                "source": self.source, "n_frames": int(self.n_frames), "fit_iou": _r(self.fit_iou),
                "bg_false": _r(self.bg_false), "ok": bool(self.ok), "note": self.note, "prior": float(self.prior),
                "bits": BITS}

    @classmethod
    def from_dict(cls, d: dict, where: str = "appearance") -> AppearanceModel:
        if not isinstance(d, dict):
            raise ConfigError(f"{where}: not a mapping (fix: write it with 'dlo-cell adapt')")
        if d.get("schema") != SCHEMA or d.get("bits", BITS) != BITS:
            raise ConfigError(f"{where}: schema {d.get('schema')!r} / bits {d.get('bits')!r}, this build reads "
                              f"schema {SCHEMA} with bits {BITS} (fix: re-run 'dlo-cell adapt')")
        try:
            bgr = tuple(float(v) for v in d["strip_bgr"])
            if len(bgr) != 3:
                raise ValueError
        except (KeyError, TypeError, ValueError):
            raise ConfigError(f"{where}.strip_bgr: three numbers expected (fix: write it with 'dlo-cell adapt')") from None
        return cls(dlo=str(d.get("dlo", "")), strip=Mixture.from_dict(d.get("strip"), f"{where}.strip"),
                   background=Mixture.from_dict(d.get("background"), f"{where}.background"), strip_bgr=bgr,
                   source=str(d.get("source", "")), n_frames=int(d.get("n_frames", 0)),
                   fit_iou=_f(d.get("fit_iou")), bg_false=_f(d.get("bg_false")), ok=bool(d.get("ok", False)),
                   note=str(d.get("note", "")), prior=float(d.get("prior", 0.0)))

    def save(self, path) -> Path:
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(json.dumps(self.to_dict(), indent=1) + "\n")
        return p

    @classmethod
    def load(cls, path) -> AppearanceModel:
        p = Path(path)
        try:
            d = json.loads(p.read_text())
        except FileNotFoundError:
            raise ConfigError(f"{p}: no such appearance file (fix: run 'dlo-cell adapt SESSION.mcap')") from None
        except (OSError, json.JSONDecodeError) as e:
            raise ConfigError(f"{p}: not an appearance JSON ({type(e).__name__}) (fix: re-run 'dlo-cell adapt')") from None
        return cls.from_dict(d, str(p))


def _r(v):
    return None if v is None or not math.isfinite(float(v)) else round(float(v), 4)


def _f(v):
    return math.nan if v is None else float(v)


def default_path(models_dir, dlo_name: str) -> Path:
    """Where ``dlo-cell adapt`` writes a strip's model beside the networks, and Perception finds it."""
    return Path(models_dir) / f"appearance-{dlo_name}.json"


# ------------------------------------------------------------------ learning
@dataclass
class Seed:
    """One learning frame: the window (x0, y0, x1, y1) and GrabCut's strip and background there."""

    box: tuple
    strip: np.ndarray      # (h, w) bool
    background: np.ndarray


def band_seed(image: np.ndarray, shape_xy: np.ndarray, camera, thickness: float, free_length: float,
              gripper_xy=None, iters: int = 3) -> Seed | None:
    """GrabCut in the window around the known shape ``shape_xy`` (N, 2 plane metres): the band of the
    strip's width along it is probably strip, the corridor a quarter of the free length around it
    probably background, the rest of the window background; the fingers (``gripper_xy``) are
    background. None when the shape is not in view or GrabCut gives no strip near the band."""
    import cv2

    img = np.asarray(image)
    H, W = img.shape[:2]
    px = camera.project(np.asarray(shape_xy, float)[:, :2])
    if not np.all(np.isfinite(px)):
        return None
    mpp = camera.metres_per_pixel(np.asarray(shape_xy, float)[len(shape_xy) // 2, :2])
    w = max(2.0, thickness / mpp)
    r = max(3 * w, 0.25 * free_length / mpp)
    x0, y0 = int(max(0, px[:, 0].min() - 1.6 * r)), int(max(0, px[:, 1].min() - 1.6 * r))
    x1, y1 = int(min(W, px[:, 0].max() + 1.6 * r)), int(min(H, px[:, 1].max() + 1.6 * r))
    if x1 - x0 < 16 or y1 - y0 < 16:
        return None
    crop = np.ascontiguousarray(img[y0:y1, x0:x1])
    line = np.round((px - (x0, y0)) * 4).astype(np.int32).reshape(-1, 1, 2)
    gc = np.full(crop.shape[:2], cv2.GC_BGD, np.uint8)
    cv2.polylines(gc, [line], False, cv2.GC_PR_BGD, thickness=int(round(2 * r)), shift=2)
    cv2.polylines(gc, [line], False, cv2.GC_PR_FGD, thickness=max(1, int(round(w))), shift=2)
    band = gc == cv2.GC_PR_FGD
    if gripper_xy is not None:
        g = camera.project(np.asarray(gripper_xy, float)[None, :2])[0] - (x0, y0)
        if np.all(np.isfinite(g)):
            cv2.circle(gc, (int(round(g[0])), int(round(g[1]))), int(round(1.5 * w + 2)), cv2.GC_BGD, -1)
    if (gc == cv2.GC_BGD).sum() < 50 or (gc == cv2.GC_PR_FGD).sum() < 20:
        return None
    bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    # at half resolution where the strip is 6 px or more across (GrabCut's cost is per pixel)
    half = w >= 6.0
    g_in = gc[::2, ::2].copy() if half else gc
    # GrabCut's colour models start from k-means on OpenCV's process-wide RNG: seeded here, the
    # seed is a function of this frame alone, not of what else used that RNG in the process before
    # (unseeded, the dry run's learned appearance, and so which frames it found usable, depended on
    # which tests had run in the interpreter before it)
    cv2.setRNGSeed(0)
    try:
        cv2.grabCut(cv2.resize(crop, (g_in.shape[1], g_in.shape[0]), interpolation=cv2.INTER_AREA) if half else crop,
                    g_in, None, bgd, fgd, iters, cv2.GC_INIT_WITH_MASK)
    except cv2.error:
        return None
    if half:
        g_in = cv2.resize(g_in, (gc.shape[1], gc.shape[0]), interpolation=cv2.INTER_NEAREST)
    fg = ((g_in == cv2.GC_FGD) | (g_in == cv2.GC_PR_FGD)).astype(np.uint8)
    n, cc = cv2.connectedComponents(fg, connectivity=8)
    hit = np.bincount(cc[band & (fg > 0)].ravel(), minlength=n)
    hit[0] = 0
    if hit.max() < 10:
        return None
    strip = np.isin(cc, np.nonzero(hit >= 0.2 * hit.max())[0])
    # GrabCut took the strip for the scene or the scene for the strip: no seed from this frame
    if not 0.3 <= strip.sum() / max(1, band.sum()) <= 3.0:
        return None
    k = np.ones((3, 3), np.uint8)
    # the strip's own pixels: its core (a half-resolution cut is a pixel coarser at the edges)
    core = cv2.erode(strip.astype(np.uint8), k, iterations=2 if half else 1).astype(bool)
    bg = ~cv2.dilate(strip.astype(np.uint8), k, iterations=max(2, int(round(0.5 * w)))).astype(bool)
    return Seed((x0, y0, x1, y1), core if core.sum() >= 20 else strip, bg)


def _sample(x: np.ndarray, n: int, rng) -> np.ndarray:
    return x if len(x) <= n else x[rng.choice(len(x), n, replace=False)]


def learn(images, shapes, camera, dlo, grippers=None, source: str = "", n_max: int = 3000,
          seed: int = 0) -> AppearanceModel:
    """The strip's and the scene's colour mixtures from frames of the strip at known shapes
    (``shapes[i]`` (N, 2+) plane metres in ``images[i]``; ``grippers[i]`` the fingers, optional).
    Raises ValueError when no frame gives a seed (the shape out of view, GrabCut finds nothing)."""
    rng = np.random.default_rng(seed)
    seeds, fs, bs = [], [], []
    grippers = list(grippers) if grippers is not None else [None] * len(images)
    for img, shp, g in zip(images, shapes, grippers):
        s = band_seed(img, np.asarray(shp, float), camera, dlo.thickness, dlo.free_length, g)
        if s is None:
            continue
        x0, y0, x1, y1 = s.box
        crop = np.asarray(img)[y0:y1, x0:x1]
        seeds.append((np.asarray(img), s))
        fs.append(crop[s.strip])
        bs.append(crop[s.background])
    if not seeds:
        raise ValueError("no frame shows the strip where its known shape puts it (no appearance learned)")
    f_bgr = _sample(np.concatenate(fs), n_max, rng)
    b_bgr = _sample(np.concatenate(bs), 2 * n_max, rng)
    strip, bg = fit_mixture(_lab(f_bgr), K_STRIP, seed=seed), fit_mixture(_lab(b_bgr), K_BG, seed=seed)
    model = AppearanceModel(dlo=str(getattr(dlo, "name", "")), strip=strip, background=bg,
                            strip_bgr=tuple(float(v) for v in f_bgr.mean(0)), source=source, n_frames=len(seeds))
    # the model is its record (rounded): what a session or a file holds gives the very same table
    model = AppearanceModel.from_dict(model.to_dict())
    # judged on its own learning frames: does the table give back GrabCut's strip and leave the scene?
    inter = union = false = n_bg = 0
    for img, s in seeds:
        x0, y0, x1, y1 = s.box
        m = smoothed(model, img[y0:y1, x0:x1]) > 0
        inter += int((m & s.strip).sum())
        union += int((m | s.strip).sum())
        false += int((m & s.background).sum())
        n_bg += int(s.background.sum())
    model.fit_iou, model.bg_false = inter / max(1, union), false / max(1, n_bg)
    why = []
    if model.fit_iou < IOU_MIN:
        why.append(f"its mask overlaps the strip's by IoU {model.fit_iou:.2f} (< {IOU_MIN})")
    if model.bg_false > BG_FALSE_MAX:
        why.append(f"it takes {100 * model.bg_false:.1f} % of the scene for strip (> {100 * BG_FALSE_MAX:.0f} %)")
    model.ok = not why
    model.note = "; ".join(why) if why else f"learned from {len(seeds)} frames"
    return model


def smoothed(model: AppearanceModel, bgr: np.ndarray) -> np.ndarray:
    """The log-likelihood ratio averaged over 3x3 pixels (a textured strip's speckle and a pixel
    of noise do not flip a pixel alone)."""
    import cv2

    return cv2.blur(model.score(bgr), (3, 3))


class AdaptedSegmenter(ColorSegmenter):
    """ColorSegmenter whose pixels are the learned model's (strip more likely than the scene)."""

    def __init__(self, model: AppearanceModel, min_area_px: int = 30):
        super().__init__(tuple(model.strip_bgr), min_area_px=min_area_px)
        self.model = model
        self.max_width_px = 0.0     # > 0: regions wider than this are not the strip (set per frame)

    def classify_window(self, image: np.ndarray, box) -> np.ndarray:
        """The window classified with a margin of the widest strip around it: a patch of the strip's
        colour that the window's border cuts is still seen as wide as it is."""
        H, W = image.shape[:2]
        x0, y0, x1, y1 = box
        p = int(np.ceil(self.max_width_px)) + 2
        a, b, c, d = max(0, x0 - p), max(0, y0 - p), min(W, x1 + p), min(H, y1 + p)
        return self.classify(image[b:d, a:c])[y0 - b:y1 - b, x0 - a:x1 - a]

    def classify(self, img: np.ndarray) -> np.ndarray:
        import cv2

        m = (smoothed(self.model, img) > 0).astype(np.uint8)
        w = int(round(self.max_width_px))
        if w >= 3:
            # a thing of the strip's colour much wider than the strip (a patch of the same food on
            # the table, a bowl) is no strip, joined to it or not: what a disk wider than the strip
            # fits into goes, with a margin of half the strip's width (its blurred rim)
            k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (w, w))
            rim = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (w // 2 * 2 + 1,) * 2)
            blob = cv2.dilate(cv2.morphologyEx(m, cv2.MORPH_OPEN, k), rim)
            m &= 1 - blob
        return m
