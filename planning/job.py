"""What to place where: the job and its parts, loaded from YAML with the plan JSON's keys.

A job names the strip (inline or by a profile in ``config/dlo/``), the tray
surface, the vertical placement plane (its pose in the tray frame), the start
(the gripper holding the strip hanging straight down, in the tray frame) and the
target (where the tip touches the tray, along the plane's x axis, and the
rolling direction). SI units throughout.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

from planning.validate import ConfigError, Fields, load_yaml

FORCE_FACTOR = 200.0   # legacy contact force limit in EI / L_f^2, for a strip with no crush_pressure
DLO_DIR = Path(__file__).resolve().parent.parent / "config" / "dlo"


@dataclass(frozen=True)
class DLO:
    name: str
    length: float          # m, whole strip
    EI: float              # N m^2, bending stiffness
    width: float           # m, across the placement plane (what the camera does not see)
    thickness: float       # m, in the plane (what the camera sees)
    grasp_length: float    # m, held between the fingers
    color_bgr: tuple[int, int, int] = (60, 60, 200)
    density: float = 1050.0  # kg/m^3, for the simulated strip's gravity
    # N: the largest contact force the strip may take (the elastica's end force lambda_r, which the
    # tray contact and the fingers share). Set explicitly it overrides the food's bound below.
    max_contact_force: float | None = None
    # Pa: the contact pressure the food takes without damage (its fracture / crush stress in
    # compression; the profiles cite their source). The contact force bound is this pressure over
    # the contact area width x contact_length: the elastica's end force is a concentrated load (the
    # tip's end face in stage II, the lift-off line in stage III) that a food strip spreads over
    # about its own thickness, the default contact length.
    crush_pressure: float | None = None
    contact_length: float | None = None      # m; None: the thickness
    # where EI and density come from (a citation, a measurement, a mock-up); a job that sets them
    # inline says so here
    source: str = ""

    @property
    def contact_area(self) -> float:
        return self.width * (self.thickness if self.contact_length is None else self.contact_length)

    @property
    def crush_force(self) -> float | None:
        """N: crush_pressure x contact area (None without a crush pressure)."""
        return None if self.crush_pressure is None else float(self.crush_pressure) * self.contact_area

    @property
    def contact_force_source(self) -> str:
        if self.max_contact_force is not None:
            return "max_contact_force"
        return "crush_pressure" if self.crush_pressure is not None else "stiffness"

    @property
    def contact_force_limit(self) -> float:
        """max_contact_force if given, else the food's crush force; a strip with neither keeps the
        legacy stiffness rule FORCE_FACTOR EI / L_f^2 (plan meta names the source: a limit from the
        strip's own stiffness says nothing about what the food takes)."""
        if self.max_contact_force is not None:
            return float(self.max_contact_force)
        if self.crush_pressure is not None:
            return self.crush_force
        return FORCE_FACTOR * self.EI / self.free_length ** 2

    @property
    def free_length(self) -> float:
        """L_f = L - g: the elastica part from the tip to the fingers."""
        return self.length - self.grasp_length

    def to_json(self) -> dict:
        d = asdict(self)
        d["color_bgr"] = list(self.color_bgr)
        return d


@dataclass(frozen=True)
class Surface:
    height: float = 0.0          # m, tray surface y in the placement plane
    normal_angle: float = math.pi / 2  # rad, alpha(n) of the surface normal in the plane
    mu_dlo_tray: float = 0.5
    mu_tray_table: float = 0.5

    @property
    def mu(self) -> float:
        """The composite non-slip coefficient mu = min(mu1, mu2)."""
        return min(self.mu_dlo_tray, self.mu_tray_table)


@dataclass(frozen=True)
class PlanePose:
    """The vertical placement plane in the tray frame: origin (x, y, z), yaw about the tray normal."""

    x: float = 0.0
    y: float = 0.0
    z: float = 0.0
    yaw: float = 0.0


@dataclass(frozen=True)
class Start:
    """Gripper (the point s = L_f where the strip leaves the fingers) in the tray frame."""

    x: float
    y: float
    z: float
    yaw: float = 0.0


@dataclass(frozen=True)
class Target:
    x: float                 # m, tip touch point along the placement plane's x axis
    direction: str = "right"  # rolling direction: right (+x) or left (-x)


@dataclass(frozen=True)
class Job:
    name: str
    dlo: DLO
    surface: Surface
    plane: PlanePose
    start: Start
    target: Target
    clearance: float = 0.01   # m, fingers above the tray at the last node (release takes over)
    source: str = ""
    extra: dict = field(default_factory=dict, compare=False)

    @property
    def direction(self) -> str:
        return self.target.direction


def _dlo_from(f: Fields) -> DLO:
    f.unknown({"name", "length", "EI", "width", "thickness", "grasp_length", "color_bgr", "density",
               "max_contact_force", "crush_pressure", "contact_length", "source"})
    length = f.num("length", gt=0.0, le=2.0)
    grasp = f.num("grasp_length", gt=0.0)
    if grasp >= 0.5 * length:
        raise f.error("grasp_length", f"must be < half the length ({0.5 * length:g} m), got {grasp:g}")
    color = f.vector("color_bgr", 3, [60, 60, 200])
    return DLO(
        name=f.string("name", "strip"),
        length=length,
        EI=f.num("EI", gt=0.0),
        width=f.num("width", gt=0.0),
        thickness=f.num("thickness", gt=0.0),
        grasp_length=grasp,
        color_bgr=tuple(int(max(0, min(255, c))) for c in color),
        density=f.num("density", 1050.0, gt=0.0),
        max_contact_force=f.num("max_contact_force", gt=0.0) if f.has("max_contact_force") else None,
        crush_pressure=f.num("crush_pressure", gt=0.0, le=1e8) if f.has("crush_pressure") else None,
        contact_length=f.num("contact_length", gt=0.0, le=length) if f.has("contact_length") else None,
        source=f.string("source", ""),
    )


def load_dlo_profile(name: str, source: str = "") -> DLO:
    path = DLO_DIR / f"{name}.yaml"
    if not path.is_file():
        have = sorted(p.stem for p in DLO_DIR.glob("*.yaml"))
        raise ConfigError(f"{source}dlo.profile: no profile {name!r} (fix: use one of {', '.join(have)})")
    return _dlo_from(Fields(load_yaml(path), "dlo", f"{path.name}: "))


def job_from_dict(doc: dict, source: str = "") -> Job:
    src = f"{source}: " if source else ""
    top = Fields(doc, "", src)
    top.unknown({"name", "dlo", "surface", "plane", "start", "target", "clearance", "direction", "extra"})
    d = top.sub("dlo")
    if d.has("profile"):
        base = load_dlo_profile(d.string("profile"), src).to_json()
        over = {k: v for k, v in d.data.items() if k != "profile"}
        if ({"EI", "density"} & set(over)) and "source" not in over:
            # the profile's citation is not the number the job uses
            over["source"] = f"{', '.join(sorted({'EI', 'density'} & set(over)))} set in the job"
        base.update(over)
        dlo = _dlo_from(Fields(base, "dlo", src))
    else:
        dlo = _dlo_from(d)
    s = top.sub("surface", {})
    s.unknown({"height", "normal_angle", "mu_dlo_tray", "mu_tray_table"})
    surface = Surface(
        height=s.num("height", 0.0),
        normal_angle=s.num("normal_angle", math.pi / 2),
        mu_dlo_tray=s.num("mu_dlo_tray", 0.5, gt=0.0, le=5.0),
        mu_tray_table=s.num("mu_tray_table", 0.5, gt=0.0, le=5.0),
    )
    if abs(surface.normal_angle - math.pi / 2) > 1e-9:
        raise s.error("normal_angle", "only a horizontal tray (pi/2) is supported; tilt the plane pose instead")
    p = top.sub("plane", {})
    p.unknown({"x", "y", "z", "yaw"})
    plane = PlanePose(p.num("x", 0.0), p.num("y", 0.0), p.num("z", 0.0), p.num("yaw", 0.0))
    st = top.sub("start")
    st.unknown({"x", "y", "z", "yaw"})
    start = Start(st.num("x"), st.num("y"), st.num("z"), st.num("yaw", plane.yaw))
    t = top.sub("target")
    t.unknown({"x", "direction"})
    direction = t.string("direction", top.data.get("direction", "right"), choices=("right", "left"))
    target = Target(t.num("x"), direction)
    clearance = top.num("clearance", 0.01, gt=0.0, le=0.2)
    tip_height = start.z - plane.z - dlo.free_length
    if tip_height < surface.height - 1e-9:
        raise st.error("z", f"the hanging tip would be {surface.height - tip_height:.3f} m below the tray "
                            f"(fix: raise start.z to at least {plane.z + surface.height + dlo.free_length:.3f})")
    return Job(name=top.string("name", Path(source).stem if source else "job"), dlo=dlo, surface=surface,
               plane=plane, start=start, target=target, clearance=clearance, source=source,
               extra=dict(top.data.get("extra") or {}))


def load_job(path: str | Path) -> Job:
    return job_from_dict(load_yaml(path), str(path))


def job_to_dict(job: Job) -> dict:
    """The job in the plan JSON's key names (round-trips through job_from_dict)."""
    return {
        "name": job.name,
        "dlo": job.dlo.to_json(),
        "surface": asdict(job.surface),
        "plane": asdict(job.plane),
        "start": asdict(job.start),
        "target": asdict(job.target),
        "direction": job.direction,
        "clearance": job.clearance,
    }
