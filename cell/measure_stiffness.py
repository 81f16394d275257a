"""Stiffness measured on the cell: the held strip as a cantilever, its sag seen by the camera.

After LOAD the strip hangs from the fingers. The arm carries it into the placement plane at a
measuring height, tilts the tool in the plane until the strip sticks out horizontally along -x
(clamp tangent 0), holds it there for about a second of frames, then tilts it through hanging
to stick out along +x (tangent pi) and holds again; then it goes back to where LOAD left it.
Each frame's strip mask (the cell's segmenter, the strip's colour where the model sees none) is
turned into a centreline (vision.medial_axis) and into plane points (the camera model), and
``planning.stiffness.fit_stiffness`` fits EI and the natural curl to both views at once.

The second view is the first turned by pi about the plane normal (through hanging), not a wrist
yaw of pi: a yaw mirrors the plane, and the mirrored view of a cantilever is the mirror image of
the first (a curl that lifts the tip lifts it in both, as gravity lowers it in both), so it adds
only noise averaging; turned in the plane the curl lifts the tip in one view and lowers it in the
other while gravity lowers both, which separates the two. Both views see the material unmirrored.

Every motion is a joint move through the cell's own streamer and the safety gate
(``CellRun._move_to``); the poses come from the planner's frames (``planning.frames.base_T_tcp``)
and the arm's IK. Before anything moves the whole path is checked: every pose reachable without a
change of arm configuration, the finger exit point high enough along every sampled joint path that
the strip's free length cannot reach the tray, and both views' envelopes inside the camera image.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from planning import frames
from planning import heavy as hv
from planning.stiffness import SagView, StiffnessFit, _dist_to_polyline, fit_stiffness, model_centreline

TILT_STEP = math.radians(15.0)   # in-plane tilt per waypoint: joint moves between close poses stay near the plane path
JUMP_MAX = 1.2                   # rad, a joint move larger than this between waypoints is a configuration change
CURL_RISE = 0.25                 # of L_f: how far above the clamp a curled cantilever's tip may rise (envelope)
VIEW_MARGIN_PX = 12.0
PATH_SAMPLES = 12                # FK samples per joint move for the clearance check
BUSY_COLOUR_DIST = 65.0          # BGR distance from the strip's colour that counts as a look-alike blob
OUTLIER_M = 0.003                # m from the fitted rod: a point farther is not on the strip (refit without it)
CLAMP_PX_SIGMA = 0.25           # px: the seen centreline's bias against the kinematic clamp (<= 0.07 mm on the mock)
MERGE_TOL = 0.12                 # rad: a joint move may replace the fine chain of tilts it stays this close to


class MeasureError(RuntimeError):
    """The measurement cannot be made (unreachable, out of view, too close to the tray, no frames)."""


@dataclass(frozen=True)
class MeasurePlan:
    height: float                        # m, clamp height in the plane
    centre: float                        # m, plane x of the finger exit point in both views
    waypoints: list                      # [(label, q (6,), view index or None)]
    clamps: list                         # planned (x, y, phi) per view
    mirrored: list                       # per view
    lowest_clamp: float                  # m, lowest finger exit point along the sampled path
    view_margin_px: float                # the views' envelopes' smallest distance to the image border
    clutter_px: int = 0                  # strip-coloured blob pixels behind the views' envelopes


@dataclass
class StiffnessMeasurement:
    fit: StiffnessFit
    views: list                          # planning.stiffness.SagView per pose (the measured clamp)
    frames: list                         # per used frame: {"view", "index", "t", "points"}
    rejected: list                       # per unused frame: {"view", "index", "reason"}
    w: float                             # N/m used
    L_f: float                           # m, free length used
    length: float                        # m, strip length (the curl's reference)
    plan: MeasurePlan | None = None
    EI_profile: float = math.nan
    extra: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {**self.fit.to_dict(), "EI_profile": self.EI_profile, "w": self.w, "L_f": self.L_f,
                "length": self.length, "frames_used": len(self.frames), "frames_rejected": len(self.rejected),
                "frame_indices": [f["index"] for f in self.frames],
                "rejected": self.rejected[:20],
                "clamps": [list(map(float, v.clamp)) for v in self.views],
                "mirrored": [bool(v.mirrored) for v in self.views],
                **({} if self.plan is None else {"height": self.plan.height, "centre": self.plan.centre,
                                                 "lowest_clamp": self.plan.lowest_clamp,
                                                 "view_margin_px": self.plan.view_margin_px,
                                                 "clutter_px": self.plan.clutter_px}),
                **self.extra}


# ---------------------------------------------------------------------- geometry (pure)
def view_envelope(clamp, L_f: float) -> np.ndarray:
    """Corners of the box a cantilever of free length ``L_f`` from ``clamp`` can occupy: from
    CURL_RISE L_f behind the clamp to L_f out along the strip direction, from L_f below (meat-soft: hangs) to CURL_RISE L_f
    above (a stiff strip curled upward)."""
    x, y, phi = clamp
    out = -math.cos(phi)                         # the strip sticks out against its clamp tangent
    # a meat-soft strip curls over right past the fingers and hangs a little behind them
    xs = (x - out * CURL_RISE * L_f, x + out * L_f)
    ys = (y - L_f, y + CURL_RISE * L_f)
    return np.array([[a, b] for a in xs for b in ys])


def _margin_px(camera, pts) -> float:
    px = camera.project(np.asarray(pts, dtype=float))
    if not np.all(np.isfinite(px)):
        return -math.inf
    return float(min(px[:, 0].min(), camera.width - 1 - px[:, 0].max(),
                     px[:, 1].min(), camera.height - 1 - px[:, 1].max()))


def view_clamps(x: float, height: float) -> list[tuple[tuple[float, float, float], bool]]:
    """The two measuring poses (clamp, mirrored) at one finger exit point: the strip sticking out
    along -x (tangent 0), then along +x (tangent pi), the second turned in the plane through
    hanging, so not mirrored (see the module's note; ``planning.stiffness.measuring_poses`` is the
    wrist-yaw variant). One clamp for both: a strip on the robot's side of the fingers and one on
    the far side are reached at the same point, where either side alone would need the arm farther
    in or out."""
    return [((x, height, 0.0), False), ((x, height, math.pi), False)]


def height_range(job, L_f: float, camera, margin_px: float = VIEW_MARGIN_PX) -> tuple[float, float]:
    """The clamp heights allowed: the whole free length hanging straight down stays
    ``job.clearance`` plus a thickness above the tray, and a strip curled up CURL_RISE L_f above
    the clamp stays in the image (on the image's vertical through the start)."""
    p = job.plane
    lo = job.surface.height + job.clearance + job.dlo.thickness + L_f
    x0 = (job.start.x - p.x) * math.cos(p.yaw) + (job.start.y - p.y) * math.sin(p.yaw)
    hi = None
    for y in np.linspace(lo + 0.5, lo, 201):            # from 0.5 m above the lowest, downwards
        if _margin_px(camera, [[x0, y + CURL_RISE * L_f], [x0, y - L_f]]) >= margin_px:
            hi = float(y)
            break
    if hi is None:
        raise MeasureError(f"no measuring height: a {L_f * 1e3:.0f} mm strip hanging {job.clearance * 1e3:.0f} mm "
                           f"above the tray (clamp at {lo:.3f} m) is not in the camera's view")
    return float(lo), hi


def measuring_height(job, L_f: float, camera, margin_px: float = VIEW_MARGIN_PX) -> float:
    """The preferred clamp height: the job's start height where it is allowed, else the nearest."""
    lo, hi = height_range(job, L_f, camera, margin_px)
    return float(min(max(job.start.z - job.plane.z, lo), hi))


def busy_mask(image, dlo, camera, clamp) -> np.ndarray:
    """Where the background holds something of about the strip's colour and thicker than it (food-
    coloured clutter): a strip seen in front of it cannot be told from it. Bool (H, W)."""
    import cv2
    img = np.asarray(image)
    c = np.asarray(dlo.color_bgr, float)
    mpp = camera.metres_per_pixel(np.asarray(clamp[:2], dtype=float))
    k = int(2 * round(1.25 * max(2.0, dlo.thickness / mpp)) + 1)
    # looser than the strip's mask (a blob's noisy rim passes the strip's tolerance in specks),
    # closed (a textured blob's holes would leave a lace after the opening), then opened by a disc
    # 2.5 strip thicknesses across: what is left is thicker than the strip
    near = np.linalg.norm(img.astype(float) - c, axis=2) <= BUSY_COLOUR_DIST
    loose = cv2.morphologyEx(near.astype(np.uint8), cv2.MORPH_CLOSE,
                             cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5)))
    return cv2.morphologyEx(loose, cv2.MORPH_OPEN, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))) > 0


