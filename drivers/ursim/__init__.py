"""A loopback UR e-Series controller simulator that the real ur_rtde client drives unmodified.

RTDE v2 on 30004, the dashboard on 29999, the script port on 30003 (emulating
ur_rtde's uploaded control script), all on one 127.x.y.z address, with the drivers'
``SimArm`` behind them. Start one with ``drivers.ursim.process.start_simulator(host)``
(its own process) or ``dlo-cell ursim --host 127.0.0.2``.
"""
