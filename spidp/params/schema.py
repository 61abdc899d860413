"""What a config file may hold: every table and key, checked before any work starts.

A typo must not silently change a run (``[robot] strat = [...]`` would otherwise leave the
default start pose in place), so every key is known here with a check of its value; an unknown
one is an error at its line with the nearest known name. Tables whose keys are names chosen by
the user (``[objective]`` weights, ``[plan]`` statements, ``[params.*]``, ``[skills.map.*]``) get
their names checked where the names are known (the job, the mapping layer).
"""
from __future__ import annotations

import difflib
import math
from typing import Any, Callable

from spidp.lang.diagnostics import Problems
from spidp.lang.tomlpos import TomlFile

Check = Callable[[Any], str | None]   # value -> what is wrong with it, or None


def _number(lo: float = -math.inf, hi: float = math.inf, lo_open: bool = False) -> Check:
    def check(v: Any) -> str | None:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            return f"must be a number, got {v!r}"
        if not math.isfinite(v):
            return f"must be finite, got {v!r}"
        if v < lo or (lo_open and v <= lo) or v > hi:
            left = "(" if lo_open else "["
            return f"must be in {left}{lo:g}, {hi:g}], got {v!r}"
        return None
    return check


def _integer(lo: int = -2**63, hi: int = 2**63) -> Check:
    def check(v: Any) -> str | None:
        if isinstance(v, bool) or not isinstance(v, int):
            return f"must be an integer, got {v!r}"
        if not lo <= v <= hi:
            return f"must be at least {lo}, got {v!r}" if v < lo else f"must be at most {hi}, got {v!r}"
        return None
    return check


def _string(v: Any) -> str | None:
    return None if isinstance(v, str) and v else f"must be a non-empty string, got {v!r}"


def _numbers(n: int | None = None) -> Check:
    def check(v: Any) -> str | None:
        if not isinstance(v, list) or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v):
            return f"must be a list of numbers, got {v!r}"
        if not all(math.isfinite(x) for x in v):
            return f"must hold finite numbers, got {v!r}"
        if n is not None and len(v) != n:
            return f"must hold {n} numbers, got {len(v)}"
        return None
    return check


def _table(v: Any) -> str | None:
    return None if isinstance(v, dict) else f"must be a table, got {v!r}"


def _strings(v: Any) -> str | None:
    if not isinstance(v, list) or not all(isinstance(x, str) for x in v):
        return f"must be a list of strings, got {v!r}"
    return None


def _boolean(v: Any) -> str | None:
    return None if isinstance(v, bool) else f"must be true or false, got {v!r}"


def _anything(v: Any) -> str | None:
    return None


#: table -> key -> check (``None`` for a table with user-chosen keys, checked elsewhere)
SCHEMA: dict[str, dict[str, Check] | None] = {
    "scene": {"file": _string},
    "robot": {"model": _string, "start": _numbers(), "tcp": _numbers(6), "tool": _table},
    "optimizer": {"iterations": _integer(0), "lr": _number(0.0, lo_open=True), "patience": _integer(1),
                  "starts": _integer(1), "seed": _integer(), "min_improvement": _number(0.0),
                  "cpu_threads": _integer(1)},
    "planner": {"qc": _number(0.0, lo_open=True), "sigma_obs": _number(0.0, lo_open=True),
                "epsilon": _number(0.0), "waypoints": _integer(2, 1000), "sigma_demo": _number(0.0, lo_open=True),
                "r0": _number(0.0, 1.0, lo_open=True), "j_max": _integer(1)},
    "check": {"accept": _strings, "tolerance": _number(0.0, lo_open=True), "restart": _boolean,
              "require_certified": _boolean, "max_paths": _integer(1), "max_iterations": _integer(1)},
    "objective": None,
    "plan": None,
    "task": None,
    "skills": {"map": _table, "residual": _table},
    "params": None,
}

PLAN_KEYS: dict[str, Check] = {"demo": _string, "waypoints": _integer(2, 1000), "tolerance": _number(0.0, lo_open=True)}


def nearest(name: str, known: list[str] | tuple[str, ...] | set[str]) -> str:
    """A ``did you mean`` note, or the list of known names."""
    close = difflib.get_close_matches(name, list(known), n=1, cutoff=0.6)
    if close:
        return f"did you mean {close[0]!r}?"
    return "known: " + ", ".join(sorted(known))


def check_tables(raw: dict[str, Any], doc: TomlFile, problems: Problems) -> None:
    """Every top-level table and every key of the fixed-key tables is known and well-formed.
    Each problem goes to ``problems`` at its line, and what is wrong is dropped from ``raw``, so
    the rest of the config can still be checked in the same run."""
    for table in list(raw):
        value = raw[table]
        if table not in SCHEMA:
            problems.add(doc.error(f"unknown table [{table}]", (table,), [nearest(table, SCHEMA)]))
            del raw[table]
            continue
        if not isinstance(value, dict):
            problems.add(doc.error(f"[{table}] must be a table, got {value!r}", (table,)))
            del raw[table]
            continue
        keys = SCHEMA[table]
        if keys is None:
            continue
        value = raw[table] = dict(value)
        for key in list(value):
            if key not in keys:
                problems.add(doc.error(f"[{table}] has no key {key!r}", (table, key), [nearest(key, keys)]))
                del value[key]
                continue
            problem = keys[key](value[key])
            if problem:
                problems.add(doc.error(f"[{table}] {key} {problem}", (table, key)))
                del value[key]
    weights = raw.get("objective", {})
    for weight_name in list(weights):
        problem = _number()(weights[weight_name])
        if problem:
            problems.add(doc.error(f"[objective] {weight_name} {problem}", ("objective", weight_name)))
            del weights[weight_name]
    plan = raw.get("plan", {})
    for ref in list(plan):
        opts = plan[ref]
        if not isinstance(opts, dict):
            problems.add(doc.error(f"[plan] {ref!r} must be a table like {{ demo = \"demo.csv\" }}", ("plan", ref)))
            del plan[ref]
            continue
        for key in list(opts):
            if key not in PLAN_KEYS:
                problems.add(doc.error(f"[plan] {ref!r} has no option {key!r}", ("plan", ref, key),
                                       [nearest(key, PLAN_KEYS)]))
                del opts[key]
                continue
            problem = PLAN_KEYS[key](opts[key])
            if problem:
                problems.add(doc.error(f"[plan] {ref!r}: {key} {problem}", ("plan", ref, key)))
                del opts[key]