def plan_measurement(job, L_f: float, geometry, kin, camera, q_from, *, margin_px: float = VIEW_MARGIN_PX,
                     tilt_step: float = TILT_STEP, busy: np.ndarray | None = None) -> MeasurePlan:
    """The waypoints (joints) of the measurement from ``q_from`` and back, checked before any motion.

    The clamp (x, height) is the one with the least strip-coloured clutter (``busy``, a frame's
    ``busy_mask``) behind both views' envelopes, then the job's start height, then the widest
    margin to the image border, among those the arm reaches; each waypoint's IK is seeded by the previous one and must not
    jump (a configuration change would swing the strip anywhere)."""
    lo, hi = height_range(job, L_f, camera, margin_px)
    pref = min(max(job.start.z - job.plane.z, lo), hi)
    cands = []
    for y in sorted({pref, *np.linspace(lo, hi, 5).tolist()}):
        # the plane x range the image covers at that height
        v = camera.project(np.array([[0.0, y]]))[0, 1]
        xr = camera.pixel_to_plane(np.array([[margin_px, v], [camera.width - 1 - margin_px, v]]))[:, 0]
        for c in np.linspace(min(xr), max(xr), 41):
            m = min(_margin_px(camera, view_envelope(cl, L_f)) for cl, _ in view_clamps(c, y))
            if m < margin_px:
                continue
            clutter = 0
            if busy is not None:
                for cl, _ in view_clamps(c, y):
                    x0, y0, x1, y1 = envelope_box_px(camera, cl, L_f, 0.0)
                    clutter += int(busy[y0:y1, x0:x1].sum())
            # the least clutter behind the views, then the preferred height, then the widest margin
            cands.append((clutter, abs(y - pref) > 1e-9, -m, float(c), float(y)))
    if not cands:
        raise MeasureError(f"no measuring pose: both {L_f * 1e3:.0f} mm cantilevers do not fit in the camera's "
                           f"view together (fix: a wider view or a shorter strip)")
    cands.sort()
    why = ""
    for clutter, _, m, c, y in cands[:12]:
        try:
            wps, lowest = _waypoints(job, L_f, geometry, kin, np.asarray(q_from, dtype=float), c, y, tilt_step)
        except MeasureError as e:
            why = str(e)
            continue
        vc = view_clamps(c, y)
        return MeasurePlan(height=y, centre=c, waypoints=wps, clamps=[cl for cl, _ in vc],
                           mirrored=[mi for _, mi in vc], lowest_clamp=lowest, view_margin_px=-m,
                           clutter_px=clutter)
    raise MeasureError(f"no measuring pose the arm reaches safely: {why}")


