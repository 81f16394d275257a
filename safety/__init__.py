"""Safety: the limits, the command gate (the only path from a command to a driver) and the monitors."""
from safety.gate import GatedRobot, SafetyGate, SafetyTrip
from safety.limits import KeepOut, Limits, limits_from_config, tray_keep_out
from safety.monitors import (
                             CameraStalenessMonitor,
                             DeadlineMonitor,
                             ForceMonitor,
                             MonitorSet,
                             SafetyModeMonitor,
                             StateFreshnessMonitor,
                             Trip,
)

__all__ = [
                             "CameraStalenessMonitor",
                             "DeadlineMonitor",
                             "ForceMonitor",
                             "GatedRobot",
                             "KeepOut",
                             "Limits",
                             "MonitorSet",
                             "SafetyGate",
                             "SafetyModeMonitor",
                             "SafetyTrip",
                             "StateFreshnessMonitor",
                             "Trip",
                             "limits_from_config",
                             "tray_keep_out",
]
