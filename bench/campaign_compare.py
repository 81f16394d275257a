"""Two campaigns' rows on the same jobs, side by side: where they agree, where not, and each side's why.

    .venv/bin/python bench/campaign_compare.py --a ROWS.jsonl [ROWS2.jsonl ...] --b ROWS.jsonl [...]
        [--names rod mujoco] [--only I ...] [--json OUT.json] [--any-campaign]

Each side is one or more rows files of bench/campaign.py (``--out``; e.g. the two halves of a
campaign run as two processes with ``--only``). The headers must name the same campaign (seed,
draws, bounds, fps, perception, config) apart from the engine, else the job indices are not the
same jobs and one line says which key differs (``--any-campaign`` compares them anyway, e.g. two
builds' rows of one campaign whose config grew a key). Only the jobs both sides have are compared.

Per job each side's outcome is one of ``placed``, ``FAULT``, ``CRASH`` or ``not placed``; a job's
outcomes agree when both sides placed it or neither did, and agree *exactly* when the failures
are also the same kind (the same end state and, for a DONE not placed, the same failed criteria:
``tip`` (true tip > 5 mm off), ``slip`` (> 1 mm while held), ``flat``, ``fold``, ``released``,
``laid_check`` (the cell's own look at the laid tip refused it)). Printed: the table, the
agreement counts, each side's placement and recoveries by cause on the common jobs, paired
differences (tip error, slip, laid fraction; where the rows carry them, the tip's signed offset
as the fingers open and at rest: how far the release moved it), and every job whose outcome
differs with both sides' reasons. Nothing is asserted; it is a reading aid for two campaigns' figures.
"""
from __future__ import annotations

import argparse
import json
import math
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

FORMAT = "dlo-cell-campaign/1"
TIP_TOL, SLIP_TOL = 0.005, 0.001      # world.placement_report's success bounds (m)
# campaign header keys that may differ between the sides (what is being compared)
ALLOWED_DIFFERENT = frozenset({"engine"})
_LAID = re.compile(r"NOT PLACED: laid tip ([+-]?[0-9.]+) mm")


class CompareError(Exception):
    """Bad input (a file, a header, an option): one line naming it and the fix."""


# ----------------------------------------------------------------------------- reading
def read_rows(paths: list[str | Path]) -> tuple[dict, dict[int, dict]]:
    """(campaign header, rows by job index) of one side's files; the files must be one campaign."""
    head, rows = None, {}
    for p in paths:
        p = Path(p)
        if not p.is_file():
            raise CompareError(f"{p}: no such rows file (fix: a bench/campaign.py --out file)")
        lines = p.read_text().splitlines()
        try:
            h = json.loads(lines[0]) if lines else None
        except json.JSONDecodeError:
            h = None
        if not isinstance(h, dict) or h.get("format") != FORMAT or not isinstance(h.get("campaign"), dict):
            raise CompareError(f"{p}: not a campaign rows file (first line is not a {FORMAT} header; "
                               "fix: a bench/campaign.py --out file)")
        if head is None:
            head = h["campaign"]
        else:
            k = first_difference(head, h["campaign"], frozenset())
            if k is not None:
                raise CompareError(f"{p}: another campaign than the side's first file ({k} differs; "
                                   "fix: give one campaign's files per side)")
        for line in lines[1:]:
            try:
                r = json.loads(line)
            except json.JSONDecodeError:
                continue                  # a row cut short by a killed run (campaign_runner drops it too)
            if isinstance(r, dict) and isinstance(r.get("index"), int) and "infra_error" not in r:
                rows[r["index"]] = r
    if head is None:
        raise CompareError("no rows files given (fix: --a FILE ... --b FILE ...)")
    return head, rows


def first_difference(a: dict, b: dict, allowed=ALLOWED_DIFFERENT) -> str | None:
    """The first header key (sorted) whose values differ, leaving out ``allowed``; None if none."""
    for k in sorted(set(a) | set(b)):
        if k not in allowed and a.get(k) != b.get(k):
            return k
    return None


# ----------------------------------------------------------------------------- one job
def _num(v) -> float:
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) else math.nan


def failed_criteria(row: dict) -> list[str]:
    """For a DONE row: which of the success criteria failed (empty for a placed job)."""
    out = []
    if row.get("released") is False:
        out.append("released")
    if _num(row.get("tip_error")) > TIP_TOL:
        out.append("tip")
    if _num(row.get("slip")) > SLIP_TOL:
        out.append("slip")
    if row.get("flat") is False:
        out.append("flat")
    if row.get("folded") is True:
        out.append("fold")
    if _LAID.search(str(row.get("reason", ""))):
        out.append("laid_check")
    return out


