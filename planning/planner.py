"""A* planner over the three placement stages, with re-planning (DESIGN §5).

Two searches on the paper's grids, chained automatically:

1. Stage I on (x, y, z, yaw) of the gripper in the tray frame, from the start
   pose until the tip touches the target (the goal is the touch pose itself).
2. Stages II and III as one graph: stage II nodes (phi(0), k, L~) with the tip
   pinned, its last layer phi(0) = 0 (right) / pi (left) is stage III's l = 0,
   stage III nodes (l, k, L~) until the fingers are ``job.clearance`` (+ a
   tolerance) above the tray. Stage II starts from the straight strip: every L~
   at the smallest grid k, since the straight strip is the k -> 0 limit of all.
   When no node reaches that band (``goal_expansions`` spent: e.g. the minimum
   bend radius forbids the tight bend it needs) the plan ends at the most-rolled
   node found and ``meta["goal"]`` / ``meta["end"]`` say how high and why.

Weighted A* (binary heap, hashed integer grid keys), validity checked for all new
neighbours of an expansion in one vectorised batch (per-k tables). The exact IK
runs lazily on the final, smoothed and resampled path; a node that fails it is
blocked in the grid and the search repeats. Every returned node passed every
constraint on the closed-form shape.

Re-planning keeps, per tip position, the evaluated grid, the paths found (a new
search ends as soon as it reaches one and follows it), their smoothed parts,
closed-form nodes and local detours, and the band-less end level: only the IK
and the exact per-node checks are redone for every plan.
"""
from __future__ import annotations

import dataclasses
import heapq
import itertools
import math
import time
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from planning import constraints as C
from planning import fasteval
from planning import stages as S
from planning.frames import CellGeometry
from planning.job import Job
from planning.plan import ObservedState, Plan
from planning.stability import K_MAX, K_STEP


class _EdgeBlocked(Exception):
    """An edge of the found path failed its dense check; it is now blocked."""


class PlanningError(RuntimeError):
    """No plan: ``reason`` names the blocking constraint, ``where`` the stage and coordinates."""

    def __init__(self, reason: str, where: str = ""):
        super().__init__(f"{reason}" + (f" (at {where})" if where else ""))
        self.reason = reason
        self.where = where


@dataclass(frozen=True)
class PlannerSettings:
    """Grid (the paper's resolutions, relative to the strip length L) and search knobs."""

    dxyz: float = 0.01            # x L
    dyaw: float = math.radians(2.0)
    dphi: float = math.radians(2.0)
    dLt: float = 0.02             # x L
    dk: float = K_STEP
    dl: float = 0.05              # x L
    Lt_max: float = 8.0           # x L: longest period searched
    k_moves: int = 4              # neighbour reach in k cells per step (2 asin k moves 0.57 deg per cell
                                  # at small k, the tip angle 2 deg per step)
    Lt_moves: int = 2             # ... and in L~ cells
    weight: float = 8.0           # weighted A*: f = g + weight h (greedy: ~100 expansions per plan)
    eta: float = 0.5              # cost of tip rotation / rolled length vs gripper motion
    r_rot: float = 0.05           # m per rad of gripper rotation in the cost
    goal_tol: float = 0.01        # x L above job.clearance where stage III may stop
    goal_relaxed: float = 0.02    # m: if the band is unreachable, end this close above the clearance
    max_expansions: int = 20000
    goal_expansions: int = 200    # stage II/III: a plan to the band takes ~100; past this the band is out
                                  # of reach (e.g. the bend radius forbids it) and the relaxed end is used
    # s per search, or None. The searches are bounded by their expansion budgets above, so the same
    # job gives the same plan on any machine and under any load (a campaign's rows must not depend
    # on its worker count); a wall-clock cap makes the plan depend on the host's speed, and a search
    # it cuts is recorded in plan.meta.search.cut_by_time.
    time_limit: float | None = None
    repair_rounds: int = 5        # lazy IK: re-searches after blocking unreachable nodes
    edge_rounds: int = 40         # lazy edges: re-searches after blocking an edge that fails between nodes
    # Check the midpoint of every multi-cell move while searching (one more batch per expansion).
    # Off: only the found path's edges are checked (densely, with local detours and re-searches);
    # the same ends on the bundled jobs and the sweep in ~2/3 of the time (bench/planning.py).
    eager_edges: bool = False
    # A re-search after a lazy edge repair repeats the search before it up to the first expansion
    # that the new block changes (same starts, costs, goal level, budget and blocked nodes): that
    # prefix is replayed from the previous search's record of pushes instead of recomputed (the
    # goal test still runs on every expansion). The same plan either way (tests/test_elastica.py);
    # off: every search from scratch (bench/planning.py's baseline).
    search_replay: bool = True
    # A search from many starts (stage II from the straight strip: every L~) expands a run of them
    # in their order, each needing its own few neighbours: when it reaches a start, the neighbours
    # of the next prefetch_starts starts are evaluated with its own in one batch (the codes are a
    # function of the key alone, so the plan is the same; meta.search.evaluated still counts a key
    # when the search first asks for it). 0: none.
    prefetch_starts: int = 32
    # Stage III to the end (issue 13 item 3). The valid stage III set splits in two: tall arcs (the
    # suspended part spans most of a half period of L~, the strip curls up and back into the
    # fingers: high contact force, ~EI / L~^2, and the fingers stay high) and low arcs (suspended
    # < ~0.35 L~: the fingers can ride at the clearance the whole way, the force is 10-100x lower,
    # the strip leaves the fingers at a lower tilt). Stage II joins both up to ~60 deg of tip roll.
    # With low_arc > 0 the search prefers arcs whose suspended length is below low_arc L~ (a
    # heuristic penalty of low_arc_weight L_f per unit of the excess ratio) and stage III may
    # shorten L~ by the far moves below in one l step (the low arcs' L~ shrinks ~10x over the
    # roll); when that finds no better end the plain search's plan is kept (Planner._plan_anchored).
    low_arc: float = 0.4
    low_arc_weight: float = 1.0
    low_arc_Lt_moves: tuple = (-6, -8, -11, -16, -22, -32, -45)
    low_arc_expansions: int = 600
    # Past the grid: stage III goes on in l steps of finish_dl x L (a fraction of the grid's
    # 0.05 L), each to the valid (k, L~) with the fingers in the goal band nearest the previous
    # one and a densely valid straight edge to it, until none is left: the plan ends as far
    # rolled as the constraints allow, not at the last grid level. 0 switches it off.
    finish_dl: float = 0.01
    finish_max: int = 12
    # Stage II/III grid nodes and the smoothing's dense checks evaluated by fasteval.codes23 (one
    # pass from (phi(0) or l, k, L~) to codes; the same values bit for bit as stages.stage2/3 +
    # constraints.batch_codes, tests/test_elastica.py). Off: the reference path (bench/planning.py's
    # baseline, the plan-JSON equivalence test).
    fast_eval: bool = True
    # A curled strip (cell/curl.py measures the curl at LOAD) hangs with its tip off where the
    # straight strip's would be: touch_offset = (dx, dz), m, along the plane's x and up. The
    # transport aims at the job's target as for a straight strip (the cell moves the target by
    # -dx, cell/curl.touch_shifted, so that the curled tip lands on the true one); the plan pins
    # the tip where the curled tip then touches down, dx further, goes dz deeper at the touch (the
    # curl shortens the hanging strip), and over the first touch_return of tip roll brings the
    # gripper onto the straight-strip poses about that tip. Pinning the tip at the target instead
    # (where the curled tip is not) made the low arcs' soft stage II drag an agreeing curl 1.6-17 mm
    # over the tray (rod; 0.13-0.15 mm with this, the straight strip's figure). From stage I only.
    touch_offset: tuple = (0.0, 0.0)
    touch_return: float = math.radians(5.0)
    # Which model plans stages II/III: "auto" hands a strip past heavy.GRAVITY_FREE_MAX_LOAD_RATIO
    # to the heavy elastica (planning/heavy_plan.py); "gravity-free" keeps the closed form at any
    # load ratio (the baseline a soft-food campaign compares against, bench/campaign.py --planner).
    gravity_model: str = "auto"
    out_step: float = 0.005       # m: gripper travel between output nodes
    out_rot: float = math.radians(3.0)
    # m: the transport runs this much higher and ends above the first stage II node, from which
    # the gripper comes straight down onto it. The cell plans with the hanging length less LOAD's
    # press margin (the true strip is that much longer) and sets this to the margin plus 1 mm, so
    # the true strip touches only on that last descent, with the gripper already at the first
    # node's small tilt: pressed straight down with the gripper vertical it would buckle to either
    # side (bench/plan_follow.py: 32/50 placed with the vertical press, 49/50 with this).
    touch_lift: float = 0.0
    v_transport: float = 0.08     # m/s planned gripper speed in stage I
    v_place: float = 0.03         # m/s in stages II/III
    w_max: float = 0.5            # rad/s gripper rotation
    qd_frac: float = 0.25         # fraction of the joint speed limits the timing may use
    tol: C.Tolerances = field(default_factory=C.Tolerances)


def _describe(stage: int, cfg) -> str:
    if stage == 1:
        x, y, z, yaw = cfg
        return f"stage I, gripper ({x:.3f}, {y:.3f}, {z:.3f}) m yaw {math.degrees(yaw):.1f} deg (tray frame)"
    a, k, Lt = cfg
    if stage == 2:
        return f"stage II, phi(0) = {math.degrees(a):.1f} deg, k = {k:.3f}, L~ = {Lt:.4f} m"
    return f"stage III, l = {a:.4f} m, k = {k:.3f}, L~ = {Lt:.4f} m"


