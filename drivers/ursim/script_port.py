"""The script port (TCP 30003) and the emulated programs it starts.

A client sends URScript as text: ``def name(): ... end`` (a program; it replaces the
running one) or single statements. ur_rtde uploads its ``rtde_control`` script,
which this module does not parse but *emulates*: ``ControlScript`` runs the same
register protocol as ur_rtde 1.6.5's ``rtde_control.script`` (main loop, command
ids, ready/done handshake in ``output_int_register_0``, results in output
registers 1/2 and doubles 0..5, the servo/speed/move/stop threads). Each URScript
thread is a Python generator; every ``yield`` is one ``sync()`` (2 ms), so a
blocking ``movej`` or ``stopl`` spans as many controller cycles as it takes.

Other programs (ur_rtde's custom script functions) run through ``GenericProgram``,
which understands a small statement subset (register writes, moves, stops, sleep,
sync, textmsg) and logs the rest as not simulated.
"""
from __future__ import annotations

import ast
import logging
import re
import socket
import threading

import numpy as np

from drivers.mock_robot import STEP
from drivers.ursim import motion

log = logging.getLogger("ursim.script")

PORT = 30003

# Commands the script's main loop runs every cycle and answers with "ready" at once.
RT_CMDS = frozenset({24, 11, 9, 10, 6, 25, 26, 27, 38, 58, 66, 67, 68, 69, 70, 71})
STOP_SCRIPT = 255


# -- program text ----------------------------------------------------------------------
def split_programs(buffer: str) -> tuple[list[tuple[str, str]], str]:
    """Complete items in a script-port stream: ("program", text) for ``def``/``sec`` blocks closed by a
    top-level ``end``, ("statement", line) for lone top-level lines; returns the unparsed rest."""
    items: list[tuple[str, str]] = []
    lines = buffer.split("\n")
    rest = lines.pop()                      # the unterminated last line stays buffered
    block: list[str] | None = None
    consumed = 0
    for i, line in enumerate(lines):
        top = line[:1] not in (" ", "\t")
        word = line.strip()
        if block is None:
            if top and re.match(r"(def|sec)\s+\w+\s*\(", word):
                block = [line]
            elif word and not word.startswith("#"):
                items.append(("statement", word))
                consumed = i + 1
            else:
                consumed = i + 1
        else:
            block.append(line)
            if top and word == "end":
                items.append(("program", "\n".join(block) + "\n"))
                block = None
                consumed = i + 1
    remaining = lines[consumed:] + [rest]
    return items, "\n".join(remaining)


def program_name(text: str) -> str:
    m = re.match(r"\s*(?:def|sec)\s+(\w+)", text)
    return m.group(1) if m else "<unnamed>"


def register_offset(text: str) -> int:
    """ur_rtde injects the register offset (0 or 24) right after this marker."""
    m = re.search(r"# int register offset\n\s*(\d+)", text)
    return int(m.group(1)) if m else 0


_NUM = r"[-+0-9.eE]+"
_MOVE_RE = re.compile(r"(movej|movel|movep)\(\s*(p?)\[([^\]]*)\]\s*((?:,\s*\w+\s*=\s*" + _NUM + r")*)\s*\)")


def parse_move(stmt: str):
    """``movej([..], a=.., v=.., r=..)`` -> (kind, is_pose, values, kwargs) or None."""
    m = _MOVE_RE.search(stmt)
    if not m:
        return None
    vals = [float(x) for x in m.group(3).split(",")]
    kw = {k: float(v) for k, v in re.findall(r"(\w+)\s*=\s*(" + _NUM + ")", m.group(4))}
    return m.group(1), m.group(2) == "p", vals, kw


def move_path(text: str) -> list:
    """The moves ur_rtde injected into ``exec_move_path`` (after ``# inject move path``)."""
    i = text.find("# inject move path\n")
    if i < 0:
        return []
    body = text[i:].split("\n    end", 1)[0]
    return [mv for mv in (parse_move(line) for line in body.splitlines()) if mv is not None]


def make_program(text: str):
    if "RTDE Control Script" in text or program_name(text) == "rtde_control":
        return ControlScript(text)
    return GenericProgram(text)


# -- threads ------------------------------------------------------------------------
class ScriptThread:
    def __init__(self, name: str, gen):
        self.name, self.gen, self.alive = name, gen, True