def outcome(row: dict) -> str:
    """placed | FAULT | CRASH | not placed (any other end state is named as it is)."""
    st = row.get("state")
    if row.get("success"):
        return "placed"
    if st == "DONE":
        return "not placed"
    return str(st)


def outcome_detail(row: dict) -> str:
    """The outcome with its failed criteria (``not placed: tip+laid_check``) or the end state."""
    o = outcome(row)
    if o == "not placed":
        return "not placed: " + ("+".join(failed_criteria(row)) or "?")
    return o


def release_text(row: dict) -> str:
    """The true tip's signed offset from the target as the fingers opened and at rest after, when the
    row has them (bench/campaign.py rows since session 11): where the engines part at release."""
    a, e = _num(row.get("tip_at_release")), _num(row.get("tip_error_signed"))
    if not (math.isfinite(a) and math.isfinite(e)):
        return ""
    return f"tip {a * 1e3:+.1f} mm at release -> {e * 1e3:+.1f} mm at rest (release moved it {(e - a) * 1e3:+.1f} mm)"


def food_of(job: str) -> str:
    """The food of a campaign job's name (``campaign-004-steak-left`` -> ``steak``)."""
    parts = str(job).split("-")
    return "-".join(parts[2:-1]) if len(parts) >= 4 and parts[0] == "campaign" else "?"


def short_reason(row: dict, width: int = 150) -> str:
    r = str(row.get("reason", ""))
    if row.get("state") == "DONE":
        r = r.replace("50 mm above the release", "").lstrip("; ")
    return r[:width]


@dataclass
class JobPair:
    index: int
    job: str
    rest_curvature: float
    a: dict
    b: dict
    agree: bool = field(init=False)          # both placed, or neither
    exact: bool = field(init=False)          # and the same kind of failure

    def __post_init__(self):
        self.agree = (outcome(self.a) == "placed") == (outcome(self.b) == "placed")
        self.exact = outcome_detail(self.a) == outcome_detail(self.b)


def pair_rows(rows_a: dict[int, dict], rows_b: dict[int, dict], only=None) -> list[JobPair]:
    keep = None if only is None else set(only)
    out = []
    for i in sorted(set(rows_a) & set(rows_b)):
        if keep is not None and i not in keep:
            continue
        a, b = rows_a[i], rows_b[i]
        if a.get("job") != b.get("job"):
            raise CompareError(f"job {i}: {a.get('job')!r} on one side, {b.get('job')!r} on the other "
                               "(fix: rows of the same campaign seed and draws)")
        me = a.get("model_error") or {}
        out.append(JobPair(i, str(a.get("job")), _num(me.get("rest_curvature", 0.0)), a, b))
    return out


# ----------------------------------------------------------------------------- the comparison
def _median(xs: list[float]) -> float:
    xs = sorted(x for x in xs if math.isfinite(x))
    if not xs:
        return math.nan
    m = len(xs) // 2
    return xs[m] if len(xs) % 2 else 0.5 * (xs[m - 1] + xs[m])


def _causes(rows) -> dict[str, int]:
    c: dict[str, int] = {}
    for r in rows:
        for k, v in (r.get("recoveries_by_cause") or {}).items():
            c[k] = c.get(k, 0) + int(v)
    return dict(sorted(c.items()))