class _Search:
    """Weighted A* over integer keys; subclasses define the space."""

    def __init__(self, planner: Planner):
        self.p = planner
        self.info: dict = {}         # key -> (code, gripper x, y, phi, finger height)
        self.blocked: set = set()
        self.blocked_edges: set = set()
        self.edge_ok: dict = {}      # multi-cell move -> its midpoint is valid
        self.evaluated = 0
        self.expansions = 0

    def block(self, keys) -> None:
        """Mark keys unusable (lazy IK failures); already-evaluated ones are updated."""
        for k in keys:
            self.blocked.add(k)
            if k in self.info:
                self.info[k] = (C.REACH,) + self.info[k][1:]

    # space interface
    def edge_filter(self, key, nbrs: list) -> list:
        return nbrs

    def neighbours(self, key) -> list: ...
    def configs(self, keys) -> S.Batch: ...
    def step_cost(self, a, ia, keys, ib) -> np.ndarray: ...
    def heuristic(self, keys, ib) -> np.ndarray: ...
    def is_goal(self, key, i) -> bool: ...

    def evaluate(self, keys: list, prefetch: list = ()) -> None:
        spec = self.__dict__.setdefault("_prefetched", set())
        if spec:
            asked = [k for k in keys if k in spec]
            spec.difference_update(asked)
            # (one dropped from info since, a blocked key at a new plan, is counted below as new)
            self.evaluated += sum(1 for k in asked if k in self.info)
        new = [k for k in keys if k not in self.info]
        self.evaluated += len(new)
        extra = []
        if prefetch:
            asked_now = set(new)
            extra = [k for k in dict.fromkeys(prefetch) if k not in self.info and k not in asked_now]
        if not new and not extra:
            return
        codes, fh, g = self.codes(new + extra)
        blocked = self.blocked
        for k, c, x, y, ph, f in zip(new + extra, codes.tolist(), g[:, 0].tolist(), g[:, 1].tolist(),
                                     g[:, 2].tolist(), fh.tolist()):
            self.info[k] = (C.REACH if k in blocked else c, x, y, ph, f)
        spec.update(extra)

    def codes(self, keys: list):
        """(codes, finger heights, gripper poses (N, 3)) of the keys' configurations."""
        b = self.configs(keys)
        codes, fh = C.batch_codes(self.p.setup, b, self.p.settings.tol, self.p.tcp_offset, with_fingers=True)
        return codes, fh, b.gripper

    def _replay_log(self, starts, start_g, budget):
        """(record of the previous search, keys whose expansion differs now) when this search must
        repeat it up to some expansion (PlannerSettings.search_replay), else (None, None). A search
        is a function of its starts, their costs, the goal level, the budget, the blocked nodes
        (their codes) and the blocked edges; the goal test runs live. Only the edges blocked since
        change an expansion, and only that of their source key."""
        s = self.p.settings
        ident = (tuple(starts), tuple(start_g), getattr(self, "c_goal", None), budget, s.weight,
                 frozenset(self.blocked))
        prev = getattr(self, "_last_run", None)
        self._run_ident = ident
        if not s.search_replay or s.time_limit is not None or prev is None or prev[0] != ident \
                or not prev[1] <= self.blocked_edges:
            return None, None
        return prev[2], {a for a, _ in self.blocked_edges - prev[1]}

    def run(self, starts: list[tuple], start_g: list[float], budget: int | None = None) -> list:
        self.evaluate(starts)
        w = self.p.settings.weight
        prev, dirty = self._replay_log(starts, start_g, budget)
        log = []                      # per expansion: (key, its pushes (n, g, f, h)) for the next search
        self._last_run = (self._run_ident, frozenset(self.blocked_edges), log)
        heap = []
        g = {}
        parent = {}
        tie = itertools.count()
        best = None
        for key, g0 in zip(starts, start_g):
            if self.info[key][0] != C.OK or g.get(key, np.inf) <= g0:
                continue
            g[key] = g0
            parent[key] = None
            h = float(self.heuristic([key], [self.info[key]])[0])
            heapq.heappush(heap, (g0 + w * h, h, next(tie), key))
        if not heap:
            self.fail_where = starts[0] if starts else None
            return []
        closed = set()
        expansions = 0
        t_start = time.perf_counter()
        start_pos = {k: i for i, k in reversed(list(enumerate(starts)))} if len(starts) > 1 else {}
        pre_upto, last_j = 0, None
        while heap:
            _, h, _, key = heapq.heappop(heap)
            if key in closed:
                continue
            closed.add(key)
            if best is None or h < best[0]:
                best = (h, key)
            ik = self.info[key]
            if self.is_goal(key, ik):
                path = [key]
                while parent[path[-1]] is not None:
                    path.append(parent[path[-1]])
                self.expansions = expansions
                return path[::-1]
            expansions += 1
            if expansions > (budget or self.p.settings.max_expansions):
                break
            limit = self.p.settings.time_limit
            if limit is not None and expansions % 64 == 0 and time.perf_counter() - t_start > limit:
                self.cut_by_time = True
                break
            if prev is not None:
                # the same state as the previous search at this expansion: its pushes, unless an
                # edge blocked since leaves this key (from here on the search is new)
                e = prev[expansions - 1] if expansions <= len(prev) else None
                if e is not None and e[0] == key and key not in dirty:
                    for n, gn, f, hn in e[1]:
                        g[n] = gn
                        parent[n] = key
                        heapq.heappush(heap, (f, hn, next(tie), n))
                    log.append(e)
                    continue
                prev = None
            pushes = []               # logged once complete (an exception leaves no partial entry)
            be = self.blocked_edges
            nb = [n for n in self.neighbours(key) if n not in closed and (not be or (key, n) not in be)]
            # only in a run of starts taken in order (the straight strip's L~): a re-plan's few
            # snapped starts are left to the search, which mostly goes on from the first
            j = start_pos.get(key)
            streak, last_j = j is not None and j - 1 == last_j, j
            if streak and j >= pre_upto and self.p.settings.prefetch_starts > 0:
                pre_upto = j + 1 + self.p.settings.prefetch_starts
                self.evaluate(nb, [n for k in starts[j + 1:pre_upto] for n in self.neighbours(k)])
            else:
                self.evaluate(nb)
            info = self.info
            nb = [n for n in nb if info[n][0] == C.OK]
            if nb and self.p.settings.eager_edges:
                nb = self.edge_filter(key, nb)
            if not nb:
                log.append((key, pushes))
                continue
            ib = [info[n] for n in nb]
            cost = self.step_cost(key, ik, nb, ib).tolist()
            hh = self.heuristic(nb, ib)
            gk = g[key]
            for n, c, hn in zip(nb, cost, hh):
                gn = gk + float(c)
                if gn < g.get(n, np.inf):
                    g[n] = gn
                    parent[n] = key
                    hn = float(hn)
                    f = gn + w * hn
                    heapq.heappush(heap, (f, hn, next(tie), n))
                    pushes.append((n, gn, f, hn))
            log.append((key, pushes))
        self.expansions = expansions
        self.fail_where = best[1] if best else None
        self.closed, self.parent = closed, parent
        return []

    def path_to(self, key) -> list:
        path = [key]
        while self.parent[path[-1]] is not None:
            path.append(self.parent[path[-1]])
        return path[::-1]

    def blocking(self, key) -> Counter:
        """Histogram of constraint codes among the neighbours of a key."""
        nb = self.neighbours(key)
        self.evaluate(nb)
        return Counter(C.CODES[self.info[n][0]] for n in nb if self.info[n][0] != C.OK)


class _Stage1(_Search):
    """Gripper (x, y, z, yaw) in the tray frame on a grid anchored at the start pose."""

    def __init__(self, planner, start: np.ndarray, goal: np.ndarray):
        super().__init__(planner)
        s = planner.settings
        L = planner.job.dlo.length
        self.start, self.goal = start, goal
        self.step = np.array([s.dxyz * L] * 3 + [s.dyaw])
        self.r_yaw = max(0.5 * planner.job.dlo.width, 0.03)
        off = np.array(list(itertools.product((-1, 0, 1), repeat=4)))
        self.off = off[np.any(off != 0, axis=1)]
        self.goal_cells = (goal - start) / self.step
        self.goal_key = ("goal",)

    def pose(self, key) -> np.ndarray:
        if key == self.goal_key:
            return self.goal
        return self.start + np.asarray(key, dtype=float) * self.step

    def configs(self, keys) -> S.Batch:
        return S.stage1(self.p.setup, self.poses(keys))

    def poses(self, keys) -> np.ndarray:
        if self.goal_key not in keys:
            return self.start + np.asarray(keys, dtype=float) * self.step
        return np.array([self.pose(k) for k in keys])

    def neighbours(self, key) -> list:
        if key == self.goal_key:
            return []
        a = np.asarray(key) + self.off
        out = list(map(tuple, a.tolist()))
        if np.all(np.abs(np.asarray(key) - self.goal_cells) <= 1.0 + 1e-9):
            out.append(self.goal_key)
        return out

    def _metric(self, d: np.ndarray) -> np.ndarray:
        return np.sqrt((d[..., :3] ** 2).sum(-1) + (self.r_yaw * d[..., 3]) ** 2)

    def step_cost(self, a, ia, keys, ib) -> np.ndarray:
        return self._metric(self.poses(keys) - self.pose(a)) + 1e-5

    def heuristic(self, keys, ib) -> np.ndarray:
        return self._metric(self.poses(keys) - self.goal)

    def is_goal(self, key, i) -> bool:
        return key == self.goal_key


