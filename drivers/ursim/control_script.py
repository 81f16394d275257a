"""ur_rtde 1.6.5's ``rtde_control.script``, emulated command for command.

The same register protocol as the uploaded script: the main loop reads the command
id from ``input_int_register_0`` (+ the injected offset), arguments from the input
registers in recipe order, signals ready (1) / done (2) in ``output_int_register_0``
and writes results to output int registers 1/2 and doubles 0..5; servo, speed, move
and stop threads run as in the script.
"""
from __future__ import annotations

import numpy as np

from drivers.mock_robot import STEP
from drivers.ursim import motion
from drivers.ursim.programs import Program, move_path, register_offset

# Commands the script's main loop runs every cycle and answers with "ready" at once.
RT_CMDS = frozenset({24, 11, 9, 10, 6, 25, 26, 27, 38, 58, 66, 67, 68, 69, 70, 71})
STOP_SCRIPT = 255



class ControlScript(Program):
    """ur_rtde 1.6.5's ``rtde_control.script``, command for command."""

    def __init__(self, text: str):
        super().__init__(text)
        self.off = register_offset(text)
        self.path = move_path(text)
        self.servo = None          # servo_thrd
        self.speed = None          # speed_thrd
        self.mover = None          # move_thrd
        self.stopper = None        # stop_thrd
        self.servo_target = None
        self.servo_time, self.servo_lookahead, self.servo_gain = STEP, 0.1, 300.0
        self.speed_type, self.speed_target, self.speed_acc, self.speed_time = 0, np.zeros(6), 0.5, 0.5
        self.stop_type = 0         # the script's global: 0 stopj, 1 stopl (set by async stopl only)
        self.async_wr_count = 0
        self.async_op_id = 0
        self.main_moving = False   # a blocking motion of the main thread owns the arm

    # -- registers -------------------------------------------------------------------
    def ri(self, i: int) -> int:
        return self.ctl.inputs.ints[i + self.off]

    def rf(self, i: int) -> float:
        return self.ctl.inputs.doubles[i + self.off]

    def rq(self, i: int) -> np.ndarray:
        d = self.ctl.inputs.doubles
        return np.array(d[i + self.off:i + self.off + 6], dtype=float)

    def wi(self, i: int, val) -> None:
        self.ctl.out_int[i + self.off] = int(val)

    def wf(self, i: int, val) -> None:
        self.ctl.out_double[i + self.off] = float(val)

    def wq(self, i: int, vec) -> None:
        for k, x in enumerate(vec):
            self.wf(i + k, x)

    def signal_ready(self) -> None:
        self.wi(0, 1)

    def signal_done(self) -> None:
        self.wi(0, 2)

    def write_async_progress(self, value: int) -> None:
        self.async_wr_count = 0 if self.async_wr_count + 1 > 127 else self.async_wr_count + 1
        if value == 0:
            self.async_op_id = 0 if self.async_op_id + 1 > 127 else self.async_op_id + 1
        reg = self.async_wr_count * 65536 + self.async_op_id * 16777216
        if value >= 0:
            reg += min(value, 32767) + 32768
        self.wi(2, reg)

    # -- main loop ---------------------------------------------------------------------
    def main(self):
        self.write_async_progress(-1)
        self.signal_ready()
        keep_running = True
        executing = False
        while keep_running:
            cmd = self.ri(0)
            if cmd in RT_CMDS:
                keep_running = yield from self.process(cmd)
                self.signal_ready()
            elif cmd == 0:
                executing = False
                self.signal_ready()
            else:
                if not executing:
                    keep_running = yield from self.process(cmd)
                executing = True
            if keep_running:
                yield
        self.ctl.log_event("RTDE Control Script Terminated")

    def _blocking(self, gen):
        """A main-thread motion: servo/speed threads stand aside until it ends."""
        self.main_moving = True
        try:
            yield from gen
        finally:
            self.main_moving = False

    def stop_async_move(self) -> None:
        if self.mover is not None and self.mover.alive:
            self.kill_thread(self.mover)
            self.write_async_progress(-1)
        self.mover = None

    def _ik(self, pose, seed=None, what: str = "get_inverse_kin"):
        arm = self.ctl.arm
        q = arm.kin.ik_pose(np.asarray(pose, dtype=float), arm.q if seed is None else np.asarray(seed))
        if q is None:
            self.ctl.runtime_error(f"{what}: no solution for pose {np.round(pose, 4).tolist()}")
        return q

    def process(self, cmd: int):
        """One command (generator: blocking commands take cycles); returns False for stop script."""
        ctl, arm = self.ctl, self.ctl.arm
        if cmd in (1, 2, 3, 4):
            v, a, is_async = self.rf(6), self.rf(7), self.ri(1) == 1
            target = self.rq(0)
            if cmd == 2:
                target = self._ik(target, what="movej_ik")
            elif cmd == 4:
                target = arm.kin.fk_pose(target)
            if target is None:
                return False
            gen = self.movej(target, a, v) if cmd in (1, 2) else self.movel(target, a, v)
            self.stop_async_move()
            if is_async:
                self.mover = self.run_thread("move", self._async_op(gen, "mover"))
            else:
                yield from self._blocking(gen)
        elif cmd in (6, 12, 18, 19, 20, 21, 41, 51, 52, 53, 56, 57, 62, 63, 64, 65, 66):
            ctl.log_event(f"command {cmd} accepted but not simulated")
        elif cmd == 7:
            yield from self._blocking(self.stop_motion(10.0, linear=True))
        elif cmd == 8:
            ctl.zero_ft()
        elif cmd in (9, 10):
            self.speed_type = 1 if cmd == 9 else 0
            self.speed_acc, self.speed_time = self.rf(6), self.rf(7)
            self.speed_target = self.rq(0)
            if self.speed is None or not self.speed.alive:
                self.speed = self.run_thread("speed", self.speed_thread())
        elif cmd in (11, 24):
            q = self.rq(0)
            if cmd == 24:
                seed = self.servo_target if self.servo_target is not None else arm.q
                q = self._ik(q, seed, what="servoL get_inverse_kin")
                if q is None:
                    return False
            self.servo_target = q
            self.servo_time, self.servo_lookahead, self.servo_gain = self.rf(8), self.rf(9), self.rf(10)
            if self.servo is None or not self.servo.alive:
                self.servo = self.run_thread("servo", self.servo_thread())
        elif cmd == 15:
            self.kill_thread(self.speed)
            self.speed = None
            yield from self._blocking(self.stop_motion(self.rf(0), linear=self.speed_type == 0))
        elif cmd == 16:
            self.kill_thread(self.servo)
            self.servo = None
            self.servo_target = None
            yield from self._blocking(self.stop_motion(self.rf(0), linear=True))
        elif cmd == 17:
            ctl.payload_mass = self.rf(0)
            cog = [self.rf(1), self.rf(2), self.rf(3)]
            if any(cog):
                ctl.payload_cog = cog
        elif cmd == 25:
            self.wi(1, 0)                              # no tool contact in the simulation
        elif cmd == 26:
            self.wf(0, STEP)
        elif cmd == 27:
            steps = max(0, self.ri(1))
            hist = ctl.q_hist
            self.wq(0, hist[-1 - min(steps, len(hist) - 1)] if hist else arm.q)
        elif cmd == 28:
            self.wq(0, arm.kin.fk_pose(arm.target_q))
        elif cmd == 29:
            arm.set_tcp(self.rq(0))
        elif cmd in (30, 46, 60, 61):
            pose = self.rq(0)
            seed = self.rq(6) if cmd in (30, 61) else arm.q
            if cmd in (60, 61):
                self.wi(1, 1 if arm.kin.ik_pose(pose, seed) is not None else 0)
            else:
                q = self._ik(pose, seed)
                if q is None:
                    return False
                self.wq(0, q)
        elif cmd == 31:
            ctl.protective_stop("protective_stop() called by the control script")
        elif cmd in (33, 34):
            yield from self._exec_stop(self.rf(0), self.ri(1) == 1)
        elif cmd == 35:
            ctl.watchdog_register = f"input_int_register_{self.off}"
            freq = self.rf(0)
            if freq > 0:
                arm.set_watchdog(freq)
        elif cmd == 36:
            self.wi(1, 1 if ctl.within_safety_limits_pose(self.rq(0)) else 0)
        elif cmd == 37:
            self.wi(1, 1 if ctl.within_safety_limits_q(self.rq(0)) else 0)
        elif cmd == 38:
            self.wq(0, np.zeros(6))
        elif cmd == 39:
            self.wq(0, motion.pose_trans(self.rq(0), self.rq(6)))
        elif cmd == 40:
            self.wq(0, arm.tcp_offset())
        elif cmd == 42:
            yield from self._blocking(self.stop_motion(1.2, linear=True))
        elif cmd in (43, 44):
            self.wq(0, arm.kin.fk_pose(arm.q if cmd == 43 else self.rq(0)))
        elif cmd == 45:
            self.stop_async_move()
            gen = self.exec_move_path()
            if self.ri(1) == 1:
                self.mover = self.run_thread("move", self._async_op(gen, "mover"))
            else:
                yield from self._blocking(gen)
        elif cmd == 47:
            self.wi(1, 1 if arm.at_rest(1e-4) else 0)
        elif cmd == 58:
            T = arm.kin.fk_flange(arm.q)
            self.wq(0, np.concatenate([T[:3, 3], motion.rotvec(T[:3, :3])]))
        elif cmd == STOP_SCRIPT:
            ctl.log_event("Received stop script!")
        else:
            ctl.log_event(f"unknown command {cmd}")
        if not arm.playing:
            return False           # halted (protective stop, runtime error): "done" is never signalled
        if cmd != STOP_SCRIPT:
            self.signal_done()
        return cmd != STOP_SCRIPT

    # -- threads ---------------------------------------------------------------------------
    def _async_op(self, gen, attr: str):
        self.write_async_progress(0)
        yield from gen
        setattr(self, attr, None)
        self.write_async_progress(-1)

    def _exec_stop(self, decel: float, is_async: bool):
        stop_move = True
        if self.stopper is not None and self.stopper.alive:
            stop_move = False                      # an async stop is already under way
            self.kill_thread(self.stopper)
            self.stopper = None
            self.write_async_progress(-1)
        if stop_move:
            self.stop_async_move()
        if is_async:
            self.stop_type = 1
            self.stopper = self.run_thread("stop", self._async_op(
                self.stop_motion(decel, linear=True), "stopper"))
        else:
            # As the script has it: a synchronous stop uses the last async stop's type (stopj at first).
            yield from self._blocking(self.stop_motion(decel, linear=self.stop_type == 1))

    def servo_thread(self):
        arm = self.ctl.arm
        while True:
            if self.main_moving or self.servo_target is None:
                yield
                continue
            arm.servo(self.servo_target, self.servo_time, self.servo_lookahead, self.servo_gain)
            yield from self.wait(self.servo_time)

    def speed_thread(self):
        arm = self.ctl.arm
        while True:
            if self.main_moving:
                yield
                continue

            def target(q_ref):
                if self.speed_type == 1:
                    return self.speed_target
                return motion.dls_joint_velocity(arm.kin.jacobian(q_ref), self.speed_target)

            yield from self.speed_joints(target, max(self.speed_acc, 1e-3),
                                         self.speed_time if self.speed_time > 0 else 0.5)

    def exec_move_path(self):
        arm = self.ctl.arm
        for i, (kind, is_pose, vals, kw) in enumerate(self.path):
            self.write_async_progress(i)
            a, v = kw.get("a", 1.4), kw.get("v", 1.05)
            if kind == "movej":
                q = self._ik(vals) if is_pose else np.asarray(vals)
                if q is None:
                    return
                yield from self.movej(q, a, v)
            else:
                pose = np.asarray(vals) if is_pose else arm.kin.fk_pose(np.asarray(vals))
                yield from self.movel(pose, a, v)


