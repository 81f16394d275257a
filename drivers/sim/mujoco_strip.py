"""The true strip as a MuJoCo cable: a second physics engine, independent of the rod, that judges it.

Why MuJoCo 3.17.0 (pinned in pyproject.toml) and its ``mujoco.elasticity.cable`` plugin rather than
MuJoCo 4.x and its 1-D ``flexcomp`` elasticity: the cable plugin is the discrete Kirchhoff rod the
field has used since MuJoCo 2.3 -- a chain of rigid segments joined by ball joints, bending torque
``E I (omega - omega0) / l`` per joint (``omega`` the joint's rotation vector, ``omega0`` the rest
rotation read from the model's body orientations, ``l`` the segment length). That is exactly the
physics to compare with (inextensible, a stress-free curved shape given by construction, the EI we
set), the source is small enough to read, and 3.17.0 with noslip friction was checked against the
cantilever and buckling oracles before this module was written (DESIGN.md §7). 4.0 removed the
plugin; its flexcomp replacement models the strip as a mesh of elastic elements whose bending
stiffness is set through Young's modulus on a discretised area, whose rest curvature and clamp have
no such direct form, and which is one release old. When the pinned 3.x line stops installing, port
this file to flexcomp and rerun tests/test_mujoco_strip.py: its oracles say whether the port is right.

Model (placement plane (x, y) = MuJoCo world (x, z); gravity along -z; the plane's normal is world y):

- the strip is M = N + 1 box segments, N over the free part [0, L_f] and one rigid segment for the
  grasped part [L_f, L], joined by ball joints. Held, the chain hangs from the fingers toward the
  tip; released, the same strip is rebuilt with its tip segment as a free root (the state is handed
  over at rest). The box carries the mass (density * width * thickness * length) and the plugin's
  bending stiffness: it reads the second moment from the box, so the box is given the strip's
  thickness both ways and ``bend`` E = EI / (t^4 / 12), its density scaled by width / thickness to
  keep the mass (out of the plane the strip is then as stiff as in it; the motion is planar and the
  true width would make the lateral mode ~(w/t)^2 stiffer for nothing). The fingers' origin lies
  ds_f / 2 beyond the finger exit, so the plugin's joint length there is the half cell between the
  clamp and the first segment's middle (2 EI / ds_f, as a clamped discrete rod has it).
- the rest shape is built into the body orientations (the plugin's reference configuration): the
  natural curvature ``model_error.rest_kappa(s, L)`` integrated over each joint's midpoint cell,
  plus ``initial_bow`` as an out-of-straightness of the free part (w(s) = b sin^2(pi s / L_f)
  along the clamp tangent's left normal, tip and clamp on the axis, level at the clamp). Both are stress-free, so an
  unloaded held strip keeps them (the grasped segment is straightened by the fingers).
- contact: a sphere of radius ``NODE_RADIUS`` at every node collides with the tray plane, which lies
  that radius below ``surface.height`` so that a node touching the tray sits on it, as the planner's
  elastica (a line) does; condim 3, friction mu = min(mu1, mu2) on the elliptic cone, and the noslip
  solver (without it a stuck tip creeps under a buckled column's load). The tray's impedance is a
  direct stiffness and overdamped damping (``_build`` says why: a softer tray levered the laid
  part off the tray). The pyramidal cone was tried
  and dropped: its edges mix the normal with the light tangential direction, so the tray's normal
  stiffness fell with mu (a high-mu tray let the column sink without load). The strip does not collide with itself: a fold is found
  geometrically (``fold_checks``), as the rod does.
- the fingers: a body with three planar joints (x, z, rotation about y) whose position and velocity
  are prescribed every step (a heavy armature: the solver treats them as the arm), so the strip is
  moved through velocities and the tray's friction sees the motion (a teleported mocap parent drags
  the tip along unresisted; welds to a mocap body were unstable at the stiffness a clamp needs;
  the armature is heavy enough that the fingers' recoil within a step does not ratchet the strip). A
  stiff damped slide at the finger exit gives the grip 0.05 mm under ~100 EI / L_f^2: without it an
  inextensible column teleported into the tray has no way to shorten but to whip sideways.
  ``release`` hands the strip to the free model (the fingers open).
- dynamics: MuJoCo's ``discrete`` integrator (Newton solver: PGS left a pressed column jittering)
  with joint damping at ``damping_ratio`` of critical for the first clamped-free bending mode
  (2 zeta (EI / ds) / omega_1; default 1: at 0.2 the bass fillet's pressed strip jumped 42 mm at
  stage II k ~ 0.36). Why ``discrete`` and not ``implicitfast``: this damping is large against the
  light segments' inertia, and implicitfast solves the contacts (and the noslip pass) with the mass
  matrix M but then updates the velocity with M + h D, so the friction impulse that stopped a
  contact in the solve no longer stops it after the step: a tip pinned under a buckled column slid
  at force ratios 0.03-0.2 of mu = 0.5 (1 mm per step at 40-60 N normal, 1-6 N tangential; 41 mm by
  the default plan's node 9). ``discrete`` solves the constraints in the metric M + h D of the
  velocity update, and the same nodes slide 0.0-0.1 mm (tests: a pinned tip under a clamp moved
  10 mm sideways slides 0.18 mm, 30 mm with implicitfast). Noslip is still needed: without it the
  soft friction creeps (108 mm by node 9). ``update(g, t)`` moves the clamp over
  max(t - t_prev, the move at ``max_speed`` / ``max_turn_rate``) of simulated time, then steps with
  the clamp still until no node moves faster than ``settle_speed`` for three 10-step chunks in a row
  (``settle_time`` at most): the rod is quasi-static, this strip is dynamic and is made quasi-static by
  settling. ``cost`` counts the steps, the updates that did not settle and the wall time.

Known differences from the rod (findings, not tuned away; bench/cross_validate.py measures them):
a fresh contact has no friction until it carries load, so a tip dragged before it is pressed
slides (the rod anchors a node the moment it touches); the tray's normal compliance (0.02-0.07 mm
under 50-400 N); the grip slide and that compliance take up the first ~10 um of end shortening, so
a perfectly straight strip buckles one node later than the rod, and its bow is decided there: at
the touch the bow is a pitchfork that sub-mrad clamp angles against the tip-gripper chord decide
(0.3-2.3 mrad where the hanging tip lands 0.4-0.6 mm beside the planned tip), and the two engines
resolve it at different nodes. The engine itself has no handedness: a mirrored clamp path gives the
mirrored bow to 0.1 mm. A strip curled or bowed the plan's way (the cell's LOAD turn) takes the
planned bow in both.

Slip is measured on the nodes: a contact node's slip is the farthest its contact point has moved
along the tray from where it touched down, summed over its contact episodes (a node that lifts off
and lands again starts a new one); under ``SLIP_RESOLUTION`` it is the contacts' own compliance and
counts as none. A path length would book the pressed tip's rocking (~0.3 mm to and fro) over and
over. The contact point, not the node: a node is the centre of a contact sphere of radius
``NODE_RADIUS`` fixed to its segment, so a node whose segment turns by da on the tray rolls r da
without slipping (the tip turning from vertical to flat through stage II: 0.39 mm), a length the
rod, a line, has not. ``contact_x`` is the node's x less that rolling (x + r theta, theta its
segment's angle accumulated since the reset), the coordinate a no-slip contact keeps.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from drivers.sim import outcome
from drivers.sim.model_error import ModelError
from planning.job import DLO, Surface

MUJOCO_VERSION = "3.17.0"      # pyproject.toml pins the same
SLIP_RESOLUTION = 5e-5         # m: a contact node must move this far from where it touched to count as slip
CONTACT_TOL = 2e-4             # m: a node this close to the tray (centreline) counts as touching (geometric)
INTEGRATORS = ("discrete", "implicitfast", "Euler")   # MJCF names; RK4 diverges at this damping
CONTACT_STIFFNESS = 1e7        # 1/s^2: the tray's normal impedance (``_build`` says why)
CONTACT_DAMPING = 1e5          # 1/s
FINGER_ARMATURE = 1e4          # kg (kg m^2): the fingers' joints, prescribed every step (``_xml`` says why)
NODE_RADIUS = 2.5e-4           # m: the contact spheres (a node turning by a rolls r a along the tray)


@dataclass(frozen=True)
class MujocoEvent:
    kind: str        # touchdown | slip | fold | snap | release
    t: float
    s: float
    value: float
    detail: str = ""


@dataclass
class _Cost:
    steps: int = 0
    settle_steps: int = 0
    updates: int = 0
    wall: float = 0.0
    cpu: float = 0.0             # s of this process's CPU time in the updates (wall counts the host's load)
    last_settle: float = 0.0     # s of simulated time the last settle took
    unsettled: int = 0           # updates whose settle hit settle_time
    extra: dict = field(default_factory=dict)


def _qy(angle: float) -> np.ndarray:
    """Quaternion (w, x, y, z) of a rotation by ``angle`` about world/local y."""
    return np.array([math.cos(0.5 * angle), 0.0, math.sin(0.5 * angle), 0.0])


def _fmt(v) -> str:
    return " ".join(f"{float(a):.12g}" for a in np.atleast_1d(v))


class MujocoStrip:
    """A MuJoCo cable strip held by welded fingers above a tray (the interface of drivers.sim.engine)."""

    engine = "mujoco"

    def __init__(self, dlo: DLO, surface: Surface, model_error: ModelError | None = None,
                 n_segments: int = 40, *, gripper=None, slip_event_threshold: float = 5e-4,
                 timestep: float = 2.5e-4, max_speed: float = 0.05, max_turn_rate: float = 1.0,
                 settle_speed: float = 5e-4, settle_time: float = 1.5, incline: float = 0.0,
                 noslip_iterations: int = 20, solver: int = 2, damping_ratio: float = 1.0,
                 integrator: str = "discrete", contact_stiffness: float = CONTACT_STIFFNESS,
                 contact_damping: float = CONTACT_DAMPING, impratio: float = 1.0,
                 finger_armature: float = FINGER_ARMATURE):
        import mujoco
        if n_segments < 4:
            raise ValueError(f"n_segments must be >= 4, got {n_segments}")
        self._mj = mujoco
        self.model_error = ModelError() if model_error is None else model_error
        self.dlo, self.surface = self.model_error.apply(dlo, surface)
        self.EI = float(self.dlo.EI)
        self.h = float(self.surface.height)
        self.mu = float(self.surface.mu)
        self.N = int(n_segments)
        self.L = float(self.dlo.length)
        self.Lf = float(self.dlo.free_length)
        self.g_len = float(self.dlo.grasp_length)
        dsf = self.Lf / self.N
        self.Ng = 1                                   # the grasped part is one rigid segment
        self.M = self.N + 1
        # segment lengths from the tip: N free, then the grasped one; node i at s_nodes[i]
        self.ds = np.concatenate([np.full(self.N, dsf), [self.g_len]])
        self.s_nodes = np.concatenate([[0.0], np.cumsum(self.ds)])
        self.rho_a = self.dlo.density * self.dlo.width * self.dlo.thickness
        self.q = self.rho_a * self.model_error.gravity          # N/m
        self.timestep = float(timestep)
        self.max_speed = float(max_speed)
        self.max_turn_rate = float(max_turn_rate)
        self.settle_speed = float(settle_speed)
        self.settle_time = float(settle_time)
        self.incline = float(incline)
        self.noslip_iterations = int(noslip_iterations)
        self.solver = int(solver)        # mjtSolver: 2 Newton (PGS leaves a pressed column jittering)
        if integrator not in INTEGRATORS:
            raise ValueError(f"integrator must be one of {', '.join(INTEGRATORS)}, got {integrator!r}")
        # "discrete" solves the contacts in the metric the velocity update uses (module doc: the
        # pinned tip slid at force ratios far inside the cone under implicitfast)
        self.integrator = integrator
        self.damping_ratio = float(damping_ratio)
        if not (contact_stiffness > 0 and contact_damping > 0):
            raise ValueError(f"contact stiffness and damping must be > 0, got {contact_stiffness}, {contact_damping}")
        self.contact_stiffness, self.contact_damping = float(contact_stiffness), float(contact_damping)
        self.impratio = float(impratio)
        self.finger_armature = float(finger_armature)
        self.slip_event_threshold = float(slip_event_threshold)
        self.rest_angle = self._rest_angles()        # segment tangent angles (tip first) relative to the clamp
        self._build()
        self.events: list[MujocoEvent] = []
        self.t = 0.0
        self.held = True
        self.gripper = np.array([0.0, self.h + self.Lf, math.pi / 2])
        self.anchor = np.full(self.M + 1, np.nan)
        self.slip = np.zeros(self.M + 1)
        self._slip_base = np.zeros(self.M + 1)
        self._episode = np.zeros(self.M + 1)
        self.slip_total = 0.0
        self.release_slip = 0.0
        self.pre_release_tip = None
        self._slip_reported = 0.0
        self._roll = np.zeros(self.M + 1)            # r * (segment turn) of each node's sphere since reset
        self._theta_prev = None
        self._latched: set[str] = set()
        self._touched = False
        self._initialised = False
        self.cost = _Cost()
        if gripper is not None:
            self.reset(gripper)

    # -- the model ------------------------------------------------------------------
    def _rest_angles(self) -> np.ndarray:
        """Stress-free tangent angle of each segment (tip first, (M,)) relative to the clamp tangent:
        phi_rest(s) = int_{L_f}^{s} kappa0 + atan(w'(s)) on the free part (w the initial bow)."""
        me = self.model_error
        mid = 0.5 * (self.s_nodes[1:] + self.s_nodes[:-1])
        fine = np.linspace(0.0, self.L, 20001)
        k0 = me.rest_kappa(fine, self.L)
        cum = np.concatenate([[0.0], np.cumsum(0.5 * (k0[1:] + k0[:-1]) * np.diff(fine))])
        turn = np.interp(mid, fine, cum) - float(np.interp(self.Lf, fine, cum))
        b = float(me.initial_bow)
        # w = b sin^2(pi s / L_f) (ModelError's definition): w' = b (pi / L_f) sin(2 pi s / L_f)
        bow = np.where(mid < self.Lf, np.arctan(b * math.pi / self.Lf * np.sin(2.0 * math.pi * mid / self.Lf)), 0.0)
        # the grasped segment is rigid and lies along the exit tangent (the fingers straighten it),
        # so the exit joint's rest turn is the half cell [L_f - ds/2, L_f] alone
        return np.where(mid < self.Lf, turn + bow, 0.0)

    def _xml(self, held: bool) -> str:
        """MJCF of the strip: ``held`` -- the chain hangs from the fingers (a mocap body that is the
        grasped segment) toward the tip; released -- the same strip with the tip segment as a free
        root, the chain toward the end s = L."""
        t, w = float(self.dlo.thickness), float(self.dlo.width)
        E = self.EI / (t ** 4 / 12.0)
        G = E / 3.0                                  # incompressible food: nu = 1/2
        density = self.dlo.density * w / t           # the square section carries the strip's mass
        dt = self.timestep
        grav = self.model_error.gravity
        gvec = (grav * math.sin(self.incline), 0.0, -grav * math.cos(self.incline))
        r, mu, N, M = NODE_RADIUS, self.mu, self.N, self.M
        ds, rest = self.ds, self.rest_angle
        damp = f'damping="{self.damping:.9g}"'
        contact = (f'type="sphere" size="{r}" density="0" contype="1" conaffinity="0" condim="3" '
                   f'friction="{mu} 0 0" solref="{self.contact_solref}" solimp="{self.contact_solimp}" rgba="0 0 0 0"')

        def box(length, centre):
            # the plugin reads the second moment from the body's first geom: the box comes first
            return (f'<geom type="box" size="{0.5 * length:.9g} {0.5 * t:.9g} {0.5 * t:.9g}" '
                    f'pos="{centre:.9g} 0 0" density="{density:.9g}" contype="0" conaffinity="0"/>')

        parts = []
        if held:
            # bodies point toward the tip; segment j's origin is node j + 1 with its ball joint there.
            # The fingers' origin lies ds_f / 2 beyond the finger exit: the plugin's joint length there
            # (the distance between body origins) is then the half cell between the clamp and the first
            # segment's middle, the only part of the strip that bends at the clamp (2 EI / ds_f)
            off = 0.5 * float(ds[0])
            self._finger_offset = off
            # the fingers: three planar joints whose position and velocity are prescribed every step
            # (``_drive``; a heavy armature so the solver treats them as the arm they are), so the clamp
            # moves the strip through velocities and the tray's friction sees the motion (a teleported
            # mocap parent would drag the tip along unresisted). Within a step the fingers recoil under
            # the strip's load by F dt^2 / armature and are put back at the next: at armature 100 that
            # ratchet carried a loaded strip along the tray at 0.16 mm/s with the clamp still (curled
            # steak, 174 N on the tray, force ratio 0.35 of mu; the same at 5x mu, 100 noslip iterations
            # or impratio 100; half at half the step), which the campaign's LAY slips were; at 1e4 0.003 mm/s
            arm = f'armature="{self.finger_armature:g}"'
            parts.append(f'<body name="fingers"><joint name="fx" type="slide" axis="1 0 0" {arm}/>'
                         f'<joint name="fz" type="slide" axis="0 0 1" {arm}/>'
                         f'<joint name="fr" type="hinge" axis="0 1 0" {arm}/>'
                         f'{box(ds[N], off - 0.5 * ds[N])}'
                         f'<geom name="n{N + 1}" pos="{off - ds[N]:.9g} 0 0" {contact}/>'
                         '<plugin instance="cable"/>')
            prev_len = off
            for j in range(N - 1, -1, -1):
                turn = float(rest[j] - rest[j + 1])
                # the grip gives a little along the strip (a stiff, damped slide at the finger exit):
                # an inextensible column teleported into the tray by the fingers has no way to shorten
                # but to whip sideways; the slide lets the force build up and the column buckle
                grip = (f'<joint name="grip" type="slide" axis="1 0 0" stiffness="{self.grip_stiffness:.9g}" '
                        f'damping="{self.grip_damping:.9g}"/>' if j == N - 1 else "")
                parts.append(f'<body name="b{j}" pos="{prev_len:.12g} 0 0" quat="{_fmt(_qy(-turn))}">'
                             f'{grip}<joint name="j{j}" type="ball" {damp}/>{box(ds[j], 0.5 * ds[j])}'
                             f'<geom name="n{j + 1}" {contact}/>')
                if j == 0:
                    parts.append(f'<geom name="n0" pos="{float(ds[0]):.9g} 0 0" {contact}/>')
                parts.append('<plugin instance="cable"/>')
                prev_len = float(ds[j])
            parts.append("</body>" * (N + 1))
        else:
            # bodies point toward increasing s; segment j's origin is node j, the tip segment is the root
            for j in range(M):
                if j == 0:
                    head = '<body name="b0" pos="0 0 0.5"><freejoint name="root"/>'
                else:
                    turn = float(rest[j] - rest[j - 1])
                    head = (f'<body name="b{j}" pos="{float(ds[j - 1]):.12g} 0 0" quat="{_fmt(_qy(-turn))}">'
                            f'<joint name="j{j}" type="ball" {damp}/>')
                parts.append(head + box(ds[j], 0.5 * ds[j]) + f'<geom name="n{j}" {contact}/>')
                if j == M - 1:
                    parts.append(f'<geom name="n{M}" pos="{float(ds[j]):.9g} 0 0" {contact}/>')
                parts.append('<plugin instance="cable"/>')
            parts.append("</body>" * M)
        return f"""<mujoco model="strip">
  <extension>
    <plugin plugin="mujoco.elasticity.cable">
      <instance name="cable">
        <config key="twist" value="{G:.9g}"/>
        <config key="bend" value="{E:.9g}"/>
        <config key="flat" value="false"/>
        <config key="vmax" value="0"/>
      </instance>
    </plugin>
  </extension>
  <option timestep="{dt}" integrator="{self.integrator}" cone="elliptic"
          solver="{("PGS", "CG", "Newton")[self.solver]}" jacobian="dense"
          noslip_iterations="{self.noslip_iterations}" impratio="{self.impratio:g}" gravity="{_fmt(gvec)}"/>
  <size memory="20M"/>
  <worldbody>
    <geom name="tray" type="plane" pos="0 0 {self.h - r:.12g}" size="0 0 1" contype="0" conaffinity="1"
          condim="3" friction="{mu} 0 0" solref="{self.contact_solref}" solimp="{self.contact_solimp}"/>
    {''.join(parts)}
  </worldbody>
</mujoco>"""

    def _build(self) -> None:
        # clamped-free first bending mode of the free part: damp it about critically
        self.omega1 = 3.516 * math.sqrt(self.EI / (self.rho_a * self.Lf ** 4))
        self.damping = 2.0 * self.damping_ratio * (self.EI / self.ds[0]) / self.omega1
        # the grip's slide: 0.05 mm under the largest planned end forces (~100 EI / L_f^2), damped
        # so that its explicit spring is stable at the step (dt k < 2 c) and relaxes in a few steps
        self.grip_stiffness = 100.0 * self.EI / self.Lf ** 2 / 5e-5
        self.grip_damping = self.grip_stiffness * self.timestep
        # the tray's impedance as a direct (negative solref) stiffness and damping, per unit of the
        # contact's effective mass: k = 1e7 1/s^2, b = 1e5 1/s (16 x critical). The laid part must
        # stay on the tray under the lift-off point's load (50-400 N on one node): a time-constant
        # impedance (3 ms) sank that node 0.5-0.9 mm and levered the laid part and tip 0.5-1 mm off
        # the tray, which then slid with the rolling contact (default plan: 58 mm by the end of
        # stage III). This one sinks 0.02-0.07 mm; critically damped (b = 2 sqrt k) the pressed tip
        # bounced off the tray (2 kN impacts) and jumped 1-2 mm per node; at timestep 1e-3 the loaded
        # patch still slid 4.5 mm over the last stage III nodes, at 5e-4 0.3 mm. The step is 2.5e-4
        # (the default): a curled strip laid by a tall-arc plan (campaign job 0, steak, curl -0.14,
        # ~450 N at the lift-off) slid 26 mm at the end of stage III at 5e-4, 0.8 mm at 2.5e-4 and
        # 0.9 mm at 1.25e-4 (the rod: 0.1 mm); the bowed default plan is the same at all three
        self.contact_solref = f"-{self.contact_stiffness:g} -{self.contact_damping:g}"
        self.contact_solimp = "0.95 0.99 0.001 0.5 2"
        self._models = {}
        self._use(True)

    def _use(self, held: bool) -> None:
        """Switch to the held or the released model (built once, on first use)."""
        mj = self._mj
        if held not in self._models:
            m = mj.MjModel.from_xml_string(self._xml(held))
            d = mj.MjData(m)
            ids = {
                "bid": np.array([mj.mj_name2id(m, mj.mjtObj.mjOBJ_BODY, f"b{j}") for j in range(self.N if held else self.M)]),
                "tray": mj.mj_name2id(m, mj.mjtObj.mjOBJ_GEOM, "tray"),
                "node_geom": np.array([mj.mj_name2id(m, mj.mjtObj.mjOBJ_GEOM, f"n{i}") for i in range(self.M + 1)]),
                "ball_q": {j: m.jnt_qposadr[mj.mj_name2id(m, mj.mjtObj.mjOBJ_JOINT, f"j{j}")]
                           for j in (range(self.N) if held else range(1, self.M))},
                "grip_q": m.jnt_qposadr[mj.mj_name2id(m, mj.mjtObj.mjOBJ_JOINT, "grip")] if held else None,
                "clamp_q": [m.jnt_qposadr[mj.mj_name2id(m, mj.mjtObj.mjOBJ_JOINT, f"f{a}")] for a in "xzr"]
                if held else None,
                "clamp_v": [m.jnt_dofadr[mj.mj_name2id(m, mj.mjtObj.mjOBJ_JOINT, f"f{a}")] for a in "xzr"]
                if held else None,
                "free_q": None if held else m.jnt_qposadr[mj.mj_name2id(m, mj.mjtObj.mjOBJ_JOINT, "root")],
            }
            ids["geom_node"] = {int(g): i for i, g in enumerate(ids["node_geom"])}
            self._models[held] = (m, d, ids)
        self.model, self.data, self._ids = self._models[held]
        self._tray = self._ids["tray"]
        self._geom_node = self._ids["geom_node"]

    # -- poses --------------------------------------------------------------------------
    def _clamp_q(self, g) -> np.ndarray:
        """Finger joint targets (x, z, rotation about y) for the gripper pose: the fingers' origin
        ds_f / 2 beyond the exit, their x axis toward the tip (a rotation of -(phi + pi) about y)."""
        x, y, phi = (float(v) for v in g)
        off = 0.5 * float(self.ds[0])
        return np.array([x + off * math.cos(phi), y + off * math.sin(phi), -(phi + math.pi)])

    def _drive(self, g, g_next=None) -> None:
        """Fingers at the gripper pose ``g`` now, moving to ``g_next`` over the next step."""
        d, qa, va = self.data, self._ids["clamp_q"], self._ids["clamp_v"]
        q = self._clamp_q(g)
        d.qpos[qa] = q
        d.qvel[va] = 0.0 if g_next is None else (self._clamp_q(g_next) - q) / self.timestep

    def _set_shape(self, seg_angles, tip=None) -> None:
        """Put the strip in the pose with the given segment tangent angles (tip first, (M,)); held:
        hanging from the fingers, released: with its tip at ``tip``."""
        d, ids = self.data, self._ids
        d.qvel[:] = 0.0
        d.qacc_warmstart[:] = 0.0
        a, rest = np.asarray(seg_angles, dtype=float), self.rest_angle
        if self.held:
            d.qpos[ids["grip_q"]] = 0.0
            d.qpos[ids["clamp_q"]] = self._clamp_q(self.gripper)
            for j in range(self.N):
                qa = ids["ball_q"][j]
                d.qpos[qa:qa + 4] = _qy(-(float(a[j] - a[j + 1]) - float(rest[j] - rest[j + 1])))
        else:
            qa = ids["free_q"]
            d.qpos[qa:qa + 3] = (tip[0], 0.0, tip[1])
            d.qpos[qa + 3:qa + 7] = _qy(-a[0])
            for j in range(1, self.M):
                qa = ids["ball_q"][j]
                d.qpos[qa:qa + 4] = _qy(-(float(a[j] - a[j - 1]) - float(rest[j] - rest[j - 1])))
        self._mj.mj_forward(self.model, d)

    def reset(self, gripper_xyphi, shape_xy=None) -> None:
        """Start held at ``gripper_xyphi`` in the strip's rest shape along the clamp (straight and
        hanging for a straight strip under a vertical gripper), or from a free-part polyline
        (N+1, 2), tip first; then let it settle."""
        g = np.asarray(gripper_xyphi, dtype=float).reshape(3)
        if not np.all(np.isfinite(g)):
            raise ValueError(f"gripper pose must be finite, got {g}")
        self.held = True
        self._use(True)
        self.gripper = g.copy()
        ang = g[2] + self.rest_angle
        if shape_xy is not None:
            p = np.asarray(shape_xy, dtype=float).reshape(-1, 2)
            if p.shape[0] != self.N + 1:
                raise ValueError(f"shape_xy must have {self.N + 1} points (n_segments + 1), got {p.shape[0]}")
            dd = np.diff(p, axis=0)
            ang = ang.copy()
            ang[: self.N] = np.unwrap(np.arctan2(dd[:, 1], dd[:, 0]))
            ang[self.N:] = g[2]
        ang[self.N:] = g[2]
        self._set_shape(ang)
        self.anchor[:] = np.nan
        self.slip[:] = 0.0
        self._slip_base[:] = 0.0
        self._episode[:] = 0.0
        self.slip_total = 0.0
        self.release_slip = 0.0
        self.pre_release_tip = None
        self._slip_reported = 0.0
        self._roll[:] = 0.0
        self._theta_prev = None
        self.events.clear()
        self._latched.clear()
        self._touched = False
        self._initialised = True
        self._settle()
        self._check_events(self.t)

    # -- geometry ------------------------------------------------------------------
    def nodes(self) -> np.ndarray:
        """(M+1, 2) node positions in the plane, tip first."""
        d, bid = self.data, self._ids["bid"]
        out = np.empty((self.M + 1, 2))
        if self.held:
            # segment j's origin is node j + 1; the tip one segment on; the end s = L from the pose
            out[1: self.N + 1] = d.xpos[bid][:, [0, 2]]
            xm = d.xmat[bid[0]]
            out[0] = out[1] + self.ds[0] * np.array([xm[0], xm[6]])
            phi = self.gripper[2]
            out[self.M] = out[self.N] + self.ds[-1] * np.array([math.cos(phi), math.sin(phi)])
        else:
            out[: self.M] = d.xpos[bid][:, [0, 2]]
            xm = d.xmat[bid[-1]]
            out[self.M] = out[self.M - 1] + self.ds[-1] * np.array([xm[0], xm[6]])
        return out

    def seg_angles(self) -> np.ndarray:
        """Tangent angle of every segment (tip first, (M,)), toward increasing s, unwrapped."""
        xm = self.data.xmat[self._ids["bid"]]
        a = np.arctan2(xm[:, 6], xm[:, 0])
        if self.held:
            a = np.concatenate([a + math.pi, [self.gripper[2]]])     # held bodies point to the tip
        a = np.unwrap(a)
        if self.held:
            a += 2 * math.pi * round((self.gripper[2] - a[-1]) / (2 * math.pi))
        return a

    def _node_phi(self, upto: int) -> np.ndarray:
        th = self.seg_angles()
        phi = np.empty(upto + 1)
        phi[0] = th[0]
        phi[1:upto] = 0.5 * (th[: upto - 1] + th[1:upto])
        if upto == self.N and self.held:
            phi[upto] = self.gripper[2] + 2 * math.pi * round((th[upto - 1] - self.gripper[2]) / (2 * math.pi))
        else:
            phi[upto] = th[upto - 1] if upto == self.M else 0.5 * (th[upto - 1] + th[upto])
        return phi

    def shape(self) -> np.ndarray:
        """Free part, (N+1, 3) rows [x, y, phi] from the tip s = 0 to the fingers s = L_f."""
        return np.column_stack([self.nodes()[: self.N + 1], self._node_phi(self.N)])

    def full_shape(self) -> np.ndarray:
        return np.column_stack([self.nodes(), self._node_phi(self.M)])

    @property
    def s(self) -> np.ndarray:
        return self.s_nodes[: self.N + 1]

    def _contact_nodes(self) -> np.ndarray:
        """(M+1,) bool: nodes whose sphere has a contact with the tray now."""
        d = self.data
        on = np.zeros(self.M + 1, dtype=bool)
        if d.ncon:
            gg = d.contact.geom[: d.ncon]
            for g1, g2 in gg:
                other = g2 if g1 == self._tray else g1 if g2 == self._tray else -1
                i = self._geom_node.get(int(other))
                if i is not None:
                    on[i] = True
        return on

    @property
    def contact_mask(self) -> np.ndarray:
        y = self.nodes()[:, 1]
        n = self.N + 1 if self.held else self.M + 1
        return ((y <= self.h + CONTACT_TOL) | self._contact_nodes())[:n]

    def tip_position(self) -> np.ndarray:
        return self.nodes()[0].copy()

    def curvature(self) -> np.ndarray:
        mid = 0.5 * (self.ds[1:] + self.ds[:-1])
        return np.diff(self.seg_angles()) / mid

    def bending_energy(self) -> float:
        mid = 0.5 * (self.ds[1:] + self.ds[:-1])
        dth = np.diff(self.seg_angles()) - np.diff(self.rest_angle)
        return float(0.5 * np.sum(self.EI / mid * dth ** 2))

    def tray_force(self) -> np.ndarray:
        """Total force the tray applies on the strip, (fx, fy) in the plane (N)."""
        mj, d = self._mj, self.data
        f6 = np.zeros(6)
        tot = np.zeros(3)
        for c in range(d.ncon):
            con = d.contact[c]
            if self._tray not in (con.geom1, con.geom2):
                continue
            mj.mj_contactForce(self.model, d, c, f6)
            frame = np.asarray(con.frame).reshape(3, 3)      # rows: normal, tangent1, tangent2
            fw = frame.T @ f6[:3]                            # on geom2 from geom1... sign below
            tot += fw if con.geom1 == self._tray else -fw
        return np.array([tot[0], tot[2]])

    def is_flat(self, tol: float = 1e-3) -> bool:
        n = self.N + 1 if self.held else self.M + 1
        return outcome.is_flat(self.nodes()[:n], self.seg_angles()[: n - 1], self.h, self.ds[0], tol, self.folded())

    def folded(self) -> bool:
        return any(k.startswith("fold") for k in self._latched)

    def final_placement_error(self, target_x: float) -> float:
        return float(abs(self.tip_offset(target_x)))

    def tip_offset(self, target_x: float) -> float:
        return float(self.tip_position()[0] - float(target_x))

    # -- stepping -----------------------------------------------------------------------
    def _step(self, n: int, path=None) -> None:
        """``n`` steps; held, the fingers are prescribed every step: at rest at the gripper pose, or
        along ``path(i)`` (the pose after step i of these n)."""
        mj, m, d = self._mj, self.model, self.data
        for i in range(n):
            if self.held:
                if path is None:
                    self._drive(self.gripper)
                else:
                    self._drive(path(i), path(i + 1))
            mj.mj_step(m, d)
        self.cost.steps += n
        if not np.all(np.isfinite(d.qpos)):
            raise FloatingPointError("the MuJoCo strip diverged (non-finite state)")

    def _node_segment(self) -> np.ndarray:
        """(M+1,) the segment (``seg_angles`` index) each node's contact sphere is fixed to."""
        i = np.arange(self.M + 1)
        # held: node 0 on the tip segment, node i on segment i - 1 (body b{i-1}), node M on the fingers;
        # released: node i on segment i, the end node on the last segment
        return np.maximum(i - 1, 0) if self.held else np.minimum(i, self.M - 1)

    def contact_x(self) -> np.ndarray:
        """(M+1,) each node's x less its sphere's rolling since the reset (module doc): what moves
        when a contact slips, not when it rolls."""
        self._update_roll()
        return self.nodes()[:, 0] + self._roll

    def _update_roll(self) -> None:
        # angle increments wrapped to (-pi, pi]: called every few steps, a segment turns far less
        th = self.seg_angles()[self._node_segment()]
        if self._theta_prev is not None:
            self._roll += NODE_RADIUS * (np.mod(th - self._theta_prev + math.pi, 2 * math.pi) - math.pi)
        self._theta_prev = th

    def _book_slip(self) -> None:
        """Contacts' anchors and slip (module doc); called every few steps."""
        n = self.N + 1 if self.held else self.M + 1
        x = self.contact_x()
        on = self._contact_nodes()
        on[n:] = False
        new = on & np.isnan(self.anchor)
        self.anchor[new] = x[new]
        self._episode[new] = 0.0
        known = ~np.isnan(self.anchor)
        u = np.abs(np.where(known, x - np.where(known, self.anchor, 0.0), 0.0))
        grow = known & (u > self._episode)
        self._episode[grow] = u[grow]
        gone = ~on & known
        # a contact that lifts off keeps what it slid; the next touchdown starts a new episode
        self._slip_base[gone] += np.where(self._episode[gone] > SLIP_RESOLUTION, self._episode[gone], 0.0)
        self._episode[gone] = 0.0
        self.anchor[gone] = np.nan
        self.slip = self._slip_base + np.where(self._episode > SLIP_RESOLUTION, self._episode, 0.0)
        self.slip_total = float(np.max(self.slip))

    def _advance(self, g_from, g_to, duration: float, chunk: int = 5) -> None:
        """Move the fingers along the straight line g_from -> g_to over ``duration`` (held)."""
        n = max(1, math.ceil(duration / self.timestep - 1e-9))
        g_from, dg = np.asarray(g_from, dtype=float), np.asarray(g_to, dtype=float) - g_from
        done = 0
        while done < n:
            k = min(chunk, n - done)
            self._step(k, lambda i, k0=done: g_from + min(1.0, (k0 + i) / n) * dg)
            done += k
            if self.held:
                self.gripper = g_from + (done / n) * dg
            self._book_slip()

    def _settle(self, chunk: int = 10, max_time: float | None = None) -> float:
        """Step with the clamp still until no node moves faster than settle_speed; simulated seconds."""
        max_time = self.settle_time if max_time is None else max_time
        n_max = math.ceil(max_time / self.timestep)
        done, calm = 0, 0
        prev = self.nodes()
        while done < n_max:
            self._step(chunk)
            done += chunk
            self._book_slip()
            cur = self.nodes()
            v = float(np.max(np.linalg.norm(cur - prev, axis=1))) / (chunk * self.timestep)
            prev = cur
            # three calm chunks in a row: a swing's turning point is not rest
            calm = calm + 1 if v < self.settle_speed else 0
            if calm >= 3:
                break
        else:
            self.cost.unsettled += 1
        self.cost.settle_steps += done
        self.cost.last_settle = done * self.timestep
        return done * self.timestep

    def update(self, gripper_xyphi, t: float | None = None) -> np.ndarray:
        """Move the clamp to the gripper pose (x, y, phi) at s = L_f, advancing the simulation to ``t``
        (at most ``max_speed`` / ``max_turn_rate``), then settle; returns ``shape()``."""
        import time
        g = np.asarray(gripper_xyphi, dtype=float).reshape(3)
        if not np.all(np.isfinite(g)):
            raise ValueError(f"gripper pose must be finite, got {g}")
        t_prev = self.t
        self.t = float(t) if t is not None else self.t
        if not self._initialised:
            self.reset(g)
            return self.shape()
        if not self.held:
            self.gripper = g.copy()
            return self.shape()
        w0, c0 = time.perf_counter(), time.process_time()
        start = self.gripper.copy()
        d = g - start
        before = self.nodes()
        move = float(np.hypot(d[0], d[1]))
        duration = max(self.t - t_prev, move / self.max_speed, abs(d[2]) / self.max_turn_rate)
        if np.any(d) or duration > 0:
            self._advance(start, g, duration)
        self.gripper = g.copy()
        self._settle()
        self.cost.updates += 1
        self.cost.wall += time.perf_counter() - w0
        self.cost.cpu += time.process_time() - c0
        jump = float(np.max(np.linalg.norm(self.nodes() - before, axis=1)))
        if jump > 5.0 * (move + abs(d[2]) * self.Lf) + 0.5 * self.ds[0]:
            i = int(np.argmax(np.linalg.norm(self.nodes() - before, axis=1)))
            self._event("snap", float(self.s_nodes[i]), jump, "the strip jumped to another equilibrium")
        self._check_events(self.t)
        return self.shape()

    def simulate(self, seconds: float) -> None:
        """Run the simulation for ``seconds`` with the clamp (if held) still, settling or not."""
        self._advance(self.gripper, self.gripper, seconds)

    def release(self, t: float | None = None, max_time: float = 4.0) -> np.ndarray:
        """Open the fingers: the welds go and the strip lays itself down; returns ``full_shape()``."""
        self.t = float(t) if t is not None else self.t
        if not self.held:
            return self.full_shape()
        slip_held = self.slip_total
        self.pre_release_tip = self.tip_position().copy()
        ang, tip = self.seg_angles(), self.tip_position()
        t_sim = float(self.data.time)
        self.held = False
        self._use(False)
        self._set_shape(ang, tip)           # the same strip, now free (it was at rest: no velocity)
        self._theta_prev = self.seg_angles()[self._node_segment()]     # the nodes' spheres as the free model fixes them
        self.data.time = t_sim
        self._event("release", float(self.Lf), 0.0, "gripper opened")
        self._step(50)                     # let it start moving before judging rest
        self._settle(max_time=max_time)
        self.release_slip = self.slip_total - slip_held
        self._check_events(self.t)
        return self.full_shape()

    # -- events ----------------------------------------------------------------------
    def _event(self, kind, s, value, detail=""):
        self.events.append(MujocoEvent(kind, self.t, float(s), float(value), detail))

    def _latch(self, key: str, active: bool, s: float, value: float, detail: str) -> None:
        if active and key not in self._latched:
            self._latched.add(key)
            self._event("fold", s, value, detail)
        elif not active:
            self._latched.discard(key)

    def fold_checks(self) -> dict[str, tuple[bool, float, float]]:
        """Each fold test -> (active, s where, measure): the judge's ``drivers.sim.outcome.fold_checks``."""
        n = self.N + 1 if self.held else self.M + 1
        s = self.s_nodes[:n]
        return outcome.fold_checks(self.nodes()[:n], s, self.seg_angles()[: n - 1], self.curvature()[: n - 2],
                                   float(self.dlo.thickness), self.h, CONTACT_TOL,
                                   outcome.far_pairs(s, float(self.dlo.thickness), self.ds[0]))

    def _check_events(self, t: float) -> None:
        self.t = t
        if (self.nodes()[0, 1] <= self.h + CONTACT_TOL or self._contact_nodes()[0]) and not self._touched:
            self._touched = True
            self._event("touchdown", 0.0, 0.0, "tip touched the tray")
        if self.slip_total - self._slip_reported >= self.slip_event_threshold:
            self._slip_reported = self.slip_total
            where = float(self.s_nodes[int(np.argmax(self.slip))])
            self._event("slip", where, self.slip_total, f"total slip {self.slip_total * 1e3:.2f} mm")
        for key, (active, where, value) in self.fold_checks().items():
            self._latch(key, active, where, value, key.replace("fold_", "fold: "))

    def info(self) -> dict:
        cm = self.contact_mask
        return {
            "engine": self.engine,
            "held": self.held,
            "tip": self.tip_position().tolist(),
            "contact_nodes": int(cm.sum()),
            "contact_length": float(np.sum(self.ds[: len(cm) - 1][cm[:-1] & cm[1:]])),
            "slip_total": self.slip_total,
            "bending_energy": self.bending_energy(),
            "folded": self.folded(),
            "sim_time": float(self.data.time),
            "steps": self.cost.steps,
            "unsettled_updates": self.cost.unsettled,
        }