class _Stage23(_Search):
    """Stages II and III: keys (stage, i, ik, iL); i = phi(0) cell (II) or l cell (III)."""

    def __init__(self, planner):
        super().__init__(planner)
        s, st = planner.settings, planner.setup
        L = planner.job.dlo.length
        self.n_phi = int(round((math.pi / 2) / s.dphi))
        self.dphi = (math.pi / 2) / self.n_phi
        self.dLt = s.dLt * L
        self.dl = s.dl * L
        self.n_L = int(round(s.Lt_max * L / self.dLt))
        self.n_k = int(round(K_MAX / s.dk))
        self.n_l = int(math.floor((st.L_f - 1e-9) / self.dl))
        km, lm = s.k_moves, s.Lt_moves
        off = np.array(list(itertools.product((0, 1), range(-km, km + 1), range(-lm, lm + 1))))
        self.off = {2: off[np.any(off != 0, axis=1)]}
        # Stage III: the suspended arc shortens by dl per l step, so L~ must be able to follow
        # (about dl / (c_PC dLt) cells per step) in one move.
        lm3 = max(lm, int(math.ceil(s.dl / (0.9 * s.dLt))) + 1)
        off3 = np.array(list(itertools.product((0, 1), range(-km, km + 1), range(-lm3, lm + 1))))
        self.off[3] = off3[np.any(off3 != 0, axis=1)]
        self.low_arc = s.low_arc
        if self.low_arc > 0.0:
            far = np.array(list(itertools.product((1,), range(-km, km + 1), s.low_arc_Lt_moves)))
            self.off[3] = np.concatenate([self.off[3], far])
        self.c_goal = planner.job.clearance + s.goal_tol * L
        self.eta = s.eta
        self.known: dict = {}        # key -> (a path this search returned, index): re-plans splice onto it

    def phi0(self, i):
        return math.pi / 2 - self.p.setup.sign * np.asarray(i, dtype=float) * self.dphi

    def cfg(self, key) -> tuple:
        st, i, ik, iL = key
        a = float(self.phi0(i)) if st == 2 else i * self.dl
        return st, a, ik * self.p.settings.dk, iL * self.dLt

    def configs(self, keys) -> S.Batch:
        arr = np.asarray(keys, dtype=float)
        if np.all(arr[:, 0] == arr[0, 0]):
            return self._batch(arr)
        # mixed batch (the stage II -> III link): evaluate per stage, splice back in key order
        order = np.argsort(arr[:, 0], kind="stable")
        parts = [self._batch(arr[order][arr[order][:, 0] == st]) for st in (2, 3) if np.any(arr[:, 0] == st)]
        b = _concat(parts)
        inv = np.empty_like(order)
        inv[order] = np.arange(len(order))
        return _take(b, inv)

    def codes(self, keys: list):
        if not self.p.settings.fast_eval:
            return super().codes(keys)
        arr = np.asarray(keys, dtype=float)
        parts = []
        for st in (2, 3):
            idx = np.flatnonzero(arr[:, 0] == st)
            if len(idx):
                sub = arr[idx]
                a = self.phi0(sub[:, 1]) if st == 2 else sub[:, 1] * self.dl
                parts.append((idx, fasteval.codes23(self.p.setup, st, a, sub[:, 2] * self.p.settings.dk,
                                                    sub[:, 3] * self.dLt, self.p.settings.tol, self.p.tcp_offset)))
        if len(parts) == 1:
            return parts[0][1]
        code, fh, g = np.empty(len(arr), dtype=np.int8), np.empty(len(arr)), np.empty((len(arr), 3))
        for idx, (c, f, gg) in parts:
            code[idx], fh[idx], g[idx] = c, f, gg
        return code, fh, g

    def _batch(self, arr) -> S.Batch:
        k = arr[:, 2] * self.p.settings.dk
        Lt = arr[:, 3] * self.dLt
        if arr[0, 0] == 2:
            return S.stage2(self.p.setup, self.phi0(arr[:, 1]), k, Lt)
        return S.stage3(self.p.setup, arr[:, 1] * self.dl, k, Lt)

    def neighbours(self, key) -> list:
        # a key's neighbours are fixed for the search: kept, since the re-searches after a lazy
        # repair and the goal test ask for the same keys again (callers never modify the list)
        memo = self.__dict__.setdefault("_nbr_memo", {})
        hit = memo.get(key)
        if hit is None:
            hit = memo[key] = self._neighbours(key)
        return hit

    def _neighbours(self, key) -> list:
        st, i, ik, iL = key
        a = np.array([i, ik, iL]) + self.off[st]
        lim = self.n_phi if st == 2 else self.n_l
        m = (a[:, 0] <= lim) & (a[:, 1] >= 1) & (a[:, 1] <= self.n_k) & (a[:, 2] >= 1) & (a[:, 2] <= self.n_L)
        a = a[m]
        out = list(zip([st] * len(a), *a.T.tolist()))
        if st == 2 and i == self.n_phi:
            out.append((3, 0, ik, iL))
        return out

    def edge_filter(self, key, nbrs: list) -> list:
        """Drop multi-cell moves whose midpoint configuration is invalid (the lazy edge check
        on the final path catches the rest)."""
        kb = np.asarray([n for n in nbrs if n[0] == key[0]])
        if len(kb) == 0:
            return nbrs
        far = np.max(np.abs(kb[:, 1:] - np.asarray(key[1:])), axis=1) >= 2
        if not far.any():
            return nbrs
        todo = [tuple(n) for n in kb[far].tolist() if (key, tuple(n)) not in self.edge_ok]
        if todo:
            mid = 0.5 * (np.asarray(todo, dtype=float) + np.asarray(key, dtype=float))
            codes = C.batch_codes(self.p.setup, self._batch(mid), self.p.settings.tol, self.p.tcp_offset)
            for n, c in zip(todo, codes):
                self.edge_ok[(key, n)] = c == C.OK
        return [n for n in nbrs if self.edge_ok.get((key, n), True)]

    def step_cost(self, a, ia, keys, ib) -> np.ndarray:
        s = self.p.settings
        gb = np.array([x[1:4] for x in ib])
        dg = np.hypot(gb[:, 0] - ia[1], gb[:, 1] - ia[2])
        dr = np.abs(np.remainder(gb[:, 2] - ia[3] + np.pi, 2 * np.pi) - np.pi)
        # the cell-index term per key in Python (an integer times a float, as numpy computes it)
        eta, st_i, st_l = self.eta, self.dphi * self.p.setup.L_f, self.dl
        di = [eta * (abs(k[1] - a[1]) * (st_i if k[0] == 2 else st_l)) if k[0] == a[0] else eta * 0.0 for k in keys]
        return dg + s.r_rot * dr + np.array(di) + 1e-5

    def heuristic(self, keys, ib) -> list:
        # per key in Python floats: the numpy expression's IEEE operations in the same order
        # (a few dozen keys per call, where building the arrays cost more than the arithmetic)
        a_rot, a_roll, L_f, cg = self.dphi, self.eta * self.dl, self.p.setup.L_f, self.c_goal
        out = []
        for k, x in zip(keys, ib):
            down = max(x[4] - cg, 0.0)
            if k[0] == 2:
                out.append((self.n_phi - k[1]) * a_rot * L_f * self.eta + a_roll * self.n_l + down)
            else:
                out.append(0.0 + a_roll * (self.n_l - k[1]) + down)
        if self.low_arc > 0.0:      # prefer the low arcs (PlannerSettings.low_arc)
            w, dl, dLt = self.p.settings.low_arc_weight * L_f, self.dl, self.dLt
            for j, k in enumerate(keys):
                susp = L_f - (k[1] * dl if k[0] == 3 else 0.0)
                out[j] += w * max(susp / (k[3] * dLt) - self.low_arc, 0.0)
        return out

    def remember(self, path: list) -> None:
        """Keep a returned path: a later search that reaches any of its nodes continues along it."""
        path = tuple(path)
        for i, key in enumerate(path):
            self.known[key] = (path, i)     # the latest path wins (older ones may hold blocked nodes)

    def known_suffix(self, key):
        """The rest of a remembered path from ``key`` to its goal, unless a lazy repair has since
        blocked one of its nodes or edges."""
        hit = self.known.get(key)
        if hit is None:
            return None
        suf = hit[0][hit[1]:]
        if any(k in self.blocked for k in suf) or any(e in self.blocked_edges for e in itertools.pairwise(suf)):
            return None
        return suf

    def is_goal(self, key, i) -> bool:
        """Stage III with the fingers in the goal band above the tray and no valid node further
        rolled: the strip lies flat up to where the fingers allow, release takes over. A node of
        a path found before counts too (its suffix reaches such a node: re-plans stay short)."""
        if key in self.known and self.known_suffix(key) is not None:
            return True
        if key[0] != 3 or i[4] > self.c_goal:
            return False
        relaxed = getattr(self, "relaxed", None)
        if relaxed is not None and key[1] >= relaxed[0] and i[4] <= relaxed[1]:
            return True        # as rolled and as low as the band-less end an earlier plan found
        nb = [n for n in self.neighbours(key) if n[1] > key[1]]
        self.evaluate(nb)
        return not any(self.info[n][0] == C.OK for n in nb)

    def nearest_key(self, stage: int, a: float, k: float, Lt: float) -> tuple:
        if stage == 2:
            i = int(round((math.pi / 2 - a) * self.p.setup.sign / self.dphi))
        else:
            i = int(round(a / self.dl))
        return (stage, i, int(round(k / self.p.settings.dk)), int(round(Lt / self.dLt)))


def _concat(bs: list[S.Batch]) -> S.Batch:
    cat = np.concatenate
    return S.Batch(stage=bs[0].stage, k=cat([b.k for b in bs]), Lt=cat([b.Lt for b in bs]),
                   l=cat([b.l for b in bs]), phi0=cat([b.phi0 for b in bs]), shape=cat([b.shape for b in bs]),
                   psi=cat([b.psi for b in bs]), suspended=cat([b.suspended for b in bs]),
                   frame=cat([b.frame for b in bs]), s0=cat([b.s0 for b in bs]))


