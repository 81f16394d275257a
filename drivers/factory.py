"""Build the drivers a config names: ``type: ur_rtde | mock``, ``robotiq | mock``, ``opencv | mock``.

Config sections (every key optional unless marked; unknown keys are errors):

robot, type ur_rtde: host (required), frequency 500, flags [upload_script, ...], ur_cap_port 50002,
    rt_priority 0, reconnect_attempts 3
robot, type mock: seed 0, noise 1.0 (scale on the default encoder/F/T noise; 0 = none), q0 [6],
    floor_z (m, base z of a rigid plane the TCP presses into), gain_scale 0.2
gripper, type robotiq: host (required), port 63352, timeout 2.0, force, speed (the cell's defaults)
gripper, type mock: object_width (m), activation_time 1.0, force, speed
camera, type opencv: device (index) or source (file or URL), width, height, fps, exposure, loop false,
    pace (files: play at their frame rate; default true)
camera, type mock: fps 30, seed 0, width, height (must match the camera model when given)
"""
from __future__ import annotations

import numpy as np

from drivers.clock import Clock, WallClock
from planning.validate import ConfigError, Fields

ROBOT_KEYS = {
    "ur_rtde": {"type", "host", "frequency", "flags", "ur_cap_port", "rt_priority", "reconnect_attempts"},
    "mock": {"type", "seed", "noise", "q0", "floor_z", "gain_scale"},
}
GRIPPER_KEYS = {
    "robotiq": {"type", "host", "port", "timeout", "force", "speed"},
    "mock": {"type", "object_width", "activation_time", "force", "speed"},
}
CAMERA_KEYS = {
    "opencv": {"type", "device", "source", "width", "height", "fps", "exposure", "loop", "pace"},
    "mock": {"type", "fps", "seed", "width", "height"},
}


def _fields(cfg, name: str, source: str) -> Fields:
    return cfg if isinstance(cfg, Fields) else Fields(cfg, name, source)


def make_robot(cfg, clock: Clock | None = None, kin=None, source: str = ""):
    from drivers.ur_rtde_robot import URRTDERobot, flags_from_names, validate_host
    f = _fields(cfg, "robot", source)
    kind = f.string("type", choices=tuple(ROBOT_KEYS))
    f.unknown(ROBOT_KEYS[kind])
    if kind == "ur_rtde":
        host = validate_host(f.data.get("host"), f._name("host"))
        return URRTDERobot(host, frequency=f.num("frequency", 500.0, gt=0.0, le=500.0),
                           flags=flags_from_names(f.data.get("flags"), f._name("flags")),
                           ur_cap_port=f.integer("ur_cap_port", 50002, ge=1, le=65535),
                           rt_priority=f.integer("rt_priority", 0, ge=0, le=99),
                           reconnect_attempts=f.integer("reconnect_attempts", 3, ge=0),
                           clock=clock or WallClock())
    from drivers.mock_robot import ArmParams, MockRobot
    if clock is None:
        raise ConfigError(f"{f._name('type')}: the mock robot needs the shared clock (programming error: "
                          f"pass clock=)")
    scale = f.num("noise", 1.0, ge=0.0)
    base = ArmParams()
    params = ArmParams(noise_q=base.noise_q * scale, noise_force=base.noise_force * scale,
                       noise_torque=base.noise_torque * scale,
                       floor_z=f.num("floor_z") if f.has("floor_z") else None,
                       gain_scale=f.num("gain_scale", base.gain_scale, gt=0.0, le=1.0))
    q0 = np.array(f.vector("q0", 6)) if f.has("q0") else None
    return MockRobot(clock, kin=kin, params=params, q0=q0, seed=f.integer("seed", 0, ge=0))


def make_gripper(cfg, clock: Clock | None = None, listener=None, object_width=None, source: str = ""):
    f = _fields(cfg, "gripper", source)
    kind = f.string("type", choices=tuple(GRIPPER_KEYS))
    f.unknown(GRIPPER_KEYS[kind])
    for k in ("force", "speed"):
        if f.has(k):
            f.integer(k, ge=0, le=255)
    if kind == "robotiq":
        from drivers.robotiq import RobotiqURCap
        from drivers.ur_rtde_robot import validate_host
        host = validate_host(f.data.get("host"), f._name("host"))
        return RobotiqURCap(host, port=f.integer("port", 63352, ge=1, le=65535),
                            timeout=f.num("timeout", 2.0, gt=0.0))
    from drivers.mock_gripper import MockGripper
    if clock is None:
        raise ConfigError(f"{f._name('type')}: the mock gripper needs the shared clock (pass clock=)")
    width = f.num("object_width", gt=0.0, le=0.085) if f.has("object_width") else object_width
    return MockGripper(clock, object_width=width, listener=listener,
                       activation_time=f.num("activation_time", 1.0, ge=0.0))


def make_camera(cfg, clock: Clock | None = None, camera_model=None, world=None, dlo=None, render=None,
                tray=None, source: str = ""):
    """``tray`` = (surface_height, (x_min, x_max)) in the plane, for the mock camera's renderer."""
    f = _fields(cfg, "camera", source)
    kind = f.string("type", choices=tuple(CAMERA_KEYS))
    f.unknown(CAMERA_KEYS[kind])
    width = f.integer("width", ge=1) if f.has("width") else None
    height = f.integer("height", ge=1) if f.has("height") else None
    if kind == "opencv":
        from drivers.opencv_camera import OpenCVCamera
        if f.has("device") and f.has("source"):
            raise f.error("source", "give either device (an index) or source (a file or URL), not both")
        src = f.integer("device", ge=0) if f.has("device") else f.string("source", None) if f.has("source") \
            else 0
        return OpenCVCamera(src, width=width, height=height,
                            fps=f.num("fps", gt=0.0) if f.has("fps") else None,
                            exposure=f.num("exposure") if f.has("exposure") else None,
                            clock=clock or WallClock(), loop=f.boolean("loop", False),
                            pace=f.boolean("pace") if f.has("pace") else None)
    from drivers.mock_camera import MockCamera
    if clock is None or camera_model is None:
        raise ConfigError(f"{f._name('type')}: the mock camera needs the shared clock and the camera model "
                          f"(pass clock= and camera_model=)")
    for key, v, model_v in (("width", width, getattr(camera_model, "width", None)),
                            ("height", height, getattr(camera_model, "height", None))):
        if v is not None and model_v is not None and int(model_v) != v:
            raise f.error(key, f"{v} differs from the camera model's {model_v} (fix: remove it or match "
                               f"camera.yaml)")
    return MockCamera(camera_model, world, dlo, clock, fps=f.num("fps", 30.0, gt=0.0, le=240.0),
                      seed=f.integer("seed", 0, ge=0), render=render, tray=tray)
