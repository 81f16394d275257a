"""How the simulated strip differs from the planner's model (the "real food" error).

The planner assumes the nominal EI, length and grasp, no gravity and the nominal
friction. The simulated strip applies a ``ModelError``: a fixed setting, or one
drawn with a seed from configured bounds (``ModelErrorBounds``).

Config (``model_error:`` in mock.yaml; each key a number or a [min, max] range)::

    model_error:
      seed: 7
      stiffness_scale: [0.8, 1.25]   # EI_true = EI * scale
      length_scale: [0.98, 1.02]     # L_true = L * scale
      gravity_scale: 1.0             # 0 = no gravity (the planner's model), 1 = 9.81 m/s^2
      grasp_offset: [-0.003, 0.003]  # m, more of the strip held (+) or less (-) than planned
      friction_scale: [0.8, 1.2]     # mu_true = mu * scale
      grasp_slip: 0.006              # m of the strip that slides out of the fingers, once, while
                                     # the transport carries it (cell.world.SimWorld; 0 = a firm grasp)
      rest_curvature: [-0.3, 0.3]    # rad: the natural curl, total turning of the unloaded strip
                                     # over its whole length L (signed, see below)
      rest_curvature_gradient: 0.0   # rad: how the curl varies along the strip (see below)
      initial_bow: 0.0               # m: out-of-straightness of the strip as it is put in the fingers

Rest (natural) curvature, in the placement plane with kappa = dphi/ds and s = 0 at the free tip::

    kappa0(s) = (rest_curvature + rest_curvature_gradient * (2 s / L - 1)) / L

so the unloaded strip turns by ``rest_curvature`` from tip to end; positive curls
counter-clockwise in the plane (seen with plane x to the right, y up). Real food is never
straight and nobody knows the sign before it touches (DESIGN §5: the touch is a pitchfork
decided by it). ``initial_bow`` b is a stress-free out-of-straightness of the free part,
w(s) = b sin^2(pi s / L_f) along the tangent's left normal (zero at the tip and the clamp and
level at the clamp, so the fingers do not undo it): the column imperfection that picks a
branch where the rest curvature is zero. Both engines build it into the rest shape.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, replace

import numpy as np

from planning.job import DLO, Surface
from planning.validate import ConfigError, Fields

G = 9.81  # m/s^2

_RANGES = {  # key -> (allowed min, allowed max)
    "stiffness_scale": (0.05, 20.0),
    "length_scale": (0.5, 1.5),
    "gravity_scale": (0.0, 5.0),
    "grasp_offset": (-0.05, 0.05),
    "friction_scale": (0.0, 20.0),
    "grasp_slip": (0.0, 0.05),
    # appended after the older keys: a seed draws the same older errors as before
    "rest_curvature": (-3.0, 3.0),
    "rest_curvature_gradient": (-3.0, 3.0),
    "initial_bow": (-0.02, 0.02),
}


@dataclass(frozen=True)
class ModelError:
    stiffness_scale: float = 1.0
    length_scale: float = 1.0
    gravity_scale: float = 1.0     # the real world has gravity; the planner ignores it
    grasp_offset: float = 0.0      # m
    friction_scale: float = 1.0
    # m: the grasp gives way once while the strip is carried through the air (a wet fillet in a
    # parallel gripper): that much more of it hangs free (applied by cell.world.SimWorld)
    grasp_slip: float = 0.0
    rest_curvature: float = 0.0           # rad over the length (module doc)
    rest_curvature_gradient: float = 0.0  # rad
    initial_bow: float = 0.0              # m

    def rest_kappa(self, s, length: float):
        """Natural curvature kappa0(s) (1/m) of the true strip of ``length`` at arclength ``s``
        (s = 0 the free tip)."""
        s = np.asarray(s, dtype=float)
        return (self.rest_curvature + self.rest_curvature_gradient * (2.0 * s / length - 1.0)) / length

    @classmethod
    def none(cls) -> ModelError:
        """The planner's own model: no gravity, nominal everything."""
        return cls(gravity_scale=0.0)

    def apply(self, dlo: DLO, surface: Surface) -> tuple[DLO, Surface]:
        """The true strip and surface the simulation uses."""
        length = dlo.length * self.length_scale
        grasp = dlo.grasp_length + self.grasp_offset
        if not 0.0 < grasp < length:
            raise ConfigError(f"model_error.grasp_offset: grasp length {grasp:g} m outside (0, {length:g}) "
                              "(fix: use a smaller offset)")
        true_dlo = replace(dlo, EI=dlo.EI * self.stiffness_scale, length=length, grasp_length=grasp)
        true_surface = replace(surface, mu_dlo_tray=surface.mu_dlo_tray * self.friction_scale,
                               mu_tray_table=surface.mu_tray_table * self.friction_scale)
        return true_dlo, true_surface

    @property
    def gravity(self) -> float:
        return G * self.gravity_scale

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_config(cls, doc: dict | None, source: str = "", rng: np.random.Generator | None = None
                    ) -> ModelError:
        """Fixed values or ranges; ranges are sampled with ``rng`` or the doc's ``seed``."""
        bounds = ModelErrorBounds.from_config(doc, source)
        if rng is None:
            rng = np.random.default_rng(bounds.seed)
        return bounds.sample(rng)


@dataclass(frozen=True)
class ModelErrorBounds:
    """Closed intervals per field; a degenerate interval is a fixed value."""

    stiffness_scale: tuple[float, float] = (1.0, 1.0)
    length_scale: tuple[float, float] = (1.0, 1.0)
    gravity_scale: tuple[float, float] = (1.0, 1.0)
    grasp_offset: tuple[float, float] = (0.0, 0.0)
    friction_scale: tuple[float, float] = (1.0, 1.0)
    grasp_slip: tuple[float, float] = (0.0, 0.0)
    rest_curvature: tuple[float, float] = (0.0, 0.0)
    rest_curvature_gradient: tuple[float, float] = (0.0, 0.0)
    initial_bow: tuple[float, float] = (0.0, 0.0)
    seed: int | None = None

    def sample(self, rng: np.random.Generator) -> ModelError:
        vals = {}
        for key in _RANGES:  # fixed order: the same seed gives the same error
            lo, hi = getattr(self, key)
            vals[key] = float(lo) if hi == lo else float(rng.uniform(lo, hi))
        return ModelError(**vals)

    @classmethod
    def from_config(cls, doc: dict | None, source: str = "") -> ModelErrorBounds:
        src = f"{source}: " if source else ""
        f = Fields(doc or {}, "model_error", src)
        f.unknown(set(_RANGES) | {"seed"})
        out = {}
        for key, (amin, amax) in _RANGES.items():
            default = getattr(cls, key)
            v = f.data.get(key)
            if isinstance(v, (list, tuple)):
                lo, hi = f.vector(key, 2)
            elif v is None:
                lo, hi = default
            else:
                lo = hi = f.num(key)
            if lo > hi:
                raise f.error(key, f"range must be [min, max] with min <= max, got [{lo:g}, {hi:g}]")
            if lo < amin or hi > amax:
                raise f.error(key, f"must lie within [{amin:g}, {amax:g}], got [{lo:g}, {hi:g}]")
            out[key] = (lo, hi)
        seed = f.integer("seed", ge=0) if f.has("seed") else None
        return cls(**out, seed=seed)