def _take(b: S.Batch, idx) -> S.Batch:
    return S.Batch(stage=b.stage, k=b.k[idx], Lt=b.Lt[idx], l=b.l[idx], phi0=b.phi0[idx], shape=b.shape[idx],
                   psi=b.psi[idx], suspended=b.suspended[idx], frame=b.frame[idx], s0=b.s0[idx])


class Planner:
    """Plans a job: ``plan()`` from the job's start, ``replan(observed)`` from any observed state."""

    def __init__(self, job: Job, geometry: CellGeometry | None = None, kin=None,
                 settings: PlannerSettings | None = None):
        self.job = job
        self.geometry = geometry or CellGeometry()
        self.settings = settings or PlannerSettings()
        if kin is None:
            from planning.ur5e import UR5e, flange_T_tcp_for
            kin = UR5e(flange_T_tcp_for(self.geometry.gripper))
        self.kin = kin
        self.tcp_offset = float(np.asarray(getattr(kin, "flange_T_tcp", np.eye(4)))[2, 3])
        self.setup = S.Setup(job, self.geometry)

    # ------------------------------------------------------------------ public
    def plan(self) -> Plan:
        s = self.job.start
        obs = ObservedState(stage=1, gripper=(s.x, s.y, s.z, s.yaw))
        if self.settings.low_arc <= 0.0:
            return self._plan_anchored(obs, replan=False)
        return self._plan_low_arc(obs)

    def _plan_low_arc(self, obs: ObservedState) -> Plan:
        """Plan preferring the low stage III arcs (PlannerSettings.low_arc); when that plan does
        not end in the goal band, plan once more without the preference and keep the better end
        (in the band first, then the most laid, then the lower fingers). Re-plans go on with the
        strategy kept."""
        low, err = None, None
        try:
            low = self._plan_anchored(obs, replan=False)
        except PlanningError as e:
            err = e
        if low is not None and low.meta["end"]["goal_reached"]:
            low.meta["stage3_strategy"] = "low arc"
            return low
        kept = (self.settings, getattr(self, "_s23_cache", None), getattr(self, "_last_nodes", None))
        self.settings = dataclasses.replace(self.settings, low_arc=0.0)
        self._s23_cache = None
        try:
            plain = self._plan_anchored(obs, replan=False)
        except PlanningError:
            if low is None:
                raise
            plain = None

        def rank(p):
            e = p.meta["end"]
            return (e["goal_reached"], round(e["laid_length_m"], 6), -e["finger_height_m"])
        if plain is None or (low is not None and rank(low) > rank(plain)):
            self.settings, self._s23_cache, self._last_nodes = kept
            low.meta["stage3_strategy"] = "low arc"
            return low
        plain.meta["stage3_strategy"] = ("tall arc (the low-arc search " +
                                         (f"failed: {err})" if low is None else "ended lower in rank)"))
        return plain

    def replan(self, observed: ObservedState) -> Plan:
        return self._plan_anchored(observed, replan=True)

    def _plan_anchored(self, obs: ObservedState, replan: bool) -> Plan:
        """Plan with the hand-over's wider friction margin (Tolerances.handover_friction_margin);
        on a tray too slippery for it (the cone at atan(mu) leaves no room for 5 + 15 deg), once
        more with the plain margin, and say so: a plan that may slide ~1 mm at the hand-over beats
        no plan on a slippery tray, and re-plans keep the plain margin."""
        try:
            return self._plan_pressed(obs, replan)
        except PlanningError as e:
            tol = self.settings.tol
            if tol.handover_friction_margin <= 0.0 or "friction" not in str(e):
                raise
            self.settings = dataclasses.replace(
                self.settings, tol=dataclasses.replace(tol, handover_friction_margin=0.0))
            self._s23_cache = None
            plan = self._plan_pressed(obs, replan)
            plan.meta["handover_margin"] = (
                f"plain {math.degrees(tol.friction_margin):.0f} deg: the hand-over's "
                f"+{math.degrees(tol.handover_friction_margin):.0f} deg left no path on this tray ({e})")
            return plan

    def _plan_pressed(self, obs: ObservedState, replan: bool) -> Plan:
        """Plan with the straight-down press after the touch; when the grid has no such press
        for this strip, once more with the proportional anchoring (tolerances), and say so."""
        try:
            return self._plan(obs, replan)
        except PlanningError as e:
            tol = self.settings.tol
            if "anchoring" not in str(e) or obs.stage != 1 or tol.anchor_ramp_offset > 0.0:
                raise
            # from here on (re-plans too) this planner uses the proportional anchoring; the grid
            # cache holds codes evaluated under the strict one
            self.settings = dataclasses.replace(
                self.settings, tol=dataclasses.replace(tol, anchor_ramp_offset=tol.anchor_fallback_ramp))
            self._s23_cache = None
            plan = self._plan(obs, replan)
            plan.meta["touch"] = (f"proportional anchoring: no straight-down press after the touch ({e}); "
                                  f"the press grows over {tol.anchor_fallback_ramp * 1e3:.1f} mm of tip offset")
            return plan

    # ------------------------------------------------------------------ internals
    def _plan(self, obs: ObservedState, replan: bool) -> Plan:
        t0 = time.perf_counter()
        self.observed_code = None
        dx, dz = (float(v) for v in self.settings.touch_offset) if obs.stage == 1 else (0.0, 0.0)
        if obs.base is not None and obs.stage in (2, 3):
            self.setup = S.Setup(self.job, self.geometry, tip_x=float(obs.base[0]))
        elif dx:
            self.setup = S.Setup(self.job, self.geometry, tip_x=self.job.target.x + dx, touch_shift=dx)
        else:
            self.setup = S.Setup(self.job, self.geometry)
        self._check_footprint()
        from planning import heavy as _hv            # issue 17: no gravity-free plan for a soft strip
        if self.settings.gravity_model != "gravity-free" and _hv.gravity_free_refusal(self.job.dlo) is not None:
            from planning import heavy_plan            # its weight shapes the strip: the heavy elastica
            return heavy_plan.plan(self, obs, replan, t0)
        stats = {"expansions": {}, "evaluated": {}, "repairs": 0}
        q_start, pinned = self._ik_seed(obs, replan)
        s1 = _Stage1(self, np.asarray(obs.gripper, dtype=float), self.setup.touch_gripper_tray()) \
            if obs.stage == 1 else None
        s23 = self._stage23_for(self.setup.x_tip)
        s1_cache = None
        edge_rounds = 0
        round_ = 0
        fin_cap = None
        while round_ <= self.settings.repair_rounds and edge_rounds <= self.settings.edge_rounds:
            stats["repairs"] = round_ + edge_rounds
            try:
                nodes1, cfgs1 = [], []
                if s1 is not None:
                    if s1_cache is None:
                        s1_cache = self._smooth1(s1, self._search1(s1))
                        if self.settings.touch_lift > 0.0:
                            s1_cache = [(c[0], c[1], c[2] + self.settings.touch_lift, c[3]) for c in s1_cache]
                    cfgs1 = s1_cache
                raw23, first = self._search23(s23, obs)
                cfgs23 = self._smooth23(s23, raw23, first)
                fin = self._finish3(cfgs23[-1], fin_cap)
                fin_start = len(cfgs23)
                cfgs23 = cfgs23 + fin
            except _EdgeBlocked as e:
                last = (str(e), "a grid edge of the found path")
                stats.setdefault("repair_reasons", []).append("edge")
                edge_rounds += 1
                continue                      # an edge failed between grid nodes: search again
            Lt_link = next((c[3] for c in cfgs23 if c[0] == 2), cfgs23[0][3])
            if cfgs1:
                nodes1 = S.nodes_from_batch(self.setup, S.stage1(self.setup, np.array(cfgs1)), Lt_link)
            n23 = self._nodes23(cfgs23, s23)
            if cfgs1 and self.settings.touch_lift > 0.0 and n23 and n23[0].stage == 2:
                nodes1 = nodes1 + [self._above(n23[0], self.settings.touch_lift)]
                cfgs1 = list(cfgs1) + [cfgs1[-1]]      # (the lazy IK repair indexes nodes by cfg)
            nodes = nodes1 + n23
            unchecked = set()
            if cfgs1 and (dx or dz):
                nodes, unchecked = self._touch_return(nodes, len(nodes1), dx, dz)
            bad = self._solve_ik(nodes, q_start, pinned, unchecked)
            if bad is None:
                break
            round_ += 1
            i, reason = bad
            last = (reason, _describe(nodes[i].stage, self._node_cfg(nodes[i])))
            stats.setdefault("repair_reasons", []).append(reason)
            if i - len(nodes1) >= fin_start:
                fin_cap = i - len(nodes1) - fin_start     # the finish stops before the node that failed
            elif nodes[i].stage == 1:
                cell = np.rint((np.asarray(cfgs1[i]) - s1.start) / s1.step).astype(int)
                s1.block(tuple(cell + d) for d in itertools.product((-1, 0, 1), repeat=4))
                s1_cache = None
            else:
                c = cfgs23[i - len(nodes1)]
                key = s23.nearest_key(c[0], c[1], c[2], c[3])
                s23.block((key[0], key[1] + a, key[2] + b, key[3] + e)
                          for a, b, e in itertools.product((-1, 0, 1), repeat=3))
        else:
            raise PlanningError(*last)
        for name, srch in (("I", s1), ("II+III", s23)):
            if srch is not None:
                stats["expansions"][name], stats["evaluated"][name] = srch.expansions, srch.evaluated
                if getattr(srch, "cut_by_time", False):
                    stats.setdefault("cut_by_time", []).append(name)
        self._assign_times(nodes)
        elapsed = time.perf_counter() - t0
        meta = {
            "planning_time_s": elapsed, "replan": replan, "from_stage": obs.stage,
            "nodes_per_stage": {str(st): sum(1 for n in nodes if n.stage == st) for st in (1, 2, 3)},
            "margins": self.margins(nodes), "search": stats,
            "grid": {"dxyz": self.settings.dxyz * self.job.dlo.length, "dyaw": self.settings.dyaw,
                     "dphi": self.settings.dphi, "dLt": self.settings.dLt * self.job.dlo.length,
                     "dk": self.settings.dk, "dl": self.settings.dl * self.job.dlo.length},
            "weight": self.settings.weight, "observed": getattr(self, "observed_code", None),
            "goal": getattr(self, "goal_note", ""),
            "end": self._end_meta(nodes),
            "stage_boundaries": _boundaries(nodes),
            "gravity": _hv.gravity_meta(self.job.dlo, planner=self.settings.gravity_model),
        }
        if dx or dz:
            meta["touch_return"] = {"offset_m": [dx, dz], "nodes": len(unchecked),
                                    "roll_rad": float(self.settings.touch_return)}
        self._last_nodes = nodes
        return Plan(job=self.job, nodes=nodes, direction=self.job.direction, meta=meta)

    def _end_meta(self, nodes: list) -> dict:
        """Where the plan leaves the strip: goal band reached or not, finger height, laid length."""
        last = nodes[-1]
        fh = float(C.finger_height(last.gripper, self.geometry.gripper, self.job.dlo.thickness, self.setup.h)[0])
        laid = float(last.l) if last.stage == 3 else 0.0
        out = {"goal_reached": bool(getattr(self, "goal_end", {}).get("reached", True)),
               "finger_height_m": fh, "laid_length_m": laid, "suspended_m": self.setup.L_f - laid,
               "laid_fraction": laid / self.setup.L_f,
               "min_bend_radius_m": self.settings.tol.bend_radius_factor * self.job.dlo.thickness}
        if "blocked_by" in getattr(self, "goal_end", {}):
            out["blocked_by"] = self.goal_end["blocked_by"]
        from planning import elastica
        forces = [float(elastica.force_magnitude(self.job.dlo.EI, n.k, n.Ltilde)) for n in nodes if n.stage != 1]
        # what the contact and the fingers take (the F/T sensor sees it too): the cell compares
        # it with its force monitor's limit before it moves
        out["max_contact_force_N"] = max(forces) if forces else 0.0
        out["contact_force_limit_N"] = float(self.job.dlo.contact_force_limit)
        # where the bound comes from: the food's crush pressure over the contact area, an explicit
        # max_contact_force, or (a strip with neither) the legacy rule from its own stiffness
        d = self.job.dlo
        out["contact_force_source"] = d.contact_force_source
        out["crush_force_N"] = d.crush_force
        if d.crush_force is not None:
            out["crush_pressure_Pa"] = float(d.crush_pressure)
            out["contact_area_m2"] = float(d.contact_area)
            out["crush_ratio"] = out["max_contact_force_N"] / d.crush_force   # > 1: presses harder than the food takes
        return out

    def _ik_seed(self, obs: ObservedState, replan: bool):
        """(seed, pinned): the measured joints (pinned: the path must start next to them, on that
        branch), else the last plan's joints at its node nearest the observed state (the first
        seed tried, so the arm stays on the branch it is executing), else HOME; unpinned seeds fall
        back to the closed-form branches."""
        if obs.q is not None:
            return np.asarray(obs.q, dtype=float), True
        last = getattr(self, "_last_nodes", None)
        if replan and last:
            same = [n for n in last if n.stage == obs.stage] or last
            if obs.stage == 1:
                g = np.asarray(obs.gripper, dtype=float)
                d = [float(np.linalg.norm(np.asarray(n.frame[:2]) + n.gripper[0] * np.array(
                    [math.cos(n.frame[3]), math.sin(n.frame[3])]) - g[:2])) for n in same]
            else:
                a = obs.phi0 if obs.stage == 2 else obs.l
                d = [abs((n.base[2] if n.stage == 2 else n.l) - a) + abs(n.k - obs.k) + abs(n.Ltilde - obs.Ltilde)
                     for n in same]
            # a guess (the observed strip need not match that node's gripper pose): seed, not pin
            return np.asarray(same[int(np.argmin(d))].q, dtype=float), False
        return np.asarray(self.kin.HOME_Q, dtype=float), False

    def _stage23_for(self, x_tip: float) -> _Stage23:
        """A stage II/III search whose evaluated grid is kept between plans with the same tip
        (re-plans reuse it; blocked nodes and edges from lazy repairs stay blocked)."""
        cached = getattr(self, "_s23_cache", None)
        if cached is not None and cached[0] == x_tip:
            s23 = cached[1]
            # geometry stays valid; lazy-repair blocks belonged to that plan's arm branch
            for k in s23.blocked:
                s23.info.pop(k, None)
            s23.blocked.clear()
            s23.blocked_edges.clear()
            return s23
        s23 = _Stage23(self)
        self._s23_cache = (x_tip, s23)
        return s23

    def _check_footprint(self) -> None:
        p, st = self.job.plane, self.setup
        ex = np.array([math.cos(p.yaw), math.sin(p.yaw)])
        x0 = np.array([p.x, p.y]) + st.x_tip * ex
        pts = np.array([x0, x0 + st.sign * st.L_f * ex])
        r = C.tray_footprint(pts, self.geometry.tray_size)
        if r:
            raise PlanningError(r, f"the laid strip from x = {st.x_tip:.3f} m along the plane")

    def _node_cfg(self, n):
        if n.stage == 1:
            return (n.frame[0], n.frame[1], n.frame[2], n.frame[3])
        return (n.base[2] if n.stage == 2 else n.l, n.k, n.Ltilde)

    # --- stage I
    def _search1(self, srch: _Stage1) -> list:
        start_key = (0, 0, 0, 0)
        srch.evaluate([start_key, srch.goal_key])
        for key, what in ((start_key, ""), (srch.goal_key, "the touch pose, ")):
            code = srch.info[key][0]
            if code != C.OK:
                pose = srch.pose(key)
                raise PlanningError(self._reason(S.stage1(self.setup, pose[None]), code, 0),
                                    what + _describe(1, pose))
        path = srch.run([start_key], [0.0])
        if not path:
            self._fail(srch, 1, srch.pose)
        return path

    def _smooth1(self, srch: _Stage1, keys: list) -> list:
        scale = np.array([self.settings.dxyz * self.job.dlo.length] * 3 + [self.settings.dyaw])

        def valid(seg, per_point=False):
            ok = C.batch_codes(self.setup, S.stage1(self.setup, seg), self.settings.tol, self.tcp_offset) == C.OK
            return ok if per_point else bool(np.all(ok))
        raw = self._check_edges(srch, keys, np.array([srch.pose(k) for k in keys]), scale, valid)
        pts = _shortcut(raw, scale, valid)
        out_scale = np.array([self.settings.out_step] * 3 + [self.settings.out_rot])
        return [tuple(p) for p in _resample(pts, out_scale)]

    def _touch_return(self, nodes: list, n1: int, dx: float, dz: float):
        """(nodes, indices of the moved ones): the touch for a curled strip (PlannerSettings.
        touch_offset). The transport's last node (above the first stage II node) moves dx the other
        way; the stage II nodes within touch_return of roll move (dx, dz) the other way, less in
        proportion to their roll, so the gripper presses the curled strip where its tip hangs and
        comes back onto the planned poses about the pinned tip. Their shapes are the planned ones
        sheared to the moved gripper (the tip stays): what the curled strip looks like, roughly; the
        closed-form checks do not apply to them (the continuation check follows them in the rod)."""
        out, moved = list(nodes), set()
        sign, ramp = self.setup.sign, max(float(self.settings.touch_return), 1e-9)
        for i in range(n1 - 1, len(nodes)):
            n = nodes[i]
            if n.stage == 1:
                if i != n1 - 1 or self.settings.touch_lift <= 0.0:
                    continue
                f, lower = 1.0, 0.0              # the touch-lift node: hanging clear, dx over
            elif n.stage == 2:
                f, lower = 1.0 - min(1.0, sign * (math.pi / 2 - float(n.base[2])) / ramp), 1.0
                if f <= 0.0:
                    break
            else:
                break
            d = np.array([-dx * f, -dz * f * lower])
            out[i] = self._moved_node(n, d)
            moved.add(i)
        return out, moved

    def _moved_node(self, n: S.PlanNode, d: np.ndarray) -> S.PlanNode:
        """``n`` with the gripper moved by ``d`` (plane x, y), its shape sheared with it about the tip."""
        import types
        g = np.asarray(n.gripper, dtype=float).copy()
        g[:2] += d
        sh = np.asarray(n.shape, dtype=float).copy()
        u = np.linspace(0.0, 1.0, len(sh))[:, None]
        tip_fixed = n.stage != 1                  # a hanging strip moves with the gripper
        sh[:, :2] += d * (u if tip_fixed else 1.0)
        tcp = S.tcp_poses(self.setup, types.SimpleNamespace(gripper=g[None, :], frame=np.asarray([n.frame])))[0]
        base = list(n.base) if tip_fixed else sh[0].tolist()
        return dataclasses.replace(n, gripper=g.tolist(), tcp=tcp.tolist(), shape=sh, base=base, q=None)

    def _above(self, node: S.PlanNode, lift: float) -> S.PlanNode:
        """``node`` raised by ``lift`` (the strip hanging clear of the tray at its clamp angle), as
        the transport's last node: the gripper then comes straight down onto ``node``."""
        b = self._exact(2, [node.base[2]], [node.k], [node.Ltilde])
        shape = b.shape.copy()
        shape[:, :, 1] += lift
        up = dataclasses.replace(b, shape=shape)
        tcp = S.tcp_poses(self.setup, up)[0]
        return dataclasses.replace(node, stage=1, base=shape[0, 0].tolist(), gripper=shape[0, -1].tolist(),
                                   tcp=tcp.tolist(), q=None, shape=shape[0].copy())

    def _check_edges(self, srch: _Search, keys: list, raw: np.ndarray, scale, valid, cfg=None, memo=None):
        """Lazy edge validation: densify each grid edge of the path. A bad multi-cell edge is first
        replaced by unit steps through valid nodes (a tiny local search); if none exists it is
        blocked and the caller searches again. Returns the (possibly refined) points."""
        # all edges densified and checked in one batch; only failing ones are handled one by one
        dense, owner = [], []
        edge_ok = np.ones(max(len(raw) - 1, 0), dtype=bool)
        todo = []
        for i in range(len(raw) - 1):
            mk = (raw[i].tobytes(), raw[i + 1].tobytes())
            if memo is not None and mk in memo:
                edge_ok[i] = memo[mk]
                continue
            todo.append((i, mk))
            d = _resample(raw[i:i + 2], 0.5 * scale)[1:-1]
            dense.append(d)
            owner += [i] * len(d)
        if owner:
            ok = valid(np.concatenate(dense), per_point=True)
            np.logical_and.at(edge_ok, np.asarray(owner), ok)
        if memo is not None:
            for i, mk in todo:
                memo[mk] = bool(edge_ok[i])
        pts = [raw[0]]
        for i in range(len(raw) - 1):
            if edge_ok[i]:
                pts.append(raw[i + 1])
                continue
            detour = self._local_detour(srch, keys[i], keys[i + 1], scale, valid, cfg) if cfg else None
            if detour is None:
                srch.blocked_edges.add((keys[i], keys[i + 1]))
                raise _EdgeBlocked(f"every path found crosses an invalid configuration between grid "
                                   f"nodes (last: {keys[i]} -> {keys[i + 1]})")
            pts.extend(detour[1:])
        return np.array(pts)

    def _local_detour(self, srch, a, b, scale, valid, cfg):
        """Unit-step path a -> b inside their bounding box through valid nodes and valid edges.

        Kept on the search (geometry only, so it holds across re-plans with the same tip) unless
        it crosses a node blocked by this plan's lazy IK."""
        if a[0] != b[0] or len(a) != 4:
            return None
        cache = srch.__dict__.setdefault("detours", {})
        hit = cache.get((a, b))
        if hit is not None and not any(k in srch.blocked for k in hit):
            return [cfg(k) for k in hit]
        lo = [min(x, y) - 1 for x, y in zip(a[1:], b[1:])]
        hi = [max(x, y) + 1 for x, y in zip(a[1:], b[1:])]
        steps = [d for d in itertools.product((-1, 0, 1), repeat=3) if any(d)]
        prev = {a: None}
        frontier = [a]
        while frontier and b not in prev:
            pairs = []
            cands = []
            for key in frontier:
                cand = [(key[0], key[1] + d[0], key[2] + d[1], key[3] + d[2]) for d in steps]
                cands.append([c for c in cand if c not in prev
                              and all(lo[j] <= c[j + 1] <= hi[j] for j in range(3)) and c[2] >= 1 and c[3] >= 1])
            # the layer's candidates in one batch (prev does not change within the layer)
            srch.evaluate(list(dict.fromkeys(c for cand in cands for c in cand)))
            for key, cand in zip(frontier, cands):
                pairs += [(key, c) for c in cand if srch.info[c][0] == C.OK]
            if not pairs:
                break
            # every candidate edge of this BFS layer densified and checked in one batch
            at = {k: cfg(k) for k in dict.fromkeys(x for pr in pairs for x in pr)}
            dense, lens = _resample_pairs(np.array([at[key] for key, _ in pairs]), np.array([at[c] for _, c in pairs]),
                                          0.5 * scale)
            ok = valid(dense, per_point=True)
            ends = np.cumsum(lens)
            edge_ok = np.logical_and.reduceat(ok, np.concatenate([[0], ends[:-1]]))
            nxt = []
            for (key, c), good in zip(pairs, edge_ok):
                if good and c not in prev:
                    prev[c] = key
                    nxt.append(c)
            frontier = nxt
        if b not in prev:
            return None
        path = [b]
        while prev[path[-1]] is not None:
            path.append(prev[path[-1]])
        cache[(a, b)] = path[::-1]
        return [cfg(k) for k in path[::-1]]

    # --- stages II and III
    def _search23(self, srch: _Stage23, obs: ObservedState):
        first = None
        if obs.stage == 1:
            lo = int(math.ceil(self.setup.L_f / (0.957 * srch.dLt)))
            starts = [(2, 0, 1, iL) for iL in range(lo, srch.n_L + 1)]
            g0 = [0.0] * len(starts)
        else:
            a = obs.phi0 if obs.stage == 2 else obs.l
            fb = self._exact(obs.stage, [a], [obs.k], [obs.Ltilde])
            f_grip = fb.gripper[0]
            code = int(C.batch_codes(self.setup, fb, self.settings.tol, self.tcp_offset)[0])
            # An observed state off the constraints (a slip, a model error) is where the strip is,
            # but not a node this planner vouches for: the plan starts at the nearest valid grid node.
            first = (obs.stage, a, obs.k, obs.Ltilde) if code == C.OK else None
            self.observed_code = C.CODES[code]
            starts = self._snap(srch, obs.stage, a, obs.k, obs.Ltilde)
            srch.evaluate(starts)
            g0 = [float(np.hypot(*(np.array(srch.info[k][1:3]) - f_grip[:2]))) for k in starts]
        band = self.job.clearance + self.settings.goal_tol * self.job.dlo.length
        # A previous plan with this tip found the band out of reach: aim straight for the level it
        # reached instead of exhausting the search budget again (re-plans stay fast).
        srch.c_goal = max(band, srch.relaxed[1]) if getattr(srch, "relaxed", None) else band
        path = srch.run(starts, g0, budget=self.settings.low_arc_expansions if srch.low_arc > 0.0
                        else self.settings.goal_expansions)
        if path:
            path = path + list(srch.known_suffix(path[-1]) or (path[-1],))[1:]
        end = path[-1] if path else None
        if not path:
            # No node rolls the strip to the band: end at the most-rolled stage III node (preferring
            # one with the fingers within goal_relaxed of the clearance) and say so, with what
            # blocks the next roll step: the release then drops the rest from that height.
            lim = self.job.clearance + self.settings.goal_relaxed
            iii = [k for k in getattr(srch, "closed", ()) if k[0] == 3]
            cands = [k for k in iii if srch.info[k][4] <= lim] or iii
            if not cands:
                self._fail(srch, 2, srch.cfg)
            end = max(cands, key=lambda k: (k[1], -srch.info[k][4]))
            path = srch.path_to(end)
            srch.relaxed = (end[1], float(srch.info[end][4]) + 1e-3)
        fh = float(srch.info[end][4])
        self.goal_end = {"reached": fh <= band}
        self.goal_note = "fingers in the goal band"
        if fh > band:
            hist = srch.blocking(end)
            why = ", ".join(f"{n} ({c})" for n, c in hist.most_common(2)) or "no valid neighbour"
            self.goal_note = (f"relaxed: the fingers end {fh * 1e3:.1f} mm above the tray, "
                              f"{(fh - self.job.clearance) * 1e3:.1f} mm above the clearance, with "
                              f"{(self.setup.L_f - end[1] * srch.dl) * 1e3:.0f} mm of strip still suspended "
                              f"(further rolling blocked by {why})")
            self.goal_end.update(finger_height_m=fh, blocked_by=why)
        srch.remember(path)
        return path, first

    def _finish3(self, last: tuple, cap: int | None = None) -> list:
        """Stage III configurations past the grid's last level (PlannerSettings.finish_dl): each
        l step goes to the valid (k, L~) nearest the previous one (candidates: k within 0.03,
        L~ from 0.6 to 1.05 times) with the fingers in the goal band and every point of the
        straight edge to it valid (steps of half a grid cell). ``cap``: at most this many."""
        s = self.settings
        if last[0] != 3 or s.finish_dl <= 0.0 or (cap is not None and cap <= 0):
            return []
        # a function of the last grid configuration, the tip, the settings and the job: a re-plan
        # that rejoins the known path ends at the same grid node and takes its finish from before
        memo = self.__dict__.setdefault("_finish_memo", {})
        mk = (tuple(last), cap, self.setup.x_tip, s)
        if mk not in memo:
            if len(memo) > 256:
                memo.clear()
            memo[mk] = self._finish3_search(last, cap)
        return list(memo[mk])

    def _codes3(self, l, k, Lt, with_fingers: bool = False):
        """Stage III configurations' codes (and finger heights): fasteval.codes23, or the reference
        stage builder + batch_codes with PlannerSettings.fast_eval off (the same values)."""
        s = self.settings
        if s.fast_eval:
            code, fh, _ = fasteval.codes23(self.setup, 3, l, k, Lt, s.tol, self.tcp_offset)
            return (code, fh) if with_fingers else code
        return C.batch_codes(self.setup, S.stage3(self.setup, l, k, Lt), s.tol, self.tcp_offset,
                             with_fingers=with_fingers)

    def _finish3_search(self, last: tuple, cap: int | None) -> list:
        s = self.settings
        L, st = self.job.dlo.length, self.setup
        band = self.job.clearance + s.goal_tol * L
        dl = s.finish_dl * L
        scale = np.array([0.5 * s.dl * L, 0.5 * s.dk, 0.5 * s.dLt * L])
        dk = np.linspace(-0.03, 0.03, 13)
        rLt = np.geomspace(0.6, 1.05, 24)
        out = []
        cur = np.array(last[1:], dtype=float)
        n_max = s.finish_max if cap is None else min(cap, s.finish_max)
        while len(out) < n_max and cur[0] + dl < st.L_f - 1e-3:
            K, R = np.meshgrid(dk, rLt)
            k = np.clip(cur[1] + K.ravel(), s.dk, K_MAX)
            Lt = cur[2] * R.ravel()
            l = np.full(k.shape, cur[0] + dl)
            codes, fh = self._codes3(l, k, Lt, with_fingers=True)
            ok = (codes == C.OK) & (fh <= band)
            if not ok.any():
                break
            cand = np.stack([l, k, Lt], axis=1)[ok]
            order = np.argsort(np.linalg.norm((cand - cur) / scale, axis=1))
            nxt = None
            for j in order[:6]:
                seg = _resample(np.array([cur, cand[j]]), scale)[1:]
                if np.all(self._codes3(seg[:, 0], seg[:, 1], seg[:, 2]) == C.OK):
                    nxt = cand[j]
                    break
            if nxt is None:
                break
            out.append((3, *map(float, nxt)))
            cur = nxt
        return out

    def _snap(self, srch: _Stage23, stage: int, a: float, k: float, Lt: float) -> list:
        """Grid nodes around an observed configuration: the enclosing cell's corners first, then
        growing shells until some are valid (an observed state may sit just off the valid set)."""
        if stage == 2:
            f_i = (math.pi / 2 - a) * self.setup.sign / srch.dphi
            n_i = srch.n_phi
        else:
            f_i = a / srch.dl
            n_i = srch.n_l
        f = (f_i, k / self.settings.dk, Lt / srch.dLt)
        base = [int(math.floor(v + 1e-9)) for v in f]
        hi = (n_i, srch.n_k, srch.n_L)
        lo = (0, 1, 1)
        for r in range(6):
            rng = [range(b - r, b + r + 2) for b in base]
            out = []
            for c in itertools.product(*rng):
                if all(lo[j] <= c[j] <= hi[j] for j in range(3)):
                    out.append((stage, *c))
            srch.evaluate(out)
            good = [c for c in out if srch.info[c][0] == C.OK]
            if good:
                return good
        return out

    def _fast(self, stage: int, a, k, Lt) -> S.Batch:
        if stage == 2:
            return S.stage2(self.setup, a, k, Lt, fast=True)
        return S.stage3(self.setup, a, k, Lt, fast=True)

    def _exact(self, stage: int, a, k, Lt) -> S.Batch:
        if stage == 2:
            return S.stage2(self.setup, a, k, Lt, fast=False)
        return S.stage3(self.setup, a, k, Lt, fast=False)

    def _smooth23(self, srch: _Stage23, keys: list, first) -> list:
        """Shortcut and resample each stage's polyline; every sample passes on the closed form."""
        s, L = self.settings, self.job.dlo.length
        raw = [srch.cfg(k) for k in keys]
        if first is not None:
            raw = [first] + raw
            keys = [("obs",)] + keys
        out = []
        # Smoothing is deterministic in the grid keys and the geometry: a re-plan that splices
        # onto a known path (its whole stage III part, typically) reuses that part as it was.
        cache = srch.__dict__.setdefault("smoothed", {})
        for stage in (2, 3):
            idx = [i for i, c in enumerate(raw) if c[0] == stage]
            if not idx:
                continue
            ck = (stage, tuple(keys[i] for i in idx))
            if ck in cache:
                out += cache[ck]
                continue
            seg = np.array([raw[i][1:] for i in idx])
            a_scale = s.dphi if stage == 2 else s.dl * L
            scale = np.array([a_scale, s.dk, s.dLt * L])

            def valid(pts, per_point=False, stage=stage):
                if s.fast_eval:
                    ok = fasteval.codes23(self.setup, stage, pts[:, 0], pts[:, 1], pts[:, 2], s.tol,
                                          self.tcp_offset)[0] == C.OK
                    return ok if per_point else bool(np.all(ok))
                b = self._fast(stage, pts[:, 0], pts[:, 1], pts[:, 2])
                ok = C.batch_codes(self.setup, b, s.tol, self.tcp_offset) == C.OK
                return ok if per_point else bool(np.all(ok))

            # a straight segment's verdict depends on its two ends only (geometry, this search's tip
            # and tolerances): kept on the search, a re-plan's smoothing asks for most of them again
            memo = srch.__dict__.setdefault("segment_ok", {}).setdefault(stage, {})
            if len(memo) > 50000:
                memo.clear()
            seg = self._check_edges(srch, [keys[i] for i in idx], seg, scale, valid,
                                    cfg=lambda k: np.array(srch.cfg(k)[1:]), memo=memo)
            pts = _shortcut(seg, scale, valid, memo=memo)
            dense = _resample(pts, 0.5 * scale)
            b = self._fast(stage, dense[:, 0], dense[:, 1], dense[:, 2])
            keep = _pick_by_gripper(b.gripper, s.out_step, s.out_rot)
            part = [(stage, *map(float, dense[i])) for i in keep]
            if ("obs",) not in ck[1]:
                cache[ck] = part
            out += part
        return out

    def _nodes23(self, cfgs: list, srch: _Stage23 | None = None) -> list:
        """Closed-form nodes of the configurations; a stage's nodes are kept on the search (same
        tip, same geometry) and handed out as fresh copies (q and t are filled in per plan)."""
        nodes = []
        cache = srch.__dict__.setdefault("nodes", {}) if srch is not None else {}
        for stage in (2, 3):
            part = tuple(x for x in cfgs if x[0] == stage)
            if not part:
                continue
            if part not in cache:
                c = np.array([x[1:] for x in part])
                cache[part] = S.nodes_from_batch(self.setup, self._exact(stage, c[:, 0], c[:, 1], c[:, 2]))
            nodes += [dataclasses.replace(n, q=None, t=0.0, shape=n.shape.copy()) for n in cache[part]]
        return nodes

    # --- final checks
    def _solve_ik(self, nodes: list, q_start: np.ndarray, pinned: bool = False, unchecked=()):
        """Exact checks and IK along the path, warm-started node to node. None or (index, reason).

        The arm's branch is chosen at the first node: the seed q_start first, then the
        closed-form branches of the first pose nearest it; the first branch that carries
        the whole path without a jump, a limit or the wrist singularity wins.
        """
        # The exact checks depend on the node, the tip position and the tolerances only: a re-plan
        # that follows a known path (its stage III part, typically) takes their verdicts from before.
        memo = self.__dict__.setdefault("_check_memo", {})
        if len(memo) > 20000:
            memo.clear()
        for i, n in enumerate(nodes):
            if i in unchecked:
                continue
            key = (n.stage, n.k, n.Ltilde, n.l, tuple(n.base), tuple(n.gripper), tuple(n.frame), tuple(n.tcp),
                   self.setup.x_tip, self.settings.tol)
            r = memo.get(key, False)
            if r is False:
                r = memo[key] = self.check_node(n)
            if r:
                return i, r
        return self._ik_branches(nodes, q_start, pinned)

    def _ik_branches(self, nodes: list, q_start, pinned: bool):
        """IK along the nodes, the seed q_start first, then the closed-form branches of the first
        pose nearest it; the joints written into the nodes. None or (index, reason) of the branch
        that got furthest."""
        q_start = np.asarray(q_start, dtype=float)
        T = list(_pose_matrices([n.tcp for n in nodes]))
        seeds = [q_start]
        if not pinned and hasattr(self.kin, "ik_analytic"):
            sols, ok = self.kin.ik_analytic(T[0])
            seeds += sorted((q for q in sols[ok]), key=lambda q: float(np.linalg.norm(
                np.remainder(q - q_start + np.pi, 2 * np.pi) - np.pi)))
        first_fail = None
        for seed0 in seeds:
            qs, bad = self._ik_path(T, seed0, seed0 if pinned else None)
            if bad is None:
                for n, q in zip(nodes, qs):
                    n.q = q.tolist()
                return None
            if first_fail is None or bad[0] > first_fail[0]:
                first_fail = bad      # report the branch that got furthest
        return first_fail

    def _ik_path(self, T: list, seed: np.ndarray, q_prev=None):
        qs = []
        for i, Ti in enumerate(T):
            # seed extrapolated from the last two nodes: the path is smooth, DLS converges sooner
            guess = seed if len(qs) < 2 else qs[-1] + (qs[-1] - qs[-2])
            q, r = C.reachability(self.kin, Ti, guess, q_prev, self.settings.tol)
            if r:
                return None, (i, r)
            qs.append(q)
            q_prev = seed = q
        return qs, None

    def check_node(self, n: S.PlanNode) -> str | None:
        """Every constraint but reachability on one node (the exact, per-node functions)."""
        job, st = self.job, self.setup
        r = C.stability_check(n.stage, n.k, n.Ltilde, st.L_f - n.l if n.stage == 3 else st.L_f)
        r = r or C.contact_force(n.stage, job.dlo.EI, n.k, n.Ltilde, job.dlo.contact_force_limit)
        r = r or C.self_intersection(n.shape)
        r = r or C.curl(n.shape, self.settings.tol.max_turn)
        r = r or C.min_bend_radius(n.stage, n.k, n.s0, n.Ltilde, st.L_f - n.l if n.stage == 3 else st.L_f,
                                   self.settings.tol.bend_radius_factor * job.dlo.thickness)
        if n.stage == 1:
            g = self.setup.touch_gripper_tray()
            f = n.frame
            gt = (f[0] + n.gripper[0] * math.cos(f[3]), f[1] + n.gripper[0] * math.sin(f[3]))
            r = r or C.approach(n.shape, st.h, math.hypot(gt[0] - g[0], gt[1] - g[1]),
                                self.settings.tol.stage1_approach, self.settings.tol.approach_radius)
        else:
            r = r or C.penetration(n.shape, st.h)
            r = r or C.anchoring(n.stage, n.gripper, st.L_f - n.l if n.stage == 3 else st.L_f, st.h, st.L_f,
                                 float(n.shape[0][0]), self.settings.tol)
        r = r or C.friction(n.stage, n.psi, job.surface.mu, job.surface.normal_angle, self._friction_margin(n))
        r = r or C.finger_clearance(n.gripper, n.shape, self.geometry.gripper, job.dlo.thickness, st.h,
                                    job.clearance)
        r = r or C.gripper_tilt(n.gripper[2], job.direction, self.settings.tol.back_tilt)
        r = r or C.workspace(n.tcp, self.geometry.workspace)
        return r

    def _friction_margin(self, n: S.PlanNode) -> float:
        """The node's friction margin (C.friction_margin_at: more at the stage II -> III hand-over)."""
        return float(C.friction_margin_at(n.stage, n.base[2] if n.stage == 2 else n.l, self.setup.L_f,
                                          self.settings.tol))

    def margins(self, nodes: list) -> dict:
        """Smallest margin of each constraint over the plan (SI units; positive = satisfied)."""
        job, st = self.job, self.setup
        stab, fric, pen = [], [], []
        from planning.stability import c_pc_conservative
        # every node's lowest finger corner in one batch (C.finger_height is elementwise per row)
        fing = (C.finger_height(np.array([n.gripper for n in nodes], dtype=float).reshape(-1, 3), self.geometry.gripper,
                                job.dlo.thickness, st.h) - job.clearance).tolist() if nodes else []
        for n in nodes:
            if n.stage == 1:
                continue
            susp = st.L_f - n.l if n.stage == 3 else st.L_f
            stab.append(float(c_pc_conservative(n.k)) * n.Ltilde - susp)
            fric.append(math.atan(job.surface.mu) - self._friction_margin(n)
                        - abs(math.remainder(n.psi - job.surface.normal_angle, 2 * math.pi)))
            pen.append(float(np.min(n.shape[:, 1])) - st.h)
        mn = (lambda v: float(min(v)) if v else float("nan"))
        return {"stability_m": mn(stab), "friction_rad": mn(fric), "finger_clearance_m": mn(fing),
                "penetration_m": mn(pen)}

    def _assign_times(self, nodes: list) -> None:
        s = self.settings
        qd = s.qd_frac * np.asarray(getattr(self.kin, "v_max", np.full(6, np.pi)))
        t = 0.0
        for a, b in zip(nodes, nodes[1:]):
            pa, pb = np.asarray(a.tcp[:3]), np.asarray(b.tcp[:3])
            v = s.v_transport if b.stage == 1 else s.v_place
            dt = max(np.linalg.norm(pb - pa) / v,
                     abs(math.remainder(b.gripper[2] - a.gripper[2], 2 * math.pi)) / s.w_max,
                     abs(b.frame[3] - a.frame[3]) / s.w_max,
                     float(np.max(np.abs(np.asarray(b.q) - np.asarray(a.q)) / qd)), 1e-3)
            t += dt
            b.t = t
        if nodes:
            nodes[0].t = 0.0

    def _reason(self, batch: S.Batch, code: int, i: int) -> str:
        """The exact one-line reason for a code (re-evaluated on the node)."""
        nodes = S.nodes_from_batch(self.setup, batch)
        r = self.check_node(nodes[i])
        if r:
            return r
        if code == C.REACH:
            return ("reachability: the TCP pose is outside the UR5e's reach envelope or within "
                    f"{math.degrees(math.asin(min(1.0, 2 * self.settings.tol.wrist_margin))):.0f} deg "
                    "of its wrist singularity")
        return f"{C.CODES[code]}: violated"

    def _fail(self, srch: _Search, stage: int, cfg_of) -> None:
        key = srch.fail_where
        hist = srch.blocking(key) if key is not None else Counter()
        top = ", ".join(f"{name} ({n})" for name, n in hist.most_common(3)) or "no valid neighbour"
        if key is None:
            where = f"stage {'I' if stage == 1 else 'II'} start"
        elif stage == 1:
            where = _describe(1, cfg_of(key))
        else:
            c = cfg_of(key)
            where = _describe(c[0], c[1:])
        what = "stage I transport" if stage == 1 else "stages II-III"
        raise PlanningError(f"no {what} path: blocked by {top}", where)


