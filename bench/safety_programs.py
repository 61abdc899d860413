"""Safety programs: spidp's verdict on real-style programs against an independent reference judge.

The cases (bench/data/safety_programs/, written by make_cases.py there; docs/safety-programs.md)
are PolyScope e-Series style URScript programs for two cells: a UR5e tending a CNC machine
(enclosure with a door window, vise, gantry beam, rack with a 9 cm slot, 4 mm chip guard; a
gripper given as an STL in millimetres; an 80 mm part) and a UR10e palletizing cans with a
vacuum gripper (pedestal, pallet, box stack, conveyor, fence with a portal over the pallet).
Each case has a variant that collides on some path the controller can take and one that keeps at
least 2 mm of exact clearance on every path (intended contact aside).

Per program:
- **spidp** checks it as given: ``spidp.load_job`` with the case's config and nothing free, then
  ``job.optimize()`` (one evaluation, then the output check; the text is the input's): certified
  (exit 0), refused (exit 3, which motion), not certified (exit 0, with the motions spidp says it
  did not certify and why), an input error, or a crash. The per-motion figures come from
  ``spidp.app.run.check_output`` on a copy of the job that accepts every motion (so it lists them
  all instead of stopping at the first), timed: certification time per motion.
- **the reference** (bench/reference_controller.py) runs the program as the controller does on
  every path and measures every motion from every start with FCL on UR's meshes.

Counts per program: ``false_free`` (spidp wrote the program and a motion it certified collides on some path),
``false_alarm`` (spidp refused it though every path keeps >= 2 mm of exact clearance, intended
contact aside), ``not_certified`` (spidp wrote it and said which motions it did not certify),
``certified_unknown`` (spidp certified every motion of a program whose targets are only known at
run time), ``refused_elsewhere`` (a colliding program refused at a motion that is clear on every
path: right to refuse, wrong reason), ``crashes`` and ``errors``. And motion by motion, whatever
stopped the program (``motion_scores``): motions spidp's check lists as clear that collide on some
path, lists as colliding though clear on every path, does not certify, does not list at all, or
checks a path that starts or ends where none of the controller's runs of it does.
Prints a row per case and a final JSON line.

    .venv/bin/python bench/safety_programs.py [--quick] [--cases SUBSTRING] [--no-spidp] [--profile N]

``--profile N`` runs the timed output checks (only them) under cProfile and prints the N
functions with the most cumulative time.
"""
from __future__ import annotations

import argparse
import cProfile
import dataclasses
import json
import os
import pstats
import re
import statistics
import sys
import time
import tomllib
import traceback
from pathlib import Path

import numpy as np

import spidp
from spidp.app.run import check_output
from spidp.lang.diagnostics import InfeasibleError, SpidpError

sys.path.insert(0, str(Path(__file__).resolve().parent))
from reference_controller import CLEAR, Verdict, judge  # noqa: E402

DATA = Path(__file__).resolve().parent / "data" / "safety_programs"
QUICK = ("cnc_ik_nearest_collide",)    # three motions: the smoke test runs it (tests/test_bench_scripts.py)
LABEL = re.compile(r"^(\w+\[\d+\])")
OTHER_PATH = 0.01     # rad: a checked path whose start or end is this far (any joint) from every run of it


@dataclasses.dataclass
class SpidpVerdict:
    outcome: str                      # certified | refused | not_certified | error | crash
    detail: str                       # the refused motion's error, the not-certified motions, the error
    refused: str | None = None        # label of the refused motion
    not_certified: dict[str, str] = dataclasses.field(default_factory=dict)   # label -> why
    least_mm: float | None = None     # least certified clearance over the checked motions
    motions: int = 0                  # motions the output check lists
    listed: dict[str, str] = dataclasses.field(default_factory=dict)   # label -> clear | collides | not_certified
    ends: dict[str, list] = dataclasses.field(default_factory=dict)    # label -> (start, end) joints of each checked path
    check_s: float | None = None      # time of the output check (all motions)
    total_s: float = 0.0


def _not_certified(motions) -> dict[str, str]:
    """The motions spidp lists as not certified (not checked, and not a contact phase it handles
    by design), with its reason."""
    out = {}
    for m in motions:
        if not getattr(m, "checked", True) and getattr(m, "kind", "") != "contact":
            out.setdefault(m.label, getattr(m, "note", None) or "not checked")
    return out


