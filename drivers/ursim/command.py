"""``dlo-cell ursim``: run the loopback UR controller simulator in the foreground.

    dlo-cell ursim --host 127.0.0.2              # until Ctrl-C
    dlo-cell ursim --host 127.0.0.3 --duration 60 --unlock-delay 0.5

Any ur_rtde client (or the cell with ``robot: {type: ur_rtde, host: 127.0.0.2}``)
can then connect to RTDE 30004, the dashboard 29999 and the script port 30003.
"""
from __future__ import annotations

import logging
import signal
import sys
import time

from planning.validate import ConfigError


def configure(parser) -> None:
    parser.add_argument("--host", default="127.0.0.2",
                        help="loopback address to bind, any of 127.0.0.0/8 (default 127.0.0.2)")
    parser.add_argument("--duration", type=float, default=None,
                        help="stop after this many seconds (default: run until Ctrl-C)")
    parser.add_argument("--unlock-delay", type=float, default=5.0,
                        help="seconds after a protective stop before it may be unlocked (PolyScope: 5)")
    parser.add_argument("--no-remote-control", action="store_true",
                        help="answer 'false' to 'is in remote control' (ur_rtde then refuses to connect)")
    parser.add_argument("--tcp", type=float, nargs=6, metavar=("X", "Y", "Z", "RX", "RY", "RZ"), default=None,
                        help="flange -> TCP as a UR pose (default: the Robotiq 2F-85 TCP, z = 0.174 m)")
    parser.add_argument("--quiet-sensors", action="store_true", help="no encoder or force noise")
    parser.add_argument("--seed", type=int, default=0, help="noise seed")
    parser.add_argument("-v", "--verbose", action="store_true", help="log every controller event")


def run(args) -> int:
    from drivers.ursim.controller import SimConfig
    from drivers.ursim.simulator import Simulator, is_loopback

    if not is_loopback(args.host):
        raise ConfigError(f"--host {args.host!r}: must be a loopback address 127.x.y.z "
                          "(fix: e.g. --host 127.0.0.2)")
    if args.duration is not None and not args.duration > 0:
        raise ConfigError(f"--duration {args.duration}: must be > 0 seconds (fix: e.g. --duration 60)")
    if args.tcp is not None and not all(abs(v) < 1.0 for v in args.tcp[:3]):
        raise ConfigError(f"--tcp {args.tcp}: the TCP offset must be within 1 m of the flange (fix: metres, "
                          "e.g. --tcp 0 0 0.174 0 0 0)")
    if not args.unlock_delay >= 0:
        raise ConfigError(f"--unlock-delay {args.unlock_delay}: must be >= 0 (fix: e.g. --unlock-delay 5)")
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, stream=sys.stderr,
                        format="%(asctime)s %(name)s %(message)s")
    sys.setswitchinterval(0.0005)
    cfg = SimConfig(host=args.host, unlock_delay_s=args.unlock_delay, remote_control=not args.no_remote_control,
                    noisy=not args.quiet_sensors, seed=args.seed, tcp_offset=args.tcp)
    try:
        sim = Simulator(cfg).start()
    except OSError as e:
        raise ConfigError(f"--host {args.host}: cannot bind ports 30004/29999/30003 ({e.strerror}); "
                          "fix: pick another 127.x.y.z or stop the other simulator")
    print(f"ursim: UR5e controller on {args.host} (RTDE 30004, dashboard 29999, script 30003); "
          "Ctrl-C stops it", flush=True)
    stop_at = None if args.duration is None else time.monotonic() + args.duration
    signal.signal(signal.SIGTERM, lambda *_: (_ for _ in ()).throw(KeyboardInterrupt()))
    try:
        while stop_at is None or time.monotonic() < stop_at:
            time.sleep(0.1)
    except KeyboardInterrupt:
        pass
    finally:
        sim.stop()
    print("ursim: stopped", flush=True)
    return 0