def _boundaries(nodes: list) -> dict:
    """Node indices where the stages change. ``touch`` is the last stage I node (the tip at the
    target, exact touch): the cell checks tip contact (vision) there before it starts stage II
    at ``stage2_start``; a strip shorter than modelled hangs above the tray at that node."""
    st = [n.stage for n in nodes]
    first = {s: st.index(s) for s in (1, 2, 3) if s in st}
    out = {"stage1_end": None, "touch": None, "stage2_start": first.get(2), "stage3_start": first.get(3)}
    if 1 in first:
        last1 = len(st) - 1 - st[::-1].index(1)
        out["stage1_end"] = out["touch"] = last1
    return out


def _pose_matrices(poses) -> np.ndarray:
    """(N, 4, 4) of UR poses (N, 6): frames.pose_to_matrix for all at once (the same values)."""
    from planning.frames import rotvec_to_matrix
    p = np.asarray(poses, dtype=float).reshape(-1, 6)
    T = np.zeros((len(p), 4, 4))
    T[:, :3, :3] = rotvec_to_matrix(p[:, 3:6])
    T[:, :3, 3] = p[:, :3]
    T[:, 3, 3] = 1.0
    return T


def _pose_matrix(pose) -> np.ndarray:
    from planning.frames import pose_to_matrix
    return pose_to_matrix(pose)