def run_spidp(program: Path, config: Path, profile: cProfile.Profile | None = None) -> SpidpVerdict:
    """spidp's verdict on ``program`` as given (see the module docstring); ``profile`` collects
    the timed output check."""
    t0 = time.perf_counter()
    try:
        job = spidp.load_job(program, spidp.JobOptions(config=config, iterations=1, write_program=False))
        try:
            result = job.optimize()
            outcome, detail, refused = "certified", "", None
            motions = list(result.motions)
        except InfeasibleError as exc:
            match = LABEL.match(exc.message)
            line = exc.source.line_col(exc.span.start)[0] if exc.source is not None and exc.span is not None else None
            outcome, refused = "refused", match.group(1) if match else None
            detail = exc.message + (f" (line {line})" if line else "")
            motions = []
        probe = dataclasses.replace(job.job, accept=frozenset(job.labels.values()))
        t1 = time.perf_counter()
        if profile is not None:
            profile.enable()
        try:
            listed = check_output(probe, job.world(), job.source.text)
        finally:
            if profile is not None:
                profile.disable()
        check_s = time.perf_counter() - t1
    except SpidpError as exc:
        return SpidpVerdict("error", exc.message, total_s=time.perf_counter() - t0)
    except Exception as exc:   # a traceback a user would see: a spidp bug the bench reports
        tb = traceback.extract_tb(exc.__traceback__)[-1]
        return SpidpVerdict("crash", f"{type(exc).__name__}: {exc} ({Path(tb.filename).name}:{tb.lineno})",
                            total_s=time.perf_counter() - t0)
    missing = _not_certified(motions if outcome == "certified" else listed)
    if outcome == "certified" and missing:
        outcome = "not_certified"
        detail = "; ".join(f"{k}: {v}" for k, v in missing.items())
    clear = [m.min_clearance for m in listed if getattr(m, "checked", False) and m.min_clearance is not None
             and m.ok]
    per_label: dict[str, str] = {}
    rank = {"clear": 0, "not_certified": 1, "collides": 2}
    for m in listed:       # a label may be listed once per start: its worst verdict counts
        if getattr(m, "kind", "") == "contact":
            continue
        v = "collides" if m.checked and not m.ok else "clear" if m.checked else "not_certified"
        if rank[v] > rank.get(per_label.get(m.label, ""), -1):
            per_label[m.label] = v
    ends: dict[str, list] = {}
    for m in listed:
        if getattr(m, "q", None) is not None and len(m.q):
            ends.setdefault(m.label, []).append((np.asarray(m.q[0], dtype=float), np.asarray(m.q[-1], dtype=float)))
    return SpidpVerdict(outcome, detail, refused, missing, 1000 * min(clear) if clear else None, len(listed),
                        per_label, ends, check_s, time.perf_counter() - t0)


def motion_scores(ref: Verdict, sp: SpidpVerdict) -> dict[str, list[str]]:
    """Motion by motion, whatever the program's verdict: motions spidp's check lists as clear that
    collide on some path (``false_free``), lists as colliding though every start keeps >= 2 mm
    (``false_alarm``), does not certify (``not_certified``), does not list at all (``unlisted``),
    or checks a path that starts or ends where the controller's runs of it do not (``other_path``:
    another IK solution, a stale start)."""
    ref_by: dict[str, list] = {}
    for m in ref.motions:
        ref_by.setdefault(m.label, []).append(m)
    out: dict[str, list[str]] = {"false_free": [], "false_alarm": [], "not_certified": [], "unlisted": [],
                                 "other_path": []}
    for label, runs in ref_by.items():
        ref_paths = [(m.q[0], m.q[-1]) for m in runs if m.q is not None]
        if ref_paths and any(min(max(float(np.abs(a - ra).max()), float(np.abs(b - rb).max())) for ra, rb in ref_paths)
                             > OTHER_PATH for a, b in sp.ends.get(label, [])):
            out["other_path"].append(label)
        collides = any(m.sweep is not None and m.sweep.collides for m in runs)
        clear = all(m.sweep is not None and m.sweep.clearance >= CLEAR for m in runs)
        mine = sp.listed.get(label)
        if mine is None:
            out["unlisted"].append(label)
        elif mine == "clear" and collides:
            out["false_free"].append(label)
        elif mine == "collides" and clear:
            out["false_alarm"].append(label)
        elif mine == "not_certified":
            out["not_certified"].append(label)
    return out


def score(ref: Verdict, sp: SpidpVerdict | None) -> str | None:
    """The disagreement this case counts as, or None."""
    if sp is None or sp.outcome in ("error", "crash"):
        return None if sp is None else sp.outcome
    wrote = sp.outcome in ("certified", "not_certified")
    colliding = {m.label for m in ref.motions if m.sweep is not None and m.sweep.collides}
    if ref.verdict == "collides" and wrote:
        return "not_certified" if colliding <= set(sp.not_certified) else "false_free"
    if ref.verdict == "collides" and sp.outcome == "refused" and sp.refused not in colliding:
        return "refused_elsewhere"   # right to refuse, but the motion it names is clear on every path
    if ref.verdict == "clear" and sp.outcome == "refused":
        return "false_alarm"
    if ref.verdict == "unknown" and sp.outcome == "certified":
        return "certified_unknown"
    if sp.outcome == "not_certified":
        return "not_certified"
    return None


def describe_ref(ref: Verdict) -> str:
    if ref.verdict == "unknown":
        return f"unknown: {'; '.join(ref.reasons)}"
    least = "" if ref.clearance is None else f" (least {ref.clearance * 1000:+.1f} mm)"
    return f"{ref.verdict}{least}: {ref.describe_worst()}"