def _waypoints(job, L_f, geometry, kin, q0, c, y, tilt_step):
    (cA, _), (cB, _) = view_clamps(c, y)
    poses = []                                   # (label, (x, y, phi), view)

    def tilt(x, a, b, label):
        n = max(1, math.ceil(abs(b - a) / tilt_step - 1e-9))
        for i in range(1, n + 1):
            poses.append((label, (x, y, a + (b - a) * i / n), None))

    poses.append(("to the measuring height", (cA[0], y, math.pi / 2), None))
    tilt(cA[0], math.pi / 2, 0.0, "tilt to the first cantilever")
    poses[-1] = ("first cantilever", poses[-1][1], 0)
    tilt(cB[0], 0.0, math.pi, "tilt through hanging to the second cantilever")
    poses[-1] = ("second cantilever", poses[-1][1], 1)
    tilt(cB[0], math.pi, math.pi / 2, "tilt back to hanging")
    out, q, lowest = [], q0, math.inf
    plane_T_base = np.linalg.inv(frames.base_T_plane(geometry, job.plane))
    ws = np.asarray(geometry.workspace, dtype=float)
    floor = job.surface.height + job.clearance + job.dlo.thickness + L_f
    P0 = plane_T_base @ kin.fk(q0)
    # the load pose itself may hang the strip lower (LOAD put it there): not below it on the way
    floor0 = min(floor, float(P0[1, 3] + geometry.gripper.tcp_depth * P0[1, 2]) - 1e-6)
    def segment(q, qn, label, fl):
        """The sampled joint path q -> qn inside the workspace, the finger exit point above ``fl``;
        returns the lowest exit point."""
        low = math.inf
        for s_ in np.linspace(0.0, 1.0, PATH_SAMPLES + 1)[1:]:
            T = kin.fk(q + s_ * (qn - q))
            if np.any(T[:3, 3] < ws[:3]) or np.any(T[:3, 3] > ws[3:]):
                raise MeasureError(f"{label}: the TCP leaves the workspace box")
            P = plane_T_base @ T
            exit_y = float(P[1, 3] + geometry.gripper.tcp_depth * P[1, 2])   # TCP z points into the strip
            low = min(low, exit_y)
            if exit_y < fl - 1e-9:
                raise MeasureError(f"{label}: the finger exit point passes {exit_y:.3f} m, the strip's free "
                                   f"length could reach the tray (needs {floor:.3f} m)")
        return low

    allp = poses + [("back to the load pose", None, None)]
    last = len(allp) - 1
    for i, (label, g, view) in enumerate(allp):
        if g is None:
            qn = q0
        else:
            qn = kin.ik(frames.base_T_tcp(g, job.plane, geometry), q)
            if qn is None:
                raise MeasureError(f"{label}: gripper at ({g[0]:.3f}, {g[1]:.3f}) m, tangent "
                                   f"{math.degrees(g[2]):.0f} deg in the plane is out of reach")
            qn = np.asarray(qn, dtype=float)
        jump = float(np.max(np.abs(qn - q)))
        if jump > JUMP_MAX:
            raise MeasureError(f"{label}: a joint would turn {jump:.2f} rad (a change of arm configuration)")
        lowest = min(lowest, segment(q, qn, label, floor0 if i in (0, last) else floor))
        out.append((label, qn, view))
        q = qn
    # rest-to-rest moves cost time: between the poses that must be reached (the views, the first
    # and last hanging ones, the load pose) one joint move where it stays within MERGE_TOL of the
    # fine chain of in-plane poses (and passes the same checks), the fine chain where it does not
    must = [0] + [i for i, (_, _, v) in enumerate(out) if v is not None] + [last - 1, last]
    merged, j, qa = [], -1, q0
    for k in sorted(set(must)):
        qk = out[k][1]
        chain = [qa] + [out[m][1] for m in range(j + 1, k + 1)]
        seg = np.cumsum([0.0] + [float(np.linalg.norm(chain[m + 1] - chain[m])) for m in range(len(chain) - 1)])
        ok = len(chain) > 2
        if ok:
            frac = seg / max(seg[-1], 1e-12)
            dev = max(float(np.max(np.abs(chain[m] - (qa + frac[m] * (qk - qa))))) for m in range(len(chain)))
            ok = dev < MERGE_TOL
        if ok:
            try:
                segment(qa, qk, out[k][0], floor0 if k in (0, last) or j < 0 else floor)
            except MeasureError:
                ok = False
        merged += [out[k]] if ok else out[j + 1:k + 1]
        j, qa = k, qk
    return merged, float(lowest)


