"""`dlo-cell calibrate camera --images DIR --board chessboard|charuco --cols C --rows R --square S --out camera.yaml`."""
from __future__ import annotations

import argparse

from planning.validate import ConfigError
from vision.calibration import BoardSpec, calibrate, camera_yaml_dict, load_images, write_yaml

MAX_RMS_PX = 1.0


def add_board_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--board", choices=("chessboard", "charuco"), default="chessboard")
    p.add_argument("--cols", type=int, required=True, help="chessboard: inner corners across; charuco: squares")
    p.add_argument("--rows", type=int, required=True, help="chessboard: inner corners down; charuco: squares")
    p.add_argument("--square", type=float, required=True, help="square side, metres")
    p.add_argument("--marker", type=float, default=0.0, help="ChArUco marker side, metres (default 0.7 square)")
    p.add_argument("--dictionary", default="DICT_4X4_50", help="ChArUco ArUco dictionary")


def board_from_args(args) -> BoardSpec:
    return BoardSpec(args.board, args.cols, args.rows, args.square, args.marker, args.dictionary)


def configure(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="what", required=True)
    p = sub.add_parser("camera", help="intrinsics and distortion from board images")
    p.add_argument("--images", required=True, help="folder of board images (one camera mode)")
    add_board_args(p)
    p.add_argument("--out", required=True, help="camera.yaml to write")
    p.add_argument("--max-rms", type=float, default=MAX_RMS_PX, help="refuse a calibration above this RMS (px)")


def run(args) -> int:
    board = board_from_args(args)
    images, names = load_images(args.images)
    cal = calibrate(images, board, names)
    if cal.rms > args.max_rms:
        worst = max(range(len(cal.per_view_rms)), key=lambda i: cal.per_view_rms[i])
        raise ConfigError(f"calibrate: reprojection RMS {cal.rms:.3f} px > {args.max_rms} px "
                          f"(worst view {cal.used[worst]}, {cal.per_view_rms[worst]:.2f} px; fix: drop blurred views)")
    write_yaml(args.out, camera_yaml_dict(cal))
    K = cal.K
    print(f"calibrated {len(cal.used)}/{len(images)} views: RMS {cal.rms:.3f} px, fx {K[0, 0]:.1f} fy {K[1, 1]:.1f} "
          f"cx {K[0, 2]:.1f} cy {K[1, 2]:.1f}, dist {[round(float(d), 4) for d in cal.dist]} -> {args.out}")
    if cal.skipped:
        print(f"board not found in: {', '.join(cal.skipped)}")
    print("next: 'dlo-cell register camera' fills plane_to_camera")
    return 0
