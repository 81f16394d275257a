"""Which physics engine plays the true strip of the mock cell (``sim.engine`` in mock.yaml).

Every engine implements the same small interface, the one ``drivers.sim.strip.SimStrip``
defines and ``cell.world.SimWorld``, the mock camera, ``cell.release_model`` and the benches
use: ``reset(gripper_xyphi, shape_xy=None)``, ``update(gripper_xyphi, t)``, ``release(t)``,
``shape()``, ``full_shape()``, ``s``, ``contact_mask``, ``tip_position()``, ``tip_offset(x)``,
``is_flat()``, ``folded()``, ``events``, ``slip_total``, ``release_slip``, ``model_error``,
``dlo``, ``surface``, ``N``, ``Lf``, ``t``, ``info()``. The engines share no code beyond it, so
one can judge the other.

- ``rod``: our discretised inextensible rod (``drivers/sim/strip.py``).
- ``mujoco``: a MuJoCo cable (``drivers/sim/mujoco_strip.py``), the field's standard
  simulator, written independently of the planner and of the rod.
"""
from __future__ import annotations

ENGINES = ("rod", "mujoco")


DEFAULT_SEGMENTS = {"rod": 40, "mujoco": 20}   # the cable's dense chain costs ~n^3 a step (its module doc)


def make_strip(engine: str, dlo, surface, model_error=None, n_segments: int | None = None, **kw):
    """A true strip of ``engine`` for the job's ``dlo`` and ``surface`` and the ``model_error``
    (``n_segments`` over the free part: the engine's default when None)."""
    if n_segments is None:
        n_segments = DEFAULT_SEGMENTS.get(engine, 40)
    if engine == "rod":
        from drivers.sim.strip import SimStrip
        return SimStrip(dlo, surface, model_error, n_segments, **kw)
    if engine == "mujoco":
        try:
            from drivers.sim.mujoco_strip import MujocoStrip
        except ImportError as e:
            raise RuntimeError(f"sim.engine mujoco needs the mujoco package ({e}); "
                               "fix: pip install -e '.[dev]' or set sim.engine: rod") from None
        return MujocoStrip(dlo, surface, model_error, n_segments, **kw)
    raise ValueError(f"unknown strip engine {engine!r} (one of {', '.join(ENGINES)})")


def engine_of(strip) -> str:
    """The engine name of a strip made by ``make_strip``."""
    return getattr(strip, "engine", "rod")