# ---------------------------------------------------------------------- perception of one frame
def envelope_box_px(camera, clamp, L_f: float, pad_px: float = 8.0):
    """(x0, y0, x1, y1) pixel box around the view's envelope and the fingers."""
    px = camera.project(view_envelope(clamp, L_f))
    (x0, y0), (x1, y1) = px.min(0) - pad_px, px.max(0) + pad_px
    return (max(0, int(x0)), max(0, int(y0)), min(camera.width, math.ceil(x1)),
            min(camera.height, math.ceil(y1)))


def strip_mask(image, segmenter, camera, clamp, dlo, L_f: float) -> np.ndarray:
    """The held strip's mask: the segmenter's in the view's window, else the strip's colour there;
    either way only the part connected to the fingers, with any blob thicker than the strip
    (food-coloured clutter it touches) cut away. Raises ValueError naming why there is none."""
    import cv2
    img = np.asarray(image)
    H, W = img.shape[:2]
    box = envelope_box_px(camera, clamp, L_f)
    x0, y0, x1, y1 = box
    c = np.asarray(dlo.color_bgr, float)
    # the strip's colour in the window; the segmenter (trained on hanging and lying strips, it may
    # not know one sticking out sideways, or take a look-alike for it) only trims it where its
    # mask holds most of those pixels
    raw = np.zeros((H, W), bool)
    raw[y0:y1, x0:x1] = cv2.inRange(img, np.clip(c - 40, 0, 255), np.clip(c + 40, 0, 255))[y0:y1, x0:x1] > 0
    seg = None
    if segmenter is not None and getattr(segmenter, "takes_roi", False):
        seg = segmenter.segment(img, roi=box, whole_if_empty=False)
    elif segmenter is not None and not hasattr(segmenter, "color_bgr"):
        seg = segmenter.segment(img)
    if seg is not None and seg.n_instances >= 1 and np.any(seg.mask) and raw.any():
        near = cv2.dilate(np.asarray(seg.mask, np.uint8), np.ones((5, 5), np.uint8)) > 0
        if (raw & near).sum() >= 0.5 * raw.sum():
            raw &= near
    m = cv2.morphologyEx(raw.astype(np.uint8), cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    mpp = camera.metres_per_pixel(np.asarray(clamp[:2], dtype=float))
    t_px = max(2.0, dlo.thickness / mpp)
    k = int(2 * round(1.25 * t_px) + 1)            # a disc 2.5 strip thicknesses across: no strip holds it
    blob = busy_mask(img, dlo, camera, clamp).astype(np.uint8)
    if blob.any():
        blob = cv2.dilate(blob, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)))
        m = m & (1 - blob)
    mask = m > 0
    if not mask.any():
        raise ValueError("no strip in view")
    if mask[0].any() or mask[-1].any() or mask[:, 0].any() or mask[:, -1].any():
        raise ValueError("mask touches the image edge (strip cut by the frame)")
    return mask


