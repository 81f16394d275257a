"""The simulated world of the mock cell: the strip (``strip.SimStrip``), how it differs from the
planner's model (``model_error.ModelError``) and the renderer the mock camera and the datasets use
(``render``; imported on its own since it pulls in OpenCV)."""
from drivers.sim.model_error import ModelError, ModelErrorBounds
from drivers.sim.strip import SimStrip, StripEvent

__all__ = ["ModelError", "ModelErrorBounds", "SimStrip", "StripEvent"]