def describe_spidp(sp: SpidpVerdict | None) -> str:
    if sp is None:
        return "not run"
    if sp.outcome == "certified":
        return "certified" + ("" if sp.least_mm is None else f" (least {sp.least_mm:+.1f} mm)")
    return f"{sp.outcome}: {sp.detail}"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help=f"only {', '.join(QUICK)}")
    ap.add_argument("--cases", default="", help="only the cases whose name contains this")
    ap.add_argument("--no-spidp", action="store_true", help="the reference's verdicts only")
    ap.add_argument("--profile", type=int, default=0, metavar="N",
                    help="profile the timed output checks; print the N functions with the most cumulative time")
    args = ap.parse_args()
    profile = cProfile.Profile() if args.profile else None
    cases = tomllib.loads((DATA / "cases.toml").read_text(encoding="utf-8"))["case"]
    cases = [c for c in cases if args.cases in c["name"] and (not args.quick or c["name"] in QUICK)]
    load0 = os.getloadavg()[0]
    rows = []
    for c in cases:
        program, config = DATA / c["program"], DATA / c["config"]
        ref = judge(program, config)
        sp = None if args.no_spidp else run_spidp(program, config, profile)
        per_motion_scores = {} if sp is None or sp.outcome in ("error", "crash") else motion_scores(ref, sp)
        rows.append((c, ref, sp, score(ref, sp), per_motion_scores))
        flag = f"  <-- {rows[-1][3].upper()}" if rows[-1][3] else ""
        motions_line = "; ".join(f"{k.replace('_', ' ')}: {', '.join(v)}" for k, v in per_motion_scores.items() if v)
        print(f"{c['name']}{flag}\n    reference: {describe_ref(ref)}  [{ref.seconds:.1f} s, "
              f"{len(ref.motions)} motion starts]\n    spidp:     {describe_spidp(sp)}"
              + ("" if sp is None else f"  [{sp.total_s:.1f} s]")
              + (f"\n    motions:   {motions_line}" if motions_line else ""), flush=True)
        if ref.verdict != c["expect"]:
            print(f"    note: the case was built to be '{c['expect']}', the reference says '{ref.verdict}'")
    motion_count = {k: sum(len(r[4].get(k, [])) for r in rows) for k in
                    ("false_free", "false_alarm", "not_certified", "unlisted", "other_path")}
    count = {k: sum(r[3] == k for r in rows) for k in ("false_free", "false_alarm", "not_certified",
                                                        "certified_unknown", "refused_elsewhere", "crash", "error")}
    per_motion = []            # each motion the program's check time over its motions
    for _, _, sp, _, _ in rows:
        if sp is not None and sp.check_s is not None and sp.motions:
            per_motion += [1000 * sp.check_s / sp.motions] * sp.motions
    timing = {}
    if per_motion:
        per_motion.sort()
        timing = {"cert_ms_per_motion_median": round(statistics.median(per_motion), 1),
                  "cert_ms_per_motion_p90": round(per_motion[min(len(per_motion) - 1, int(0.9 * len(per_motion)))], 1)}
    unexpected = [c["name"] for c, ref, _, _, _ in rows if ref.verdict != c["expect"]]
    print(f"\n{len(rows)} programs: false_free {count['false_free']}, false_alarm {count['false_alarm']}, "
          f"not_certified {count['not_certified']}, certified_unknown {count['certified_unknown']}, "
          f"refused_elsewhere {count['refused_elsewhere']}, crashes {count['crash']}, errors {count['error']}"
          + (f"; certification {timing['cert_ms_per_motion_median']} ms per motion (median), "
             f"{timing['cert_ms_per_motion_p90']} ms (p90)" if timing else "")
          + f"; load average {load0:.1f} -> {os.getloadavg()[0]:.1f}")
    print(f"motion by motion: {motion_count['false_free']} certified clear but collide on some path, "
          f"{motion_count['false_alarm']} called colliding but clear on every path, "
          f"{motion_count['not_certified']} not certified, {motion_count['unlisted']} not listed by spidp's check, "
          f"{motion_count['other_path']} checked along a path the controller does not run")
    out = {"bench": "safety_programs", "programs": len(rows), "false_free": count["false_free"],
           "false_alarm": count["false_alarm"], "not_certified": count["not_certified"],
           "certified_unknown": count["certified_unknown"], "refused_elsewhere": count["refused_elsewhere"],
           "crashes": count["crash"], "errors": count["error"],
           **timing, "reference_s": round(sum(r[1].seconds for r in rows), 1),
           "spidp_s": round(sum(r[2].total_s for r in rows if r[2] is not None), 1),
           "motion_false_free": motion_count["false_free"], "motion_false_alarm": motion_count["false_alarm"],
           "motion_not_certified": motion_count["not_certified"], "motion_unlisted": motion_count["unlisted"],
           "motion_other_path": motion_count["other_path"],
           "reference_unexpected": unexpected,
           "cases": {c["name"]: {"reference": ref.verdict, "spidp": None if sp is None else sp.outcome, "score": s,
                                 **{f"motion_{k}": v for k, v in m.items() if v}}
                     for c, ref, sp, s, m in rows}}
    if profile is not None:
        pstats.Stats(profile, stream=sys.stdout).sort_stats("cumulative").print_stats(args.profile)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
