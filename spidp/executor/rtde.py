"""RTDE-style CSV recordings of a run: the columns ur_rtde's ``RTDEReceiveInterface`` /
``record_data`` writes on a real UR (``timestamp``, ``actual_q_0..5``, ``actual_TCP_pose_0..5``,
``actual_TCP_force_0..5``), plus spidp's own columns: ``spidp_statement`` (index of the
executed statement the sample belongs to, into ``Execution.statements``), ``spidp_line`` (its
source line), ``spidp_success`` (1 while that statement has not failed, 0 on the samples of a
failed one) and ``spidp_eos`` (1 on the last sample of each statement: end of statement)."""
from __future__ import annotations

import csv
import os
from dataclasses import dataclass

import numpy as np

RTDE_COLUMNS = (["timestamp"] + [f"actual_q_{i}" for i in range(6)] + [f"actual_TCP_pose_{i}" for i in range(6)]
                + [f"actual_TCP_force_{i}" for i in range(6)])
SPIDP_COLUMNS = ["spidp_statement", "spidp_line", "spidp_success", "spidp_eos"]
COLUMNS = RTDE_COLUMNS + SPIDP_COLUMNS


@dataclass
class Recording:
    timestamp: np.ndarray     # (N,)
    q: np.ndarray             # (N, 6)
    tcp: np.ndarray           # (N, 6)
    force: np.ndarray         # (N, 6)
    statement: np.ndarray     # (N,) int, -1 where unknown (a plain ur_rtde file)
    line: np.ndarray          # (N,) int
    success: np.ndarray       # (N,) bool
    eos: np.ndarray           # (N,) bool


def write_rtde_csv(path: str | os.PathLike[str], execution) -> None:
    """Write an ``Execution`` (spidp.executor) as an RTDE-style CSV, one row per control step."""
    stmts = execution.statements
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(COLUMNS)
        for k in range(len(execution.t)):
            s = int(execution.statement[k])
            rec = stmts[s] if 0 <= s < len(stmts) else None
            row = [repr(float(execution.t[k]))]
            row += [repr(float(x)) for x in execution.q[k]]
            row += [repr(float(x)) for x in execution.tcp[k]]
            row += [repr(float(x)) for x in execution.force[k]]
            row += [s, rec.line if rec else -1, int(rec.success) if rec else 1, int(bool(execution.eos[k]))]
            w.writerow(row)


def read_rtde_csv(path: str | os.PathLike[str]) -> Recording:
    """Read an RTDE-style CSV (ours, or one recorded with ur_rtde: the spidp columns are then
    absent and filled with -1 / success 1 / eos 0). Column order does not matter."""
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    if not rows:
        raise ValueError(f"{path}: empty file")
    head = [h.strip() for h in rows[0]]
    missing = [c for c in RTDE_COLUMNS if c not in head]
    if missing:
        raise ValueError(f"{path}: missing RTDE columns {', '.join(missing)}")
    data = rows[1:]
    col = {h: i for i, h in enumerate(head)}

    def floats(names):
        return np.array([[float(r[col[n]]) for n in names] for r in data], dtype=float).reshape(len(data), len(names))

    def ints(name, default):
        if name not in col:
            return np.full(len(data), default, dtype=int)
        return np.array([int(float(r[col[name]])) for r in data], dtype=int)

    return Recording(floats(["timestamp"])[:, 0], floats([f"actual_q_{i}" for i in range(6)]),
                     floats([f"actual_TCP_pose_{i}" for i in range(6)]),
                     floats([f"actual_TCP_force_{i}" for i in range(6)]),
                     ints("spidp_statement", -1), ints("spidp_line", -1),
                     ints("spidp_success", 1).astype(bool), ints("spidp_eos", 0).astype(bool))
