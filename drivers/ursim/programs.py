"""URScript programs as the simulated controller runs them: cooperative threads, one ``sync()``
(2 ms cycle) per ``yield``, and the motion primitives they block on.

``split_programs`` cuts a script-port stream into programs and statements; ``Program``
steps its threads each controller cycle; ``GenericProgram`` runs a small statement
subset (register writes, moves, stops, sleep, sync, textmsg) of user programs such as
ur_rtde's custom script functions; ``IdleProgram`` stands in for a .urp played from
the dashboard.
"""
from __future__ import annotations

import ast
import re

import numpy as np

from drivers.mock_robot import STEP
from drivers.ursim import motion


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


