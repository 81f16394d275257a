"""A loopback UR e-Series controller simulator that the real ur_rtde client drives unmodified.

RTDE v2 on 30004 (``rtde_server``), the dashboard on 29999 (``dashboard``), the script
port on 30003 (``script_port``, emulating ur_rtde's uploaded control script), all on one
127.x.y.z address, with the drivers' ``SimArm`` behind them (``arm_adapter``) on a
500 Hz controller clock (``controller``). Start one with
``drivers.ursim.process.start_simulator(host)`` (its own process; ``.host``,
``.inject(fault)``, ``.status()``, ``.stop()``) or ``dlo-cell ursim --host 127.0.0.2``.

Not simulated (accepted and logged, or absent): force mode, teach/freedrive, jogging,
contact detection, tool and digital I/O, the 30003 real-time state stream and the
primary/secondary interfaces (ur_rtde uses none of them), pause/resume (a dashboard
``pause`` stops the program).
"""