def centred(points: np.ndarray, mask: np.ndarray, reach_px: float) -> np.ndarray:
    """Centreline pixels (N, 2) moved along their local normal to the middle of the mask's run
    across the strip there. A skeleton of a band an even number of pixels wide runs along one of
    its two middle rows (skimage thins from one side): up to half a pixel off, always the same
    way, which a stiff strip's few-mm sag reads as stiffness. The run's ends are pixel edges, so
    its middle is unbiased."""
    p = np.asarray(points, dtype=float)
    if len(p) < 3:
        return p
    t = np.gradient(p, axis=0)
    t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-9)
    n = np.c_[-t[:, 1], t[:, 0]]
    steps = np.arange(-reach_px, reach_px + 1e-9, 0.05)
    q = p[:, None, :] + steps[None, :, None] * n[:, None, :]
    ij = np.rint(q).astype(int)
    H, W = mask.shape
    inside = (ij[..., 0] >= 0) & (ij[..., 0] < W) & (ij[..., 1] >= 0) & (ij[..., 1] < H)
    on = np.zeros(inside.shape, bool)
    on[inside] = mask[ij[..., 1][inside], ij[..., 0][inside]]
    out = p.copy()
    mid = len(steps) // 2
    for k in range(len(p)):
        row = on[k]
        if not row[mid]:
            continue
        lo = mid
        while lo > 0 and row[lo - 1]:
            lo -= 1
        hi = mid
        while hi < len(row) - 1 and row[hi + 1]:
            hi += 1
        if lo == 0 or hi == len(row) - 1:
            continue                         # the run reaches past the search: not across the strip
        out[k] = p[k] + 0.5 * (steps[lo] + steps[hi]) * n[k]
    return out


