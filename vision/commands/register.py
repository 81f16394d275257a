"""`dlo-cell register tray|camera`: the tray and the camera in the robot base frame.

``register tray --points POINTS.yaml --out tray.yaml``; POINTS.yaml::

    fiducials:                       # >= 4, spread over the tray
      - {name: A, tray: [0.0, 0.0, 0.0], tcp: [0.452, -0.101, 0.021]}
      - {name: B, tray: [0.3, 0.0, 0.0], tcp: [0.45, 0.199, 0.02, 3.14, 0, 0]}   # a UR pose works too
    max_rms: 0.002                   # optional, m

``register camera --image IMG --camera camera.yaml --tray tray.yaml --board ... --board-pose X Y [YAW]
--out camera.yaml [--job JOB.yaml]``: base_T_camera from a board lying on the tray
at the given pose (tray frame, its first corner at X Y), and with ``--job`` the
job's plane_to_camera.
"""
from __future__ import annotations

import argparse
from datetime import UTC, datetime

import cv2
import numpy as np

from planning.frames import matrix_to_pose
from planning.validate import ConfigError, Fields, load_yaml
from vision.calibration import write_yaml
from vision.commands.calibrate import add_board_args, board_from_args
from vision.registration import (
    MAX_TRAY_RMS,
    load_tray_yaml,
    plane_to_camera,
    register_camera,
    register_tray,
    tray_T_board_from,
)


def configure(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="what", required=True)
    t = sub.add_parser("tray", help="base_T_tray from TCP-touched fiducials (refused above 2 mm RMS)")
    t.add_argument("--points", required=True, help="YAML with the fiducials' nominal tray and touched TCP points")
    t.add_argument("--out", required=True, help="tray.yaml to write")
    c = sub.add_parser("camera", help="base_T_camera from one image of a board lying on the tray")
    c.add_argument("--image", required=True)
    c.add_argument("--camera", required=True, help="camera.yaml from 'dlo-cell calibrate camera'")
    c.add_argument("--tray", required=True, help="tray.yaml from 'dlo-cell register tray'")
    add_board_args(c)
    c.add_argument("--board-pose", type=float, nargs="+", required=True, metavar="X Y [YAW] [Z]",
                   help="board origin on the tray (tray frame, m) and its yaw (rad)")
    c.add_argument("--job", default=None, help="also write this job's plane_to_camera")
    c.add_argument("--out", required=True, help="camera.yaml to write (the input's keys plus base_T_camera)")


def _load_points(path: str):
    doc = load_yaml(path)
    top = Fields(doc, "", f"{path}: ")
    top.unknown({"fiducials", "max_rms"})
    items = doc.get("fiducials")
    if not isinstance(items, list) or not items:
        raise top.error("fiducials", "must be a list of {name, tray: [x, y, z], tcp: [x, y, z]} (fix: add them)")
    names, tray, tcp = [], [], []
    for i, it in enumerate(items):
        f = Fields(it, f"fiducials[{i}]", f"{path}: ")
        f.unknown({"name", "tray", "tcp"})
        names.append(f.string("name", f"#{i}"))
        tray.append(f.vector("tray", 3))
        raw = it.get("tcp")
        n = len(raw) if isinstance(raw, list) and len(raw) == 6 else 3
        tcp.append(f.vector("tcp", n)[:3])    # a UR pose: only its position touches the fiducial
    return names, np.array(tray), np.array(tcp), top.num("max_rms", MAX_TRAY_RMS, gt=0.0)


def _stamp() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")


def run_tray(args) -> int:
    names, tray, tcp, max_rms = _load_points(args.points)
    reg = register_tray(tcp, tray, names, max_rms=max_rms)
    doc = {
        "base_T_tray": [round(float(v), 7) for v in matrix_to_pose(reg.base_T_tray)],
        "base_T_tray_matrix": reg.base_T_tray.round(9).tolist(),
        "rms": round(reg.rms, 7),
        "residuals": {n: round(float(r), 7) for n, r in zip(names, reg.residuals)},
        "points": args.points,
        "date": _stamp(),
    }
    write_yaml(args.out, doc)
    print(f"tray registered from {len(names)} fiducials: RMS {reg.rms * 1e3:.2f} mm "
          f"(max {max(reg.residuals) * 1e3:.2f} mm) -> {args.out}")
    return 0


def run_camera(args) -> int:
    board = board_from_args(args)
    cam = load_yaml(args.camera)
    f = Fields(cam, "", f"{args.camera}: ")
    K = np.array(cam.get("K", []), float)
    if K.shape != (3, 3):
        raise f.error("K", "must be a 3x3 matrix (fix: run 'dlo-cell calibrate camera')")
    dist = np.array(cam.get("dist", [0, 0, 0, 0, 0]), float).ravel()
    img = cv2.imread(args.image, cv2.IMREAD_COLOR)
    if img is None:
        raise ConfigError(f"--image: {args.image} is not a readable image")
    if (img.shape[1], img.shape[0]) != (f.integer("width"), f.integer("height")):
        raise ConfigError(f"--image: {img.shape[1]}x{img.shape[0]} differs from the calibration's "
                          f"{cam['width']}x{cam['height']} (fix: use the calibrated camera mode)")
    bp = list(args.board_pose) + [0.0] * (4 - len(args.board_pose))
    if len(args.board_pose) < 2 or len(args.board_pose) > 4:
        raise ConfigError(f"--board-pose: give X Y [YAW] [Z], got {args.board_pose}")
    tray = load_tray_yaml(args.tray)
    tray_T_board = tray_T_board_from(bp[0], bp[1], z=bp[3], yaw=bp[2])
    reg = register_camera(img, board, K, dist, tray.base_T_tray, tray_T_board)
    out = dict(cam)
    out["base_T_camera"] = reg.base_T_camera.round(9).tolist()
    out["camera_registration"] = {"image": args.image, "board_reprojection_rms_px": round(reg.rms_px, 4),
                                  "points": reg.n_points, "tray": args.tray, "date": _stamp()}
    if args.job:
        from planning.job import load_job

        job = load_job(args.job)
        out["plane_to_camera"] = plane_to_camera(reg.base_T_camera, tray.base_T_tray, job.plane).round(9).tolist()
        out.pop("plane_to_camera_registered", None)
        out["camera_registration"]["job"] = args.job
    write_yaml(args.out, out)
    c = reg.base_T_camera[:3, 3]
    print(f"camera registered: board RMS {reg.rms_px:.3f} px over {reg.n_points} corners, camera at "
          f"({c[0]:.4f}, {c[1]:.4f}, {c[2]:.4f}) m in base -> {args.out}")
    return 0


def run(args) -> int:
    return run_tray(args) if args.what == "tray" else run_camera(args)
