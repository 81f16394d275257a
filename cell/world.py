"""The dry run's world: the simulated strip held by the mock gripper on the mock arm.

Glue only (the physics is ``drivers.sim.strip.SimStrip``): when the mock camera
asks for the scene, the world reads the arm's true joint angles, puts the
finger exit point and the strip tangent in the job's placement plane (forward
kinematics, the TCP mounting, the plane's pose) and moves the strip's clamp
there, so the camera sees the strip the arm actually carries. The mock
gripper's listener attaches the strip on grasp and lets it lie down on release.
The "operator" of LOAD is ``insert()``. A model error's ``grasp_slip`` is applied here: once the
fingers have carried the hanging strip ``GRASP_SLIP_TRAVEL`` through the air, that much more of
it slides out of the grasp (the cell must notice the longer strip and re-plan for it).

The strip's natural curl belongs to the material: the fingers' jaw axis (the TCP x axis) lies on
the plane's in-plane normal of the strip tangent, and a tool turned by pi about its approach
axis shows the plane the mirrored strip (cell/curl.py). The model error's curl is the one seen
with the jaw axis along the normal; with it reversed the world's strip is the mirrored one, and a
turn while the strip hangs in the air mirrors it (rebuilt hanging from the fingers, like the
grasp slip).
"""
from __future__ import annotations

import math
import threading

import numpy as np

from drivers.gripper import width_from_pos
from drivers.sim.strip import SimStrip
from planning import frames

GRASP_SLIP_TRAVEL = 0.05   # m of gripper travel with the strip in the air before a grasp slip