class Program:
    """Cooperative URScript threads stepped once per controller cycle."""

    def __init__(self, text: str):
        self.text = text
        self.name = program_name(text)
        self.ctl = None
        self.threads: list[ScriptThread] = []

    def start(self, ctl) -> None:
        self.ctl = ctl
        self.threads = [ScriptThread("main", self.main())]

    def run_thread(self, name: str, gen) -> ScriptThread:
        th = ScriptThread(name, gen)
        self.threads.append(th)            # it runs in this same cycle, after its parent
        return th

    def kill_thread(self, th: ScriptThread | None) -> None:
        if th is not None and th.alive:
            th.alive = False
            th.gen.close()

    def step(self) -> bool:
        """Advance every live thread one sync(); False once the main thread has ended."""
        i = 0
        while i < len(self.threads):
            th = self.threads[i]
            if th.alive:
                try:
                    next(th.gen)
                except StopIteration:
                    th.alive = False
            if not self.ctl.arm.playing:   # a thread halted the program (runtime error, stop)
                return False
            i += 1
        self.threads = [t for t in self.threads if t.alive]
        return bool(self.threads) and self.threads[0].name == "main"

    def kill(self) -> None:
        for th in self.threads:
            self.kill_thread(th)
        self.threads = []

    def main(self):
        yield

    # -- motion primitives (generators; each yield is one cycle) ------------------------
    def wait(self, seconds: float):
        for _ in range(max(1, int(round(seconds / STEP)))):
            yield

    def movej(self, q, a: float, v: float):
        arm = self.ctl.arm
        if not arm.move_j(q, v, a):
            return
        while not arm.move_done():
            yield
            if not arm.playing:
                return
        arm.idle()

    def movel(self, pose, a: float, v: float):
        """Straight TCP line with a trapezoidal profile, IK each cycle warm-started on the last."""
        ctl = self.ctl
        arm = ctl.arm
        p0 = arm.kin.fk_pose(arm.target_q)
        pose = np.asarray(pose, dtype=float)
        T = motion.movel_duration(p0, pose, v, a)
        dist, ang = motion.pose_distance(p0, pose)
        d, va = (dist, v) if motion.trapezoid_duration(dist, v, a) >= motion.trapezoid_duration(ang, v, a) \
            else (ang, v)
        q_ref = arm.target_q.copy()
        n = max(1, int(np.ceil(T / STEP)))
        for k in range(1, n + 1):
            s = motion.trapezoid_position(k * STEP, d, va, a) / d if d > 0 else 1.0
            q_new = arm.kin.ik_pose(motion.interpolate_pose(p0, pose, s), q_ref)
            if q_new is None:
                ctl.runtime_error("movel: inverse kinematics failed (target out of reach or singular)")
                return
            q_ref = q_new
            arm.track(q_ref)
            yield
            if not arm.playing:
                return
        for _ in range(200):                 # settle on the target, as movel ends at rest
            if np.max(np.abs(arm.q - q_ref)) < 1e-5 and arm.at_rest(1e-4):
                break
            arm.track(q_ref)
            yield

    def stop_motion(self, decel: float, linear: bool):
        """stopl(a) (tool m/s^2) or stopj(a) (rad/s^2): decelerate to rest, blocking."""
        arm = self.ctl.arm
        if linear:
            v_lin = float(np.linalg.norm(arm.sense(noisy=False).tcp_speed[:3]))
            a_joint = motion.joint_decel_for_tool_decel(arm.dq, v_lin, decel)
        else:
            a_joint = decel
        arm.stop(a_joint)
        for _ in range(5000):
            if arm.at_rest():
                break
            yield

    def speed_joints(self, qd_target_fn, a: float, t: float):
        """speedj/speedl: ramp the joint velocity toward a target, integrate a tracked reference."""
        arm = self.ctl.arm
        q_ref = arm.q.copy()
        dq_ref = arm.dq.copy()
        n = int(round(t / STEP)) if t > 0 else None
        k = 0
        while n is None or k < n:
            dq_ref = motion.ramp_toward(dq_ref, qd_target_fn(q_ref), a, STEP)
            q_ref = q_ref + dq_ref * STEP
            arm.track(q_ref)
            yield
            k += 1


class IdleProgram(Program):
    """A PolyScope program (.urp) played from the dashboard: not simulated, it runs until stopped."""

    def __init__(self, name: str):
        super().__init__(f"def {name}():\nend\n")

    def main(self):
        while True:
            yield