def summary(pairs: list[JobPair], names=("a", "b")) -> dict:
    """Counts and paired differences of the compared jobs (JSON-able)."""
    n = len(pairs)
    side = {}
    for key, name in zip(("a", "b"), names):
        rows = [getattr(p, key) for p in pairs]
        outs: dict[str, int] = {}
        for r in rows:
            outs[outcome_detail(r)] = outs.get(outcome_detail(r), 0) + 1
        side[name] = {"placed": sum(outcome(r) == "placed" for r in rows),
                      "outcomes": dict(sorted(outs.items(), key=lambda kv: -kv[1])),
                      "recoveries": sum(int(r.get("recoveries") or 0) for r in rows),
                      "recoveries_by_cause": _causes(rows),
                      "tip_median_mm": 1e3 * _median([_num(r.get("tip_error")) for r in rows if r.get("state") == "DONE"]),
                      "laid_fraction_median": _median([_num(r.get("laid_fraction")) for r in rows])}
    done = [p for p in pairs if p.a.get("state") == "DONE" and p.b.get("state") == "DONE"]

    def dmed(key, scale=1.0):
        return scale * _median([abs(_num(p.a.get(key)) - _num(p.b.get(key))) for p in done])

    pa, pb = (outcome(p.a) == "placed" for p in pairs), (outcome(p.b) == "placed" for p in pairs)
    both = [(x, y) for x, y in zip(pa, pb)]
    shifts = [(p.index, _num(p.a.get("release_shift")), _num(p.b.get("release_shift"))) for p in pairs]
    shifts = [x for x in shifts if math.isfinite(x[1]) and math.isfinite(x[2])]
    foods: dict[str, list[int]] = {}
    for p in pairs:
        f = food_of(p.job)
        c = foods.setdefault(f, [0, 0, 0, 0])     # jobs, placed by a, placed by b, outcome agrees
        c[0] += 1
        c[1] += outcome(p.a) == "placed"
        c[2] += outcome(p.b) == "placed"
        c[3] += p.agree
    return {"names": list(names), "jobs": n, "agree": sum(p.agree for p in pairs),
            "agree_exactly": sum(p.exact for p in pairs),
            "both_placed": sum(x and y for x, y in both), "neither": sum((not x) and (not y) for x, y in both),
            "only_" + names[0]: sum(x and not y for x, y in both), "only_" + names[1]: sum(y and not x for x, y in both),
            "sides": side, "both_done": len(done),
            "paired_median_abs_diff": {"tip_mm": dmed("tip_error", 1e3), "slip_mm": dmed("slip", 1e3),
                                       "laid_fraction": dmed("laid_fraction")},
            "release_shift_mm": {"jobs": len(shifts), names[0] + "_median": 1e3 * _median([x[1] for x in shifts]),
                                 names[1] + "_median": 1e3 * _median([x[2] for x in shifts]),
                                 "median_abs_diff": 1e3 * _median([abs(x[1] - x[2]) for x in shifts])},
            "by_food": {f: {"jobs": c[0], names[0]: c[1], names[1]: c[2], "agree": c[3]} for f, c in sorted(foods.items())},
            "disagree": [p.index for p in pairs if not p.agree],
            "differ_in_kind": [p.index for p in pairs if p.agree and not p.exact]}


def _side_cells(r: dict) -> str:
    rec = ",".join(f"{k[:3]}{v}" for k, v in sorted((r.get("recoveries_by_cause") or {}).items())) or "-"
    o = outcome_detail(r).replace("not placed: ", "NP:")
    return (f"{o[:20]:20s} {_num(r.get('tip_error')) * 1e3:6.1f} {_num(r.get('slip') or 0.0) * 1e3:6.2f} "
            f"{rec[:12]:12s} {_num(r.get('laid_fraction')):4.2f}")


def print_table(pairs: list[JobPair], names=("a", "b"), out=None) -> None:
    out = out or sys.stdout
    w = 20 + 1 + 6 + 1 + 6 + 1 + 12 + 1 + 4
    print(f"{'':4s} {'':30s} {'':5s}  {names[0]:^{w}s} | {names[1]:^{w}s}", file=out)
    cols = f"{'outcome':20s} {'tip_mm':>6s} {'slip':>6s} {'recoveries':12s} {'laid':4s}"
    print(f"{'#':>4s} {'job':30s} {'k0':>5s}  {cols} | {cols}  agree", file=out)
    for p in pairs:
        mark = "=" if p.exact else ("~" if p.agree else "DIFF")
        print(f"{p.index:4d} {p.job[:30]:30s} {p.rest_curvature:+5.2f}  {_side_cells(p.a)} | {_side_cells(p.b)}  {mark}",
              file=out)
    print("(outcome NP: not placed, with the failed criteria; recoveries acc/no_/sli/gra/oth = accuracy, "
          "no_estimate, slip, grasp_slip, other; agree '=' same outcome and kind, '~' both failed "
          "otherwise, DIFF one placed)", file=out)


