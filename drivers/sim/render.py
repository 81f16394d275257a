"""Renderer for the mock camera and the camera-like datasets.

Draws, through a ``PinholeCamera`` looking at the placement plane: background and
clutter, the tray (a box whose top is where the strip's lower face rests), the
strip (its centreline thickened to the DLO's thickness in the plane, in the food
colour with texture along its length and darker edges), the gripper (two finger
pads and the body around the held end), then lighting gain/offset/gradient, blur
and noise. Every random choice comes from the caller's ``numpy`` Generator, so a
seed gives the same image. ``render_with_mask`` also returns the visible strip
pixels (bool HxW, before blur/noise: the segmentation label).

The strip's centreline rests at ``surface_height`` (the planner's model), so the
tray top is drawn half a thickness lower.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from drivers.camera_model import PinholeCamera
from planning.frames import GripperGeometry
from planning.job import DLO

_SHIFT = 4                     # sub-pixel bits for OpenCV's polygon fill
_ONE = float(1 << _SHIFT)


@dataclass(frozen=True)
class RenderStyle:
    background_bgr: tuple[int, int, int] = (95, 100, 105)
    background_jitter: int = 35            # per-scene +- on each channel
    clutter: tuple[int, int] = (3, 9)      # number of background shapes (min, max)
    clutter_food_like: float = 0.15        # chance a clutter shape takes a food-like colour
    texture: float = 0.10                  # relative colour variation along the strip
    edge_shade: float = 0.25               # edges this much darker than the core
    gain: tuple[float, float] = (0.85, 1.15)
    offset: tuple[float, float] = (-15.0, 15.0)
    gradient: float = 0.20                 # max relative brightness change across the image
    blur_sigma: tuple[float, float] = (0.0, 1.0)
    noise_sigma: tuple[float, float] = (1.0, 4.0)
    tray_bgr: tuple[int, int, int] = (205, 205, 210)
    tray_thickness: float = 0.015          # m
    tray_depth: float = 0.30               # m, across the plane
    gripper_bgr: tuple[int, int, int] = (45, 45, 50)
    finger_bgr: tuple[int, int, int] = (150, 150, 155)
    draw_tray: bool = True
    draw_gripper: bool = True
    # domain randomisation (vision.randomize); the defaults draw the scene as before, with the same draws
    texture_family: str = "sines"          # sines | plain | stripes | marbling | speckle | holes | fat_edges
    #                                        | skin | fibres | mottled | crust
    second_bgr: tuple[int, int, int] = (200, 215, 235)   # fat / skin / vein / speck colour
    pattern_scale: float = 1.0             # pattern period relative to the strip thickness
    pattern_amount: float = 0.6            # pattern strength (0..1)
    specular: float = 0.0                  # glints along the strip's crown (0: matte)
    light_tint: tuple[float, float, float] = (1.0, 1.0, 1.0)   # per-channel light gain (coloured light)
    background_family: str = "flat"        # flat | gradient | noise | checker | wood | fabric | tiles
    background2_bgr: tuple[int, int, int] = (60, 60, 60)
    tray_family: str = "plain"             # plain | brushed | dark | coloured | board | parchment
    motion_blur: tuple[float, float] = (0.0, 0.0)   # (length px, angle rad)
    jpeg_quality: int = 0                  # 0: no compression

    @classmethod
    def clean(cls) -> RenderStyle:
        """Exact geometry: plain background, no clutter, texture, lighting, blur or noise."""
        return cls(background_jitter=0, clutter=(0, 0), texture=0.0, edge_shade=0.0, gain=(1.0, 1.0),
                   offset=(0.0, 0.0), gradient=0.0, blur_sigma=(0.0, 0.0), noise_sigma=(0.0, 0.0))

    def with_(self, **kw) -> RenderStyle:
        return replace(self, **kw)


def _as_xyphi(strip) -> np.ndarray:
    """(N, 3) [x, y, phi]; a (N, 2) polyline gets its tangent angles from differences."""
    if strip is None:
        return np.zeros((0, 3))
    a = np.asarray(strip, dtype=float)
    if a.size == 0:
        return np.zeros((0, 3))
    a = a.reshape(len(a), -1)
    if a.shape[1] >= 3:
        return a[:, :3]
    d = np.gradient(a[:, :2], axis=0) if len(a) > 1 else np.array([[0.0, 1.0]])
    return np.column_stack([a[:, :2], np.arctan2(d[:, 1], d[:, 0])])


def _fixed(px) -> np.ndarray:
    return np.round(np.asarray(px) * _ONE).astype(np.int32)


def _usable(cam: PinholeCamera, pts2: np.ndarray, px: np.ndarray) -> bool:
    """In front of the camera and not absurdly far outside the image (OpenCV int limits)."""
    if np.any(cam.depth(pts2) <= 1e-6) or not np.all(np.isfinite(px)):
        return False
    lim = 8.0 * max(cam.width, cam.height)
    return bool(np.all(np.abs(px) < lim))


class SceneRenderer:
    """One scene (camera, style, tray, clutter) rendered for many strip poses.

    The static layer (background, clutter, tray) is drawn once; each ``render`` call
    draws the strip and the gripper and applies this frame's lighting, blur and noise.
    """

    def __init__(self, camera: PinholeCamera, dlo: DLO, *, tray=None, style: RenderStyle | None = None,
                 rng: np.random.Generator | None = None, geometry: GripperGeometry | None = None,
                 noise_bank: bool = True):
        self.camera = camera
        self.noise_bank = noise_bank
        self._bank = None
        self.dlo = dlo
        self.style = style or RenderStyle()
        self.rng = rng if rng is not None else np.random.default_rng(0)
        self.geometry = geometry or GripperGeometry()
        self.tray = tray
        # texture along the strip: a few random sinusoids in s, fixed for the scene
        n = 4
        self._tex = (self.rng.uniform(20.0, 120.0, n), self.rng.uniform(0, 2 * np.pi, n),
                     self.rng.uniform(0.3, 1.0, n))
        self.background = self._static_layer()
        # image-space food patterns: one draw per scene, only for the families that need it
        self._pattern_seed = int(self.rng.integers(2 ** 31)) if self.style.texture_family in _IMAGE_PATTERNS else 0

    # -- static layer ---------------------------------------------------------------
    def _static_layer(self) -> np.ndarray:
        st, rng, cam = self.style, self.rng, self.camera
        H, W = cam.height, cam.width
        base = np.array(st.background_bgr, dtype=float)
        if st.background_jitter:
            base = base + rng.integers(-st.background_jitter, st.background_jitter + 1, 3)
        img = np.empty((H, W, 3), np.uint8)
        img[:] = np.clip(base, 0, 255).astype(np.uint8)
        if st.background_family != "flat":
            img = _background_pattern(st.background_family, base, st.background2_bgr, (H, W), rng)
        lo, hi = st.clutter
        for _ in range(int(rng.integers(lo, hi + 1)) if hi > 0 else 0):
            self._clutter_shape(img, rng)
        if st.draw_tray and self.tray is not None:
            self._draw_tray(img)
        return img

    def _clutter_shape(self, img, rng) -> None:
        H, W = img.shape[:2]
        if rng.random() < self.style.clutter_food_like:
            c = np.array(self.dlo.color_bgr, float) * rng.uniform(0.7, 1.3) + rng.integers(-30, 31, 3)
        else:
            c = rng.integers(0, 256, 3)
        color = tuple(int(v) for v in np.clip(c, 0, 255))
        kind = int(rng.integers(0, 3))
        cx, cy = int(rng.integers(0, W)), int(rng.integers(0, H))
        if kind == 0:
            w, h = int(rng.integers(10, W // 3)), int(rng.integers(10, H // 3))
            cv2.rectangle(img, (cx - w // 2, cy - h // 2), (cx + w // 2, cy + h // 2), color, -1)
        elif kind == 1:
            ax = (int(rng.integers(5, W // 5)), int(rng.integers(5, H // 5)))
            cv2.ellipse(img, (cx, cy), ax, float(rng.uniform(0, 180)), 0, 360, color, -1)
        else:
            p2 = (int(rng.integers(0, W)), int(rng.integers(0, H)))
            cv2.line(img, (cx, cy), p2, color, int(rng.integers(1, 8)))

    def _draw_tray(self, img) -> None:
        height, x_range = self.tray
        x0, x1 = (float(v) for v in x_range)
        top = float(height) - 0.5 * self.dlo.thickness
        bot = top - self.style.tray_thickness
        d = 0.5 * self.style.tray_depth
        zc = 1.0 if self.camera.camera_in_plane[2] >= 0 else -1.0
        near, far = zc * d, -zc * d
        top_face = np.array([[x0, top, far], [x1, top, far], [x1, top, near], [x0, top, near]])
        front = np.array([[x0, top, near], [x1, top, near], [x1, bot, near], [x0, bot, near]])
        c = np.array(self.style.tray_bgr, float)
        textured = self.style.tray_family in _TRAY_TEXTURES
        area = np.zeros(img.shape[:2], np.uint8) if textured else None
        for face, shade in ((top_face, 1.0), (front, 0.75)):
            if np.any(self.camera.to_camera(face)[:, 2] <= 1e-6):
                continue
            px = self.camera.project3(face)
            if not np.all(np.abs(px) < 8 * max(img.shape)):
                continue
            cv2.fillConvexPoly(img, _fixed(px), tuple(float(v) for v in np.clip(c * shade, 0, 255)),
                               cv2.LINE_AA, _SHIFT)
            if textured:
                cv2.fillConvexPoly(area, _fixed(px), 1, cv2.LINE_8, _SHIFT)
        if textured and area.any():
            field = _TRAY_TEXTURES[self.style.tray_family](area.shape, self.rng)
            sel = area > 0
            img[sel] = np.clip(img[sel].astype(np.float32) * field[sel][:, None], 0, 255).astype(np.uint8)

    # -- per frame ------------------------------------------------------------------
    def _strip_quads(self, xyphi: np.ndarray, half: float, lo: float | None = None):
        """Projected quads (n-1, 4, 2) of the band |offset| <= half around the centreline
        (``lo`` given: the band lo <= offset <= half, one side only)."""
        n = np.column_stack([-np.sin(xyphi[:, 2]), np.cos(xyphi[:, 2])])
        left = xyphi[:, :2] + half * n
        right = xyphi[:, :2] - half * n if lo is None else xyphi[:, :2] + lo * n
        pts = np.vstack([left, right])
        px = self.camera.project(pts)
        ok_pt = (self.camera.depth(pts) > 1e-6) & np.all(np.isfinite(px), axis=1) \
            & np.all(np.abs(px) < 8.0 * max(self.camera.width, self.camera.height), axis=1)
        m = len(xyphi)
        pl, pr = px[:m], px[m:]
        okl, okr = ok_pt[:m], ok_pt[m:]
        quads = np.stack([pl[:-1], pl[1:], pr[1:], pr[:-1]], axis=1)
        ok = okl[:-1] & okl[1:] & okr[1:] & okr[:-1]
        return quads, ok

    def _draw_strip(self, img, mask, xyphi) -> None:
        if len(xyphi) < 2:
            return
        st = self.style
        t = self.dlo.thickness
        seg = np.linalg.norm(np.diff(xyphi[:, :2], axis=0), axis=1)
        s_mid = np.concatenate([[0.0], np.cumsum(seg)])[:-1] + 0.5 * seg
        freq, phase, amp = self._tex
        f = (amp[None, :] * np.sin(freq[None, :] * s_mid[:, None] + phase[None, :])).sum(1) / amp.sum()
        base = np.array(self.dlo.color_bgr, float)
        outer, ok_o = self._strip_quads(xyphi, 0.5 * t)
        inner, ok_i = self._strip_quads(xyphi, 0.3 * t) if st.edge_shade > 0 else (outer, ok_o)
        fam = st.texture_family
        second = np.array(st.second_bgr, float)
        if fam == "stripes":       # bands across the strip, period a few thicknesses
            period = max(1e-4, 3.0 * st.pattern_scale * t)
            band = (np.sin(2 * np.pi * s_mid / period + freq[0]) > 0).astype(float) * st.pattern_amount
        else:
            band = np.zeros(len(s_mid))
        own = np.zeros(mask.shape, np.uint8) if fam in _IMAGE_PATTERNS else None
        for i in range(len(outer)):
            if not ok_o[i]:
                continue
            col = np.clip(base * (1.0 + st.texture * f[i]), 0, 255)
            col = (1.0 - band[i]) * col + band[i] * second
            q = _fixed(outer[i])
            cv2.fillConvexPoly(mask, q, 255, cv2.LINE_8, _SHIFT)
            if own is not None:
                cv2.fillConvexPoly(own, q, 1, cv2.LINE_8, _SHIFT)
            cv2.fillConvexPoly(img, q, tuple(float(v) for v in col * (1.0 - st.edge_shade)), cv2.LINE_8, _SHIFT)
            if st.edge_shade > 0 and ok_i[i]:
                cv2.fillConvexPoly(img, _fixed(inner[i]), tuple(float(v) for v in col), cv2.LINE_8, _SHIFT)
        if fam in ("fat_edges", "skin", "crust"):
            w = (0.1 + 0.3 * st.pattern_amount) * t
            sides = (1.0,) if fam == "skin" else (1.0, -1.0)
            for sgn in sides:
                self._band(img, xyphi, sgn, 0.5 * t - w, 0.5 * t, second)
        if fam == "fibres":
            for j, off in enumerate(np.linspace(-0.35, 0.35, 5) * t):
                self._band(img, xyphi, 1.0, off - 0.03 * t, off + 0.03 * t, second * (0.9 + 0.05 * j))
        if st.specular > 0:
            self._glints(img, xyphi, s_mid, t, base)
        if own is not None and own.any():
            _IMAGE_PATTERNS[fam](img, mask, own, self.background, st, np.random.default_rng(self._pattern_seed))

    def _band(self, img, xyphi, sgn: float, lo: float, hi: float, color) -> None:
        """Paint the band lo <= offset <= hi on side ``sgn`` of the centreline (the mask is unchanged)."""
        if sgn < 0:
            xyphi = xyphi.copy()
            xyphi[:, 2] += np.pi       # the normal flips: the other side
        quads, ok = self._strip_quads(xyphi, hi, lo)
        c = tuple(float(v) for v in np.clip(color, 0, 255))
        for q, good in zip(quads, ok):
            if good:
                cv2.fillConvexPoly(img, _fixed(q), c, cv2.LINE_8, _SHIFT)

    def _glints(self, img, xyphi, s_mid, t, base) -> None:
        """Specular highlights: short bright patches on the crown, where the light catches the surface."""
        st = self.style
        freq, phase, _ = self._tex
        on = np.sin(0.5 * freq[1] * s_mid + phase[1]) > 0.35
        quads, ok = self._strip_quads(xyphi, 0.12 * t, -0.06 * t)
        col = np.clip((1.0 - st.specular) * base + st.specular * 255.0, 0, 255)
        for q, good, lit in zip(quads, ok, on):
            if good and lit:
                cv2.fillConvexPoly(img, _fixed(q), tuple(float(v) for v in col), cv2.LINE_8, _SHIFT)

    def _gripper_polys(self, gripper_xyphi) -> list[tuple[np.ndarray, tuple]]:
        x, y, phi = (float(v) for v in gripper_xyphi)
        g = self.geometry
        tv = np.array([np.cos(phi), np.sin(phi)])
        nv = np.array([-np.sin(phi), np.cos(phi)])
        p = np.array([x, y])
        half = 0.5 * self.dlo.thickness

        def rect(a0, a1, b0, b1):  # a along the strip tangent, b across it
            return np.array([p + a0 * tv + b0 * nv, p + a1 * tv + b0 * nv,
                             p + a1 * tv + b1 * nv, p + a0 * tv + b1 * nv])

        fl, fw = g.finger_length, g.finger_width
        polys = [(rect(0.0, fl, half, half + fw), self.style.finger_bgr),
                 (rect(0.0, fl, -half - fw, -half), self.style.finger_bgr),
                 (rect(fl, fl + g.body_length, -max(g.body_radius, half + fw), max(g.body_radius, half + fw)),
                  self.style.gripper_bgr)]
        return polys

    def _draw_gripper(self, img, mask, gripper_xyphi) -> None:
        for poly, color in self._gripper_polys(gripper_xyphi):
            px = self.camera.project(poly)
            if not _usable(self.camera, poly, px):
                continue
            q = _fixed(px)
            cv2.fillConvexPoly(img, q, tuple(float(v) for v in color), cv2.LINE_AA, _SHIFT)
            cv2.fillConvexPoly(mask, q, 0, cv2.LINE_8, _SHIFT)

    def _noise(self, rng, shape) -> np.ndarray:
        """Unit Gaussian noise. A video scene reuses one bank shifted by a random offset per
        frame (drawing 1e6 normals per frame would cost more than the whole render)."""
        if not self.noise_bank:
            return rng.standard_normal(shape, dtype=np.float32)
        if self._bank is None:
            self._bank = rng.standard_normal(shape, dtype=np.float32)
        dy, dx = int(rng.integers(0, shape[0])), int(rng.integers(0, shape[1]))
        return np.roll(self._bank, (dy, dx), axis=(0, 1))

    def _photometric(self, img: np.ndarray, rng) -> np.ndarray:
        st = self.style
        H, W = img.shape[:2]
        out = img.astype(np.float32)
        gain = float(rng.uniform(*st.gain)) if st.gain[1] > st.gain[0] else float(st.gain[0])
        off = float(rng.uniform(*st.offset)) if st.offset[1] > st.offset[0] else float(st.offset[0])
        if st.gradient > 0:
            a = float(rng.uniform(0, 2 * np.pi))
            g = float(rng.uniform(-st.gradient, st.gradient))
            c = np.array([[-1.0, 1.0]]) * 0.5 * np.cos(a) + np.array([[-1.0], [1.0]]) * 0.5 * np.sin(a)
            corners = (gain * (1.0 + g * c)).astype(np.float32)       # a linear field is exact
            field = cv2.resize(corners, (W, H), interpolation=cv2.INTER_LINEAR)
            out *= field[..., None]
        elif gain != 1.0:
            out *= gain
        if st.light_tint != (1.0, 1.0, 1.0):
            out *= np.asarray(st.light_tint, np.float32)[None, None, :]
        if off:
            out += off
        lo, hi = st.blur_sigma
        sigma = float(rng.uniform(lo, hi)) if hi > lo else float(lo)
        if sigma > 0.05:
            out = cv2.GaussianBlur(out, (0, 0), sigma)
        if st.motion_blur[0] >= 1.0:
            out = cv2.filter2D(out, -1, _motion_kernel(*st.motion_blur))
        lo, hi = st.noise_sigma
        ns = float(rng.uniform(lo, hi)) if hi > lo else float(lo)
        if ns > 0:
            out += self._noise(rng, out.shape) * np.float32(ns)
        out += 0.5
        np.clip(out, 0, 255, out=out)
        out = out.astype(np.uint8)
        if st.jpeg_quality > 0:
            _, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, int(st.jpeg_quality)])
            out = cv2.imdecode(buf, cv2.IMREAD_COLOR)
        return out

    def render(self, strip_xyphi, gripper_xyphi=None, rng: np.random.Generator | None = None
               ) -> tuple[np.ndarray, np.ndarray]:
        """(BGR uint8 image, visible strip mask bool) for this frame."""
        rng = self.rng if rng is None else rng
        img = self.background.copy()
        mask = np.zeros(img.shape[:2], np.uint8)
        self._draw_strip(img, mask, _as_xyphi(strip_xyphi))
        if self.style.draw_gripper and gripper_xyphi is not None:
            self._draw_gripper(img, mask, gripper_xyphi)
        return self._photometric(img, rng), mask > 0


# ----------------------------------------------------------------------------- randomised appearance
# Pure helpers of the domain-randomised styles (vision.randomize): fields in [0, 2] multiply colours.

def _smooth_noise(shape, sigma: float, rng) -> np.ndarray:
    """Zero-mean, unit-std Gaussian noise low-passed at ``sigma`` px (drawn at a coarse grid and resized)."""
    H, W = shape
    step = max(1, int(sigma / 2))
    small = rng.standard_normal((max(2, H // step + 2), max(2, W // step + 2))).astype(np.float32)
    small = cv2.GaussianBlur(small, (0, 0), max(0.5, sigma / step))
    f = cv2.resize(small, (W + step * 2, H + step * 2), interpolation=cv2.INTER_LINEAR)[:H, :W]
    return (f - f.mean()) / max(float(f.std()), 1e-6)


def _background_pattern(family: str, base, second, shape, rng) -> np.ndarray:
    H, W = shape
    a = np.asarray(base, np.float32)
    b = np.asarray(second, np.float32)
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    if family == "gradient":
        ang = float(rng.uniform(0, 2 * np.pi))
        u = (np.cos(ang) * xx + np.sin(ang) * yy)
        w = ((u - u.min()) / max(float(np.ptp(u)), 1.0))[..., None]
    elif family == "noise":
        w = np.clip(0.5 + 0.25 * _smooth_noise(shape, float(rng.uniform(3, 30)), rng), 0, 1)[..., None]
    elif family == "checker":
        c = float(rng.uniform(12, 60))
        w = (((xx // c) + (yy // c)) % 2)[..., None]
    elif family == "wood":
        period = float(rng.uniform(6, 25))
        warp = 6.0 * _smooth_noise(shape, 20.0, rng)
        w = (0.5 + 0.5 * np.sin(2 * np.pi * (yy + warp) / period))[..., None] * 0.6
    elif family == "fabric":    # a woven cross-hatch
        p = float(rng.uniform(3, 9))
        w = (0.5 + 0.25 * np.sin(2 * np.pi * xx / p) * np.sin(2 * np.pi * yy / p)
             + 0.1 * _smooth_noise(shape, 1.5, rng))[..., None]
    elif family == "tiles":     # square tiles with grout lines
        c = float(rng.uniform(25, 80))
        g = max(1.0, c * 0.06)
        w = (((xx % c) < g) | ((yy % c) < g)).astype(np.float32)[..., None]
    else:
        raise ValueError(f"background_family: unknown {family!r}")
    img = (1.0 - w) * a + w * b
    return np.clip(img, 0, 255).astype(np.uint8)


def _brushed(shape, rng):
    n = rng.standard_normal((shape[0], 1)).astype(np.float32)
    return 1.0 + 0.08 * np.repeat(n, shape[1], axis=1)     # brushed steel: streaks along the tray


def _board(shape, rng):
    H, W = shape
    yy = np.mgrid[0:H, 0:W][0].astype(np.float32)
    return 1.0 + 0.12 * np.sin(2 * np.pi * (yy + 8 * _smooth_noise(shape, 25.0, rng)) / rng.uniform(4, 12))


def _parchment(shape, rng):
    return 1.0 + 0.05 * _smooth_noise(shape, 2.0, rng) + 0.04 * _smooth_noise(shape, 15.0, rng)


_TRAY_TEXTURES = {"brushed": _brushed, "board": _board, "parchment": _parchment}


def _width_px(own: np.ndarray) -> float:
    """The strip's mean width in px: area over half the perimeter."""
    area = float(own.sum())
    cs, _ = cv2.findContours(own, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    per = sum(cv2.arcLength(c, True) for c in cs)
    return max(1.0, 2.0 * area / max(per, 1.0))


def _mix_in(img, sel, color, weight) -> None:
    """img[sel] <- (1 - weight) img + weight color (weight per selected pixel or scalar)."""
    w = np.asarray(weight, np.float32)
    w = w[..., None] if w.ndim else w
    img[sel] = np.clip((1.0 - w) * img[sel].astype(np.float32) + w * np.asarray(color, np.float32),
                       0, 255).astype(np.uint8)


def _bbox(own: np.ndarray, pad: int):
    ys, xs = np.nonzero(own)
    H, W = own.shape
    return (slice(max(0, ys.min() - pad), min(H, ys.max() + pad + 1)),
            slice(max(0, xs.min() - pad), min(W, xs.max() + pad + 1)))


def _pat_marbling(img, mask, own, background, st, rng) -> None:
    """Fat veins: the zero set of a smooth noise field, a vein's width set by the amount."""
    box = _bbox(own, 2)
    wpx = _width_px(own)
    n = _smooth_noise(own[box].shape, max(1.0, 0.5 * st.pattern_scale * wpx), rng)
    vein = np.clip(1.0 - np.abs(n) / (0.15 + 0.35 * st.pattern_amount), 0.0, 1.0)
    sel = own[box] > 0
    sub = img[box]
    _mix_in(sub, sel, st.second_bgr, vein[sel] * 0.9)


def _pat_speckle(img, mask, own, background, st, rng) -> None:
    box = _bbox(own, 2)
    sel = own[box] > 0
    dots = rng.random(sel.shape) < 0.02 + 0.08 * st.pattern_amount
    if st.pattern_scale > 2.0:
        dots = cv2.dilate(dots.astype(np.uint8), np.ones((2, 2), np.uint8)) > 0
    sub = img[box]
    _mix_in(sub, sel & dots, st.second_bgr, 0.85)


def _pat_mottled(img, mask, own, background, st, rng) -> None:
    """Large blotches of the second colour and bright flecks."""
    box = _bbox(own, 2)
    wpx = _width_px(own)
    sel = own[box] > 0
    n = _smooth_noise(sel.shape, max(1.5, 1.5 * st.pattern_scale * wpx), rng)
    w = np.clip(0.5 + 0.4 * n, 0, 1) * st.pattern_amount
    sub = img[box]
    _mix_in(sub, sel, st.second_bgr, w[sel])
    flecks = sel & (rng.random(sel.shape) < 0.03)
    _mix_in(sub, flecks, (235, 240, 245), 0.7)


def _pat_crust(img, mask, own, background, st, rng) -> None:
    box = _bbox(own, 2)
    sel = own[box] > 0
    sub = img[box]
    _mix_in(sub, sel & (rng.random(sel.shape) < 0.05 + 0.1 * st.pattern_amount), st.second_bgr, 0.8)


def _pat_holes(img, mask, own, background, st, rng) -> None:
    """Small holes through the strip: the background shows through and they leave the label."""
    ys, xs = np.nonzero(own)
    wpx = _width_px(own)
    if wpx < 5.0:
        return          # a hole narrower than a pixel or two would not show
    n = int(min(40, max(1, st.pattern_amount * len(ys) / (wpx * wpx) * 0.3)))
    hole = np.zeros(own.shape, np.uint8)
    for j in rng.choice(len(ys), size=min(n, len(ys)), replace=False):
        ax = (max(1, int(rng.uniform(0.1, 0.25) * wpx)), max(1, int(rng.uniform(0.1, 0.25) * wpx)))
        cv2.ellipse(hole, (int(xs[j]), int(ys[j])), ax, float(rng.uniform(0, 180)), 0, 360, 1, -1)
    sel = (hole > 0) & (own > 0)
    # keep the strip in one piece: a hole is only where the strip is well wider than it
    inner = cv2.erode(own, np.ones((3, 3), np.uint8), iterations=max(1, int(0.15 * wpx))) > 0
    sel &= inner
    img[sel] = background[sel]
    mask[sel] = 0


_IMAGE_PATTERNS = {"marbling": _pat_marbling, "speckle": _pat_speckle, "mottled": _pat_mottled,
                   "crust": _pat_crust, "holes": _pat_holes}


def _motion_kernel(length: float, angle: float) -> np.ndarray:
    n = int(np.ceil(length)) | 1
    k = np.zeros((n, n), np.float32)
    c = (n - 1) / 2.0
    d = np.array([np.cos(angle), np.sin(angle)]) * (length - 1) / 2.0
    cv2.line(k, (int(round(c - d[0])), int(round(c - d[1]))), (int(round(c + d[0])), int(round(c + d[1]))), 1.0, 1)
    return k / max(float(k.sum()), 1e-6)


def _extras(extras, gripper_xyphi, tray, style, geometry):
    """INTERFACES.md's positional ``extras`` dict (gripper, tray, style, geometry) or the keywords."""
    ex = dict(extras or {})
    return (ex.get("gripper", gripper_xyphi), ex.get("tray", tray), ex.get("style", style),
            ex.get("geometry", geometry))


def render_with_mask(camera: PinholeCamera, strip_xyphi, dlo: DLO, extras: dict | None = None,
                     rng: np.random.Generator | None = None, *, gripper_xyphi=None, tray=None,
                     style: RenderStyle | None = None, geometry: GripperGeometry | None = None
                     ) -> tuple[np.ndarray, np.ndarray]:
    """One frame and its strip mask. ``tray`` = (surface_height, (x_min, x_max)) or None."""
    gripper_xyphi, tray, style, geometry = _extras(extras, gripper_xyphi, tray, style, geometry)
    rng = rng if rng is not None else np.random.default_rng(0)
    r = SceneRenderer(camera, dlo, tray=tray, style=style, rng=rng, geometry=geometry, noise_bank=False)
    return r.render(strip_xyphi, gripper_xyphi, rng)


def render_scene(camera: PinholeCamera, strip_xyphi, dlo: DLO, extras: dict | None = None,
                 rng: np.random.Generator | None = None, *, gripper_xyphi=None, tray=None,
                 style: RenderStyle | None = None, geometry: GripperGeometry | None = None) -> np.ndarray:
    """One BGR uint8 frame of the scene (see ``render_with_mask``)."""
    return render_with_mask(camera, strip_xyphi, dlo, extras, rng, gripper_xyphi=gripper_xyphi, tray=tray,
                            style=style, geometry=geometry)[0]