def _shortcut(pts: np.ndarray, scale: np.ndarray, valid, memo: dict | None = None) -> np.ndarray:
    """Greedy shortcutting: from each kept point jump to the farthest point reachable by a straight,
    densely checked segment (steps <= half a grid cell). The farthest jump is found by doubling
    then bisection, so the dense checks stay O(n log n) points; edges of ``pts`` are valid."""
    if len(pts) <= 2:
        return pts
    out = [pts[0]]
    i, n = 0, len(pts) - 1

    def ok(a, b):
        if memo is None:
            return valid(_resample(np.array([pts[a], pts[b]]), 0.5 * scale))
        mk = (pts[a].tobytes(), pts[b].tobytes())
        r = memo.get(mk)
        if r is None:
            r = memo[mk] = valid(_resample(np.array([pts[a], pts[b]]), 0.5 * scale))
        return r

    while i < n:
        good, step = i + 1, 2
        bad = None
        while i + step <= n:
            if ok(i, i + step):
                good = i + step
                step *= 2
            else:
                bad = i + step
                break
        if bad is None and good < n and ok(i, n):
            good = n
        elif bad is not None:
            lo, hi = good, bad
            while hi - lo > 1:
                mid = (lo + hi) // 2
                if ok(i, mid):
                    lo = mid
                else:
                    hi = mid
            good = lo
        out.append(pts[good])
        i = good
    return np.array(out)