def sag_points(image, segmenter, camera, clamp, dlo, L_f: float) -> np.ndarray:
    """Plane points (N, 2) of the strip's centreline in ``image``, the fingers' end dropped.

    Raises ValueError naming why the frame is unusable (no strip at the fingers, cut by the image
    border, a centreline of the wrong length or thickness)."""
    import cv2

    from vision import medial_axis
    mask = strip_mask(image, segmenter, camera, clamp, dlo, L_f)
    g_px = camera.project(np.asarray(clamp[:2], dtype=float)[None])[0]
    mpp = camera.metres_per_pixel(np.asarray(clamp[:2], dtype=float))
    # clutter of the strip's colour behind it hides a stretch (cut away with the blob): every
    # piece in the view's window counts, the fit needs points on the strip, not one curve
    joined = cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_CLOSE,
                              cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5)))
    n, lab = cv2.connectedComponents(joined, connectivity=8)
    pieces, L_seen = [], 0.0
    for i in range(1, n):
        part = (lab == i) & mask
        if part.sum() * mpp * mpp < 3.0 * dlo.thickness * dlo.thickness:
            continue                                   # specks
        try:
            cl = medial_axis.centreline(part, gripper_px=g_px)
        except medial_axis.MedialAxisError:
            continue
        xy = camera.pixel_to_plane(centred(cl.points, part, 2.0 * cl.thickness_px + 2.0))
        if not np.all(np.isfinite(xy)):
            raise ValueError("centreline does not meet the placement plane (camera model)")
        if cl.thickness_px * mpp > 2.0 * dlo.thickness:
            raise ValueError(f"mask {cl.thickness_px * mpp * 1e3:.0f} mm thick, the strip "
                             f"{dlo.thickness * 1e3:.0f} mm")
        L_piece = float(np.hypot(*np.diff(xy, axis=0).T).sum())
        if L_piece < 4.0 * dlo.thickness or part.sum() * mpp * mpp < 0.5 * L_piece * dlo.thickness:
            continue                                   # a lace of specks, not a stretch of strip
        L_seen += L_piece
        pieces.append(xy)
    if not pieces:
        raise ValueError("no strip in view")
    if L_seen < 0.3 * L_f or L_seen > 1.2 * L_f:
        raise ValueError(f"centreline {L_seen * 1e3:.0f} mm long, the free length {L_f * 1e3:.0f} mm")
    xy = np.concatenate(pieces)
    # next to the fingers the mask holds the pads' shadow and the skeleton's end correction
    hide = 1.5 * dlo.thickness + 0.003
    keep = np.hypot(xy[:, 0] - clamp[0], xy[:, 1] - clamp[1]) > hide
    return xy[keep]


# ---------------------------------------------------------------------- the procedure on a cell
def _segmenter(cell, job):
    seg_for = getattr(cell.p.perception, "segmenter_for", None)
    return seg_for(job) if seg_for is not None else getattr(cell, "measure_segmenter", None)