class SimWorld:
    def __init__(self, job, geometry, robot, kin, strip, clock):
        self.job = job
        self.geometry = geometry
        self.robot = robot
        self.kin = kin
        self.strip = strip
        self.clock = clock
        self.inserted = False      # the operator put the strip between the open fingers
        self.grasped = False
        self.released = False
        self._plane_T_base = np.linalg.inv(frames.base_T_plane(geometry, job.plane))
        self.gripper_pose = None   # (x, y, phi) in the plane, for the renderer's gripper drawing
        self._follow_t = -math.inf
        self._travel = 0.0         # m the fingers carried the strip since the grasp
        self.grasp_slipped_at = None   # clock time of the model error's grasp slip, once applied
        self.mirrored = False      # the strip is seen mirrored (the tool turned by pi since the model error's view)
        self.mirror_turns = 0      # how often a turn of the tool mirrored the hanging strip
        # real-time runs: the camera renders from the vision thread while the supervisor's thread
        # moves the strip with the arm; one lock keeps the rod's state whole for both
        self._lock = threading.RLock()
        held = strip.dlo.grasp_length           # the true strip's held part
        if strip.model_error.grasp_slip >= held:
            from planning.validate import ConfigError
            raise ConfigError(f"sim.model_error.grasp_slip: {strip.model_error.grasp_slip:g} m would slide the whole "
                              f"held part ({held:g} m) out of the fingers (fix: a slip below {held:g} m)")

    # -- the operator and the gripper ----------------------------------------------
    def insert(self) -> None:
        self.inserted = True

    def object_width(self) -> float | None:
        """What the closing fingers meet: the strip's thickness once it is inserted and not released."""
        return self.job.dlo.thickness if self.inserted and not self.released else None

    def on_gripper(self, event: str, t: float, width: float) -> None:
        with self._lock:
            self._on_gripper(event, t, width)

    def _on_gripper(self, event: str, t: float, width: float) -> None:
        if event == "grasp" and self.inserted:
            self.grasped = True
            self._travel = 0.0
            if self._tool_reversed() != self.mirrored:
                self._mirror_strip()
            self.strip.reset(self.gripper_in_plane())
            self.strip.t = t
        elif event == "release" and self.grasped and not self.released:
            self.sync()
            self.released = True
            if isinstance(self.strip, SimStrip):
                # the cell opens the fingers fully (runtime RELEASE): the rod says whether the strip,
                # laying itself down, sweeps into the open pads (it has no pad to hit)
                self.strip.release(t, fingers=(self.geometry.gripper, width_from_pos(0)))
            else:
                self.strip.release(t)

    # -- geometry --------------------------------------------------------------------
    def gripper_in_plane(self) -> np.ndarray:
        """(x, y, phi) of the finger exit point and the strip tangent there, in the job's plane."""
        q = self.robot.true_q if hasattr(self.robot, "true_q") else self.robot.state().q
        T = self._plane_T_base @ self.kin.fk(np.asarray(q, dtype=float))
        tangent = -T[:3, 2]                       # TCP z points from the fingers into the strip
        p = T[:3, 3] - self.geometry.gripper.tcp_depth * tangent
        phi = math.atan2(tangent[1], tangent[0])
        return np.array([p[0], p[1], phi])

    def _tool_reversed(self) -> bool:
        """The jaw axis (TCP x) points against the plane's in-plane normal of the strip tangent."""
        q = self.robot.true_q if hasattr(self.robot, "true_q") else self.robot.state().q
        T = self._plane_T_base @ self.kin.fk(np.asarray(q, dtype=float))
        t = -T[:3, 2]
        return bool(T[0, 0] * -t[1] + T[1, 0] * t[0] < 0.0)

    def _mirror_strip(self) -> None:
        """Replace the strip by its mirror image in the plane (the same material, seen turned)."""
        from dataclasses import replace

        from drivers.sim.engine import engine_of, make_strip
        me = self.strip.model_error
        flipped = replace(me, rest_curvature=-me.rest_curvature,
                          rest_curvature_gradient=-me.rest_curvature_gradient, initial_bow=-me.initial_bow)
        t = self.strip.t
        self.strip = make_strip(engine_of(self.strip), self.job.dlo, self.job.surface, flipped,
                                n_segments=self.strip.N)
        self.strip.t = t
        self.mirrored = not self.mirrored

    def _continuous(self, g: np.ndarray) -> np.ndarray:
        """``g`` with its angle unwrapped against the strip's clamp angle: atan2 jumps by 2 pi where
        the fingers turn past pointing along -x, and a strip clamp told to turn by -2 pi winds a soft
        strip once round the fingers (the tilt through hanging to the second stiffness view did)."""
        ref = getattr(self.strip, "gripper", None)
        if ref is None or not np.isfinite(ref[2]):
            return g
        g = np.array(g, dtype=float)
        g[2] = ref[2] + (g[2] - ref[2] + math.pi) % (2.0 * math.pi) - math.pi
        return g

    def sync(self) -> None:
        with self._lock:
            if self.grasped and not self.released:
                g = self._continuous(self.gripper_in_plane())
                self.gripper_pose = g
                self.strip.update(g, self.clock.now())

    def follow(self, step: float = 0.001, turn: float = math.radians(1.0)) -> None:
        """Keep the strip on the gripper's actual path: update it whenever the fingers moved more
        than ``step`` or turned more than ``turn`` since the last update. Updating only at camera
        frames would move the clamp along chords of the real (curved) path, which are shorter than
        the path and push on the strip."""
        with self._lock:
            self._follow(step, turn)

    def _follow(self, step: float, turn: float) -> None:
        if not self.grasped or self.released:
            return
        g = self._continuous(self.gripper_in_plane())
        last = self.gripper_pose
        now = self.clock.now()
        if self._tool_reversed() != self.mirrored and not np.any(self.strip.contact_mask):
            # the wrist turned the hanging strip past edge-on (the finger exit point need not move):
            # the plane now sees it mirrored
            self._mirror_strip()
            self.strip.reset(g)
            self.gripper_pose = g
            self.mirror_turns += 1
        moved = None if last is None else max(math.hypot(g[0] - last[0], g[1] - last[1]), abs(g[2] - last[2]))
        # small moves are applied too once 10 ms have passed: otherwise the last sub-threshold part of
        # a motion (the arm settling onto the touch pose) would arrive only with the next large step,
        # mixed with its rotation, and the simulated contact would depend on the camera's frame rate
        if last is None or math.hypot(g[0] - last[0], g[1] - last[1]) > step or abs(g[2] - last[2]) > turn \
                or (moved > 1e-9 and now - self._follow_t > 0.01):
            if last is not None:
                self._travel += math.hypot(g[0] - last[0], g[1] - last[1])
            self.gripper_pose = g
            self._follow_t = now
            self.strip.update(g, now)
            self._maybe_slip_in_grasp(g, now)

    def _maybe_slip_in_grasp(self, g, now: float) -> None:
        """The model error's grasp slip, once, while the strip hangs clear of the tray: the strip
        is rebuilt with that much less of it held and hangs from the fingers again."""
        from dataclasses import replace

        from drivers.sim.engine import engine_of, make_strip
        me = self.strip.model_error
        if me.grasp_slip <= 0.0 or self.grasp_slipped_at is not None or self._travel < GRASP_SLIP_TRAVEL:
            return
        if np.any(self.strip.contact_mask):
            return                                 # only in the air: the tray would hold it
        slipped = replace(me, grasp_offset=me.grasp_offset - me.grasp_slip, grasp_slip=0.0)
        self.strip = make_strip(engine_of(self.strip), self.job.dlo, self.job.surface, slipped,
                                n_segments=self.strip.N)
        self.strip.reset(g)
        self.strip.t = now
        self.grasp_slipped_at = now

    # -- what the mock camera reads ------------------------------------------------------
    def shape(self) -> np.ndarray:
        with self._lock:
            if not self.grasped:
                return np.zeros((0, 3))
            self.sync()
            return self.strip.full_shape() if self.released else self.strip.shape()

    @property
    def events(self):
        return self.strip.events

    def _target_x(self, job) -> float:
        """The job's target on this world's plane x axis (the cell may plan in the mirrored plane)."""
        T = self._plane_T_base @ frames.base_T_plane(self.geometry, job.plane)
        p = T[:3, 3] + job.target.x * T[:3, 0]
        return float(p[0])

    def placement_report(self, job) -> dict:
        """Success as the simulated strip reports it: tip within 5 mm, flat, slip <= 1 mm while
        rolling, no fold.

        ``slip`` is the paper's non-slip condition: how far a contact slid on the tray while the
        gripper held the strip (stages II and III). What the strip does after the fingers open
        (it springs back and lays itself down) is ``release_slip``, reported beside it; where it
        moves the strip, the tip error (measured on the strip at rest) counts it.
        """
        with self._lock:
            return self._placement_report(job)

    def _placement_report(self, job) -> dict:
        s = self.strip
        tip_err = float(s.tip_offset(self._target_x(job)))
        # a strip with a natural curl lies curled by itself (its weight does not flatten a steak's
        # 0.3 rad): flat is within its natural sagitta over the length plus the straight strip's 1 mm
        me = s.model_error
        natural = (s.dlo.length * (abs(me.rest_curvature) + abs(me.rest_curvature_gradient)) / 8.0
                   + abs(me.initial_bow))
        flat = bool(s.is_flat(1e-3 + natural))
        release_slip = float(s.release_slip)
        slip = float(s.slip_total) - release_slip if self.released else float(s.slip_total)
        folded = bool(s.folded())
        # the free part's nodes on the tray (within the flatness tolerance: a curled strip lies
        # curled), when the fingers opened and now: the rod as the judge of how much was laid
        tol = 1e-3 + natural
        if isinstance(s, SimStrip):
            hb = getattr(s, "release_heights", None)
            before = float(np.mean(hb <= tol)) if self.released and hb is not None else math.nan
            now = float(np.mean(s.nodes()[:s.N + 1, 1] - s.h <= tol))
        else:
            before, now = math.nan, float(np.mean(np.asarray(s.contact_mask)[:getattr(s, "N", len(s.s) - 1) + 1]))
        laid = {"laid_before_release": before, "laid_fraction": now,
                "finger_contact": float(getattr(s, "finger_contact", 0.0))}
        return laid | {"tip_error": abs(tip_err), "tip_error_signed": tip_err, "flat": flat, "slip": slip,
                "release_slip": release_slip, "slip_total": float(s.slip_total),
                "folded": folded, "released": self.released,
                "events": [f"{e.kind}@{e.t:.2f}s" for e in s.events][-20:],
                "success": bool(self.released and abs(tip_err) <= 0.005 and flat and slip <= 0.001
                                and not folded)}