class GenericProgram(Program):
    """A user program: statements in order; moves, stops, sleep and sync take controller cycles."""

    def main(self):
        ctl = self.ctl
        for raw in self.text.splitlines()[1:]:
            stmt = raw.strip()
            if not stmt or stmt.startswith("#") or stmt == "end":
                continue
            m = re.match(r"write_output_(integer|float)_register\((.+),(.+)\)$", stmt)
            if m:
                idx, val = _eval_num(m.group(2)), _eval_num(m.group(3))
                if idx is not None and val is not None:
                    if m.group(1) == "integer":
                        ctl.out_int[int(idx)] = int(val)
                    else:
                        ctl.out_double[int(idx)] = float(val)
                continue
            mv = parse_move(stmt)
            if mv is not None:
                yield from self._move(mv)
                continue
            m = re.match(r"(stopl|stopj|sleep)\((" + _NUM + r")", stmt)
            if m:
                x = float(m.group(2))
                yield from (self.wait(x) if m.group(1) == "sleep" else self.stop_motion(x, m.group(1) == "stopl"))
                continue
            if stmt == "sync()":
                yield
            elif stmt.startswith("textmsg("):
                ctl.log_event(f"textmsg {stmt[8:-1]}")
            else:
                ctl.log_event(f"not simulated: {stmt[:80]}")
        yield

    def _move(self, mv):
        kind, is_pose, vals, kw = mv
        a, v = kw.get("a", 1.4 if kind == "movej" else 1.2), kw.get("v", 1.05 if kind == "movej" else 0.25)
        arm = self.ctl.arm
        if kind == "movej":
            q = vals if not is_pose else arm.kin.ik_pose(np.asarray(vals), arm.q)
            if q is None:
                self.ctl.runtime_error("movej: inverse kinematics failed")
                return
            yield from self.movej(q, a, v)
        else:
            pose = vals if is_pose else arm.kin.fk_pose(np.asarray(vals))
            yield from self.movel(pose, a, v)


def _eval_num(expr: str):
    """A number from a tiny arithmetic expression (ur_rtde writes ``0 +24``)."""
    try:
        node = ast.parse(expr.strip(), mode="eval").body
    except SyntaxError:
        return None

    def ev(n):
        if isinstance(n, ast.Constant) and isinstance(n.value, (int, float)):
            return n.value
        if isinstance(n, ast.UnaryOp) and isinstance(n.op, ast.USub):
            return -ev(n.operand)
        if isinstance(n, ast.BinOp) and isinstance(n.op, (ast.Add, ast.Sub, ast.Mult)):
            lhs, rhs = ev(n.left), ev(n.right)
            return lhs + rhs if isinstance(n.op, ast.Add) else lhs - rhs if isinstance(n.op, ast.Sub) else lhs * rhs
        raise ValueError("unsupported")

    try:
        return ev(node)
    except (ValueError, TypeError):
        return None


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


# -- the port ------------------------------------------------------------------------------
class ScriptServer:
    """Accepts script clients; each connection's text is split into programs and statements."""

    def __init__(self, ctl, listener):
        self.ctl = ctl
        self.listener = listener
        self.conns: set[socket.socket] = set()
        self.lock = threading.Lock()
        listener.on_accept = self._accept

    def _accept(self, sock: socket.socket) -> None:
        with self.lock:
            self.conns.add(sock)
        threading.Thread(target=self._serve, args=(sock,), name="script-conn", daemon=True).start()

    def _serve(self, sock: socket.socket) -> None:
        buf = ""
        try:
            while True:
                data = sock.recv(65536)
                if not data:
                    break
                buf += data.decode("utf-8", "replace")
                items, buf = split_programs(buf)
                for kind, text in items:
                    self._run(kind, text)
        except OSError:
            pass
        finally:
            with self.lock:
                self.conns.discard(sock)
            sock.close()

    def _run(self, kind: str, text: str) -> None:
        ctl = self.ctl
        if kind == "program":
            ctl.submit_program(make_program(text))
            return
        mv = parse_move(text)
        m = re.match(r"(stopl|stopj)\((" + _NUM + r")", text)
        if m or mv is not None:
            # A secondary statement that moves the arm: run it as a one-line program.
            ctl.submit_program(make_program(f"def statement():\n  {text}\nend\n"), "statement")
        elif text.startswith("protective_stop"):
            ctl.protective_stop("protective_stop() sent to the script port")
        elif text.startswith("textmsg"):
            ctl.log_event(f"textmsg {text[8:-1]}")
        else:
            ctl.log_event(f"script port statement not simulated: {text[:80]}")

    def drop_all(self) -> int:
        with self.lock:
            conns = list(self.conns)
        for s in conns:
            try:
                s.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
        return len(conns)