def measure(cell, *, L_f: float | None = None, length: float | None = None, hold_s: float = 1.0,
            settle_s: float = 0.3, max_frames: int = 15) -> StiffnessMeasurement:
    """Measure EI (and the curl) of the strip ``cell`` (a ``cell.runtime.CellRun`` after LOAD)
    holds; the arm ends where it started. ``L_f``: the hanging length (default LOAD's measured
    one, else the job's). Raises MeasureError (nothing moved when it is the plan's) or CellFault."""
    import time as _time
    job = cell.job
    dlo = job.dlo
    if L_f is None:
        L_f = cell._loaded_length if cell._loaded_length is not None else dlo.free_length
    L_f = float(L_f)
    length = float(length) if length is not None else L_f + dlo.grasp_length
    camera = cell.p.camera_model
    geo = cell.p.geometry or cell.cfg.geometry
    if camera is None or geo is None:
        raise MeasureError("the cell has no camera model or geometry")
    st = cell.loop.last_state
    q_from = np.asarray(st.q if st is not None else cell.streamer.js.q, dtype=float)
    busy = None
    t_look = cell.clock.now() + 0.5
    while busy is None and cell.clock.now() < t_look:       # a look at the background first
        cell._tick()
        frame = cell._new_frame() if not cell.realtime else cell._latest_frame_rt()
        if frame is not None:
            busy = busy_mask(frame.image, dlo, camera, tuple(cell._gripper_pose_in_plane()))
        elif cell.realtime:
            _time.sleep(0.01)
    plan = plan_measurement(job, L_f, geo, cell.p.kin, camera, q_from, busy=busy)
    cell._event("stiffness_plan", height=plan.height, centre=plan.centre, lowest_clamp=plan.lowest_clamp,
                view_margin_px=plan.view_margin_px, clutter_px=plan.clutter_px, clamps=[list(c) for c in plan.clamps], L_f=L_f)
    segm = _segmenter(cell, job)
    pts: dict[int, list] = {0: [], 1: []}
    clamps: dict[int, list] = {0: [], 1: []}
    used, rejected = [], []
    for label, q, view in plan.waypoints:
        cell._move_to(q, f"stiffness: {label}")
        if view is None:
            continue
        t_settle = cell.clock.now() + settle_s
        while cell.clock.now() < t_settle:
            cell._tick()
        t0 = cell.clock.now()
        n = 0
        while cell.clock.now() < t0 + hold_s and n < max_frames:
            cell._tick()
            frame = cell._new_frame() if not cell.realtime else cell._latest_frame_rt()
            if frame is None or frame.t < t0:
                if cell.realtime:
                    _time.sleep(0.01)
                continue
            data, img = cell._encode(frame.image)
            if cell.session is not None and data is not None:
                cell.session.image(frame.t, data, cell.cfg.session.image_format, int(frame.index))
            cell.frames += 1
            clamp = tuple(float(v) for v in cell._gripper_pose_in_plane())
            try:
                p = sag_points(img, segm, camera, clamp, dlo, L_f)
            except (ValueError, RuntimeError) as e:
                rejected.append({"view": view, "index": int(frame.index), "reason": str(e)})
                continue
            n += 1
            pts[view].append(p)
            clamps[view].append(clamp)
            used.append({"view": view, "index": int(frame.index), "t": float(frame.t), "points": len(p)})
    views = []
    for i in (0, 1):
        if not pts[i]:
            why = "; ".join(sorted({r["reason"] for r in rejected if r["view"] == i})) or "no frame"
            raise MeasureError(f"the {'first' if i == 0 else 'second'} cantilever was not seen ({why})")
        cl = np.mean(np.asarray(clamps[i]), axis=0)
        views.append(SagView(clamp=tuple(float(v) for v in cl), points=np.concatenate(pts[i]),
                             mirrored=plan.mirrored[i],
                             frame=np.concatenate([np.full(len(p), k) for k, p in enumerate(pts[i])])))
    w = hv.weight_per_length(dlo)
    # the clamp's doubt in the image: the centreline's sub-pixel bias left next to the fingers
    mpp = camera.metres_per_pixel(np.asarray(views[0].clamp[:2], dtype=float))
    csig = (CLAMP_PX_SIGMA * mpp, CLAMP_PX_SIGMA * mpp, 0.0)
    fit = fit_stiffness(views, w=w, L_f=L_f, length=length, clamp_sigma=csig)
    dropped = 0
    for _ in range(2):
        # a look-alike stick of the strip's colour in the window is a piece too: points farther than
        # OUTLIER_M from the fitted rod are dropped and the rest fitted again
        keep_views, n_drop = [], 0
        for v in views:
            model = model_centreline(v.clamp, EI=fit.EI, w=w, L_f=L_f, length=length,
                                     curl=-fit.curl if v.mirrored else fit.curl)
            ok = _dist_to_polyline(v.points, model) <= OUTLIER_M
            n_drop += int((~ok).sum())
            keep_views.append(dataclasses.replace(v, points=v.points[ok], frame=v.frame[ok]))
        if n_drop == 0 or any(len(v.points) < 0.5 * len(o.points) for v, o in zip(keep_views, views)):
            break
        views, dropped = keep_views, dropped + n_drop
        fit = fit_stiffness(views, w=w, L_f=L_f, length=length, clamp_sigma=csig)
    return StiffnessMeasurement(fit=fit, views=views, frames=used, rejected=rejected, w=w, L_f=L_f,
                                length=length, plan=plan, EI_profile=float(dlo.EI),
                                extra={"outliers_dropped": dropped})