def _resample(pts: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """Points along the polyline with every coordinate step <= scale (endpoints kept)."""
    out = [pts[:1]]
    for a, b in zip(pts[:-1], pts[1:]):
        n = int(max(1, math.ceil(float(np.max(np.abs(b - a) / scale)) - 1e-9)))
        t = np.linspace(0.0, 1.0, n + 1)[1:, None]
        out.append(a + t * (b - a))
    return np.concatenate(out)


def _resample_pairs(A: np.ndarray, B: np.ndarray, scale: np.ndarray):
    """_resample of each two-point segment (A[i], B[i]), concatenated in order, and each one's
    number of points: the same points (the start itself, then a + t (b - a) with _resample's t),
    all segments at once when they take the same number of steps (a BFS layer's unit moves do)."""
    d = B - A
    n = np.maximum(1, np.ceil(np.max(np.abs(d) / scale, axis=1) - 1e-9)).astype(int)
    if len(n) == 0 or np.any(n != n[0]):
        segs = [_resample(np.array([a, b]), scale) for a, b in zip(A, B)]
        return np.concatenate(segs), [len(x) for x in segs]
    t = np.linspace(0.0, 1.0, int(n[0]) + 1)[1:, None]
    out = np.empty((len(A), len(t) + 1, A.shape[1]))
    out[:, 0] = A
    out[:, 1:] = A[:, None, :] + t[None] * d[:, None, :]
    return out.reshape(-1, A.shape[1]), [len(t) + 1] * len(A)


def _pick_by_gripper(grip: np.ndarray, step: float, rot: float) -> list:
    """Indices of dense samples so the gripper moves at most ``step`` / ``rot`` between picks."""
    keep = [0]
    acc_d = acc_r = 0.0
    # the per-step distance and turn of every sample at once (the same floats: np.hypot and the
    # subtraction are elementwise), then the running sums in Python as before
    dd = np.diff(grip[:, :2], axis=0)
    dist = np.hypot(dd[:, 0], dd[:, 1]).tolist()
    turn = [abs(math.remainder(x, 2 * math.pi)) for x in np.diff(grip[:, 2]).tolist()]
    last = len(grip) - 1
    for i in range(1, len(grip)):
        acc_d += dist[i - 1]
        acc_r += turn[i - 1]
        nxt_d = acc_d + (dist[i] if i < last else 0.0)
        nxt_r = acc_r + (turn[i] if i < last else 0)
        if i == last or nxt_d > step or nxt_r > rot:
            keep.append(i)
            acc_d = acc_r = 0.0
    return keep
