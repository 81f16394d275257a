"""The dashboard server (TCP 29999): one text line in, one line out, PolyScope 5 wording.

ur_rtde reads the banner on connect, then asks ``PolyscopeVersion`` and ``get serial
number`` (and ``is in remote control`` for any host but localhost/127.0.0.1); its
``unlockProtectiveStop`` and ``stop`` compare the reply text exactly, so the replies
below are PolyScope's own strings.
"""
from __future__ import annotations

import logging
import socket

from drivers.robot import RuntimeState
from drivers.ursim.controller import ROBOT_MODE_NAMES, SAFETY_NAMES
from drivers.ursim.net import ConnectionServer

log = logging.getLogger("ursim.dashboard")

PORT = 29999
BANNER = "Connected: Universal Robots Dashboard Server"


def polyscope_string(version) -> str:
    major, minor, bugfix, build = version
    return f"URSoftware {major}.{minor}.{bugfix}.{build} (Dec 2026)"


def handle_line(ctl, line: str) -> tuple[str, bool]:
    """The reply to one dashboard command and whether to close the connection afterwards."""
    cmd = line.strip()
    low = cmd.lower()
    arm = ctl.arm
    cfg = ctl.cfg
    if low == "polyscopeversion":
        return polyscope_string(cfg.polyscope_version), False
    if low == "get serial number":
        return cfg.serial_number, False
    if low == "get robot model":
        return cfg.robot_model, False
    if low == "is in remote control":
        return "true" if cfg.remote_control else "false", False
    if low == "robotmode":
        return f"Robotmode: {ROBOT_MODE_NAMES.get(arm.robot_mode, arm.robot_mode)}", False
    if low == "safetymode":
        return f"Safetymode: {SAFETY_NAMES.get(arm.safety_mode, arm.safety_mode)}", False
    if low == "safetystatus":
        return f"Safetystatus: {SAFETY_NAMES.get(arm.safety_mode, arm.safety_mode)}", False
    if low == "programstate":
        state = "PLAYING" if arm.playing else "STOPPED"
        name = ctl.program_name if arm.playing else (ctl.loaded_program or ctl.program_name)
        return f"{state} {name or '<unnamed>'}", False
    if low == "running":
        return f"Program running: {'true' if arm.playing else 'false'}", False
    if low == "get loaded program":
        return (f"Loaded program: {ctl.loaded_program}" if ctl.loaded_program else "No program loaded"), False
    if low.startswith("load "):
        name = cmd[5:].strip()
        if not name.endswith(".urp"):
            return f"File not found: {name}", False
        ctl.loaded_program = name
        return f"Loading program: {name}", False
    if low == "play":
        if not ctl.loaded_program:
            return "Failed to execute: play", False
        if not arm.safe_to_run():
            return "Failed to execute: play", False
        from drivers.ursim.programs import IdleProgram
        stem = ctl.loaded_program.rsplit("/", 1)[-1].removesuffix(".urp")
        stem = "".join(ch if ch.isalnum() or ch == "_" else "_" for ch in stem) or "program"
        ctl.submit_program(IdleProgram(stem), "dashboard")
        return "Starting program", False
    if low == "stop":
        ctl.stop_program("stopped from the dashboard")
        return "Stopped", False
    if low == "pause":
        if arm.runtime_state != RuntimeState.PLAYING:
            return "Failed to execute: pause", False
        ctl.stop_program("paused from the dashboard (the simulator stops the program)")
        return "Pausing program", False
    if low == "unlock protective stop":
        return ctl.unlock_protective_stop()[1], False
    if low == "close safety popup":
        return "closing safety popup", False
    if low == "close popup":
        ctl.popup = ""
        return "closing popup", False
    if low.startswith("popup "):
        ctl.popup = cmd[6:]
        return "showing popup", False
    if low == "power on":
        ctl.power_on()
        return "Powering on", False
    if low == "power off":
        ctl.power_off()
        return "Powering off", False
    if low == "brake release":
        ctl.brake_release()
        return "Brake releasing", False
    if low == "restart safety":
        ctl.release_emergency_stop()
        ctl.unlock_protective_stop()
        return "Restarting safety", False
    if low.startswith("addtolog "):
        ctl.log_event(f"log: {cmd[9:]}")
        return "Added log message", False
    if low == "isprogramsaved":
        return f"true {ctl.program_name or '<unnamed>'}", False
    if low == "get operational mode":
        return "NONE", False
    if low.startswith("setuserrole "):
        return f"Setting user role: {cmd[12:]}", False
    if low == "shutdown":
        ctl.power_off()
        return "Shutting down", True
    if low == "quit":
        return "Disconnected", True
    return f"could not understand: '{cmd}'", False


class DashboardServer(ConnectionServer):
    thread_name = "dashboard-conn"
    nodelay = True

    def handle(self, sock: socket.socket) -> None:
        sock.sendall((BANNER + "\n").encode())
        buf = b""
        while True:
            data = sock.recv(4096)
            if not data:
                return
            buf += data
            while b"\n" in buf:
                raw, buf = buf.split(b"\n", 1)
                reply, close = handle_line(self.ctl, raw.decode("utf-8", "replace"))
                sock.sendall((reply + "\n").encode())
                if close:
                    return