def with_measured_EI(job, m: StiffnessMeasurement):
    """The job with the measured EI in its strip profile (planning forces scale with EI)."""
    return dataclasses.replace(job, dlo=dataclasses.replace(job.dlo, EI=float(m.fit.EI)))


def at_load(cell) -> str:
    """LOAD's measurement (``recovery.measure_stiffness``): the job plans with the measured EI from
    here on; a measurement that cannot be made (MeasureError, a failed fit) leaves the profile's
    EI and says so. Faults (the gate, the link) propagate. Returns the note for LOAD's cause."""
    EI0 = float(cell.job.dlo.EI)
    try:
        m = measure(cell)
    except (MeasureError, ValueError, ArithmeticError, np.linalg.LinAlgError) as e:
        cell._event("stiffness_failed", reason=f"{type(e).__name__}: {e}", planned_with="profile", EI_planned=EI0)
        return f"; stiffness not measured ({e}): planned with the profile's EI {EI0:.3g} N m^2"
    cell._stiffness = m
    cell.job = with_measured_EI(cell.job, m)
    cell._event("stiffness_measured", **m.to_dict(), planned_with="measured", EI_planned=float(m.fit.EI))
    return (f"; EI measured {m.fit.EI:.3g} N m^2 +- {100 * m.fit.EI_rel_sigma:.1f} % (profile {EI0:.3g}, "
            f"load ratio {m.fit.load_ratio:.3g}): planned with it")


@dataclass
class MeasureRunResult:
    measurement: StiffnessMeasurement | None
    state: str                         # the supervisor's state at the end
    reason: str                        # why there is no measurement ("" when there is one)
    elapsed: float


def run_measurement(cell, **kw) -> MeasureRunResult:
    """CONNECT, HOME and LOAD exactly as ``dlo-cell run`` does them (the CellRun's own handlers),
    then ``measure``; the arm is brought to rest on any fault or stop. The session gets the
    transitions, LOAD's events and ``stiffness_measured`` (or ``stiffness_failed``)."""
    from cell.runtime import CellFault, OperatorStop
    from cell.supervisor import Event, State
    t0 = cell.clock.now()
    cell._t_start = t0
    steps = ((State.CONNECT, cell._connect), (State.HOME, cell._home), (State.LOAD, cell._load))
    m, reason = None, ""
    try:
        cell.sup.fire(Event.START, f"job {cell.job.name}: stiffness measurement")
        for state, step in steps:
            if cell.sup.state is not state:
                break
            step()
        if cell.sup.state is not State.PLAN:
            reason = cell.sup.reason()
        elif getattr(cell, "_stiffness", None) is not None:    # LOAD measured it (recovery.measure_stiffness)
            m = cell._stiffness
        else:
            try:
                m = measure(cell, **kw)
            except MeasureError as e:
                reason = f"stiffness not measured: {e}"
                if cell.loop.last_state is not None and not cell._at_rest():
                    cell._to_rest()
            except (ValueError, ArithmeticError, np.linalg.LinAlgError) as e:   # the fit
                reason = f"stiffness not measured: fit failed ({type(e).__name__}: {e})"
    except CellFault as f:
        rested = cell._to_rest()
        cause = f"{f.reason}; arm {'at rest' if rested else 'rest not confirmed'}"
        if not cell.sup.try_fire(f.event, cause):
            cell.sup.fire(Event.SAFETY_TRIP, cause)
        reason = cause
    except (OperatorStop, KeyboardInterrupt) as s:
        rested = cell._to_rest()
        reason = f"{s or 'operator stop (Ctrl-C)'}; arm {'at rest' if rested else 'NOT at rest'}"
        cell.sup.try_fire(Event.STOP, reason)
    finally:
        cell._stop_event.set()
        for th in (cell._vision_thread, cell._control_thread):
            if th is not None:
                th.join(timeout=2.0)
        cell._log_state(force=True)
    if m is not None:
        if getattr(cell, "_stiffness", None) is not m:
            cell._event("stiffness_measured", **m.to_dict())
    else:
        cell._event("stiffness_failed", reason=reason)
    return MeasureRunResult(measurement=m, state=cell.sup.state.value, reason=reason,
                            elapsed=cell.clock.now() - t0)