def print_summary(s: dict, pairs: list[JobPair], out=None) -> None:
    out = out or sys.stdout
    a, b = s["names"]
    n = max(1, s["jobs"])
    print(file=out)
    print(f"jobs compared: {s['jobs']} (both sides DONE: {s['both_done']})", file=out)
    for name in (a, b):
        d = s["sides"][name]
        print(f"  {name:8s} placed {d['placed']}/{s['jobs']} = {100 * d['placed'] / n:.0f} %; recoveries "
              f"{d['recoveries']} {d['recoveries_by_cause']}; tip (DONE) median {d['tip_median_mm']:.1f} mm; "
              f"laid median {d['laid_fraction_median']:.2f}; outcomes {d['outcomes']}", file=out)
    print(f"outcome agrees on {s['agree']}/{s['jobs']} (both placed {s['both_placed']}, neither {s['neither']}; "
          f"exactly the same outcome and kind {s['agree_exactly']}/{s['jobs']}); placed by {a} only "
          f"{s['only_' + a]}, by {b} only {s['only_' + b]}", file=out)
    d = s["paired_median_abs_diff"]
    print(f"paired |{a} - {b}| on jobs both DONE (median): tip {d['tip_mm']:.2f} mm, slip {d['slip_mm']:.2f} mm, "
          f"laid fraction {d['laid_fraction']:.3f}", file=out)
    print("by food (placed " + f"{a}/{b}, outcome agrees): " + "; ".join(
        f"{f} {c[a]}/{c[b]} of {c['jobs']}, agree {c['agree']}" for f, c in s["by_food"].items()), file=out)
    r = s["release_shift_mm"]
    if r["jobs"]:
        print(f"release shift of the tip (both released, {r['jobs']} jobs): median {a} {r[a + '_median']:+.2f} mm, "
              f"{b} {r[b + '_median']:+.2f} mm; paired |difference| median {r['median_abs_diff']:.2f} mm", file=out)
    by = {p.index: p for p in pairs}
    if s["disagree"]:
        print(f"\njobs whose outcome differs ({len(s['disagree'])}):", file=out)
        for i in s["disagree"]:
            p = by[i]
            print(f"  {i:3d} {p.job} (k0 {p.rest_curvature:+.2f})", file=out)
            for name, r in ((a, p.a), (b, p.b)):
                rel = release_text(r)
                print(f"      {name:8s} {outcome_detail(r)}: {short_reason(r) or '-'}" + (f"; {rel}" if rel else ""),
                      file=out)
    if s["differ_in_kind"]:
        print(f"\nboth failed, differently ({len(s['differ_in_kind'])}): " + "; ".join(
            f"{i} {outcome_detail(by[i].a)} / {outcome_detail(by[i].b)}" for i in s["differ_in_kind"]), file=out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--a", nargs="+", required=True, help="side A's rows files (bench/campaign.py --out)")
    ap.add_argument("--b", nargs="+", required=True, help="side B's rows files")
    ap.add_argument("--names", nargs=2, metavar=("A", "B"), help="the sides' names (default: their engines)")
    ap.add_argument("--only", type=int, nargs="*", help="compare only these job indices")
    ap.add_argument("--json", help="write the summary and the paired rows' outcomes here")
    ap.add_argument("--any-campaign", action="store_true",
                    help="compare even when the headers name different campaigns (other than the engine)")
    args = ap.parse_args(argv)
    try:
        ha, ra = read_rows(args.a)
        hb, rb = read_rows(args.b)
        k = first_difference(ha, hb)
        if k is not None and not args.any_campaign:
            raise CompareError(f"the sides are different campaigns ({k}: {str(ha.get(k))[:60]!r} vs "
                               f"{str(hb.get(k))[:60]!r}); fix: rows of the same campaign, or --any-campaign")
        names = tuple(args.names) if args.names else (str(ha.get("engine", "a")), str(hb.get("engine", "b")))
        if names[0] == names[1]:
            names = (names[0] + "_a", names[1] + "_b")
        pairs = pair_rows(ra, rb, args.only)
        if not pairs:
            raise CompareError(f"no job is in both sides ({len(ra)} and {len(rb)} rows; fix: rows of the same jobs)")
    except CompareError as e:
        print(f"campaign_compare: error: {e}", file=sys.stderr)
        return 2
    print_table(pairs, names)
    s = summary(pairs, names)
    print_summary(s, pairs)
    only_one = sorted((set(ra) ^ set(rb)) if args.only is None else set())
    if only_one:
        print(f"\n(not compared, in one side only: {len(only_one)} jobs)")
    if args.json:
        doc = {"summary": s, "jobs": [{"index": p.index, "job": p.job, "rest_curvature": p.rest_curvature,
                                       "agree": p.agree, "exact": p.exact,
                                       names[0]: outcome_detail(p.a), names[1]: outcome_detail(p.b)}
                                      for p in pairs]}
        Path(args.json).write_text(json.dumps(doc, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
