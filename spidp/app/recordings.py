"""Recordings of executed programs as training samples of a learned residual.

A folder of RTDE CSV files (``spidp.executor.rtde``), each with a JSON sidecar of the same stem
listing the statements of interest and their argument values (docs/learned-skills.md); every
such statement becomes a ``spidp.shadow.residual.Sample`` with the skill's prior prediction
from the recorded start state.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from spidp.executor.rtde import read_rtde_csv
from spidp.lang.diagnostics import ConfigError
from spidp.planner.lie import vec_to_pose
from spidp.planner.robot import ELBOW_LIMIT, Robot
from spidp.shadow.residual import Sample, numeric_slots
from spidp.shadow.skill import RobotState, SkillContext, Statement


def _sidecar(csv_path: Path) -> dict:
    side = csv_path.with_suffix(".json")
    if not side.exists():
        raise ConfigError(f"{csv_path}: no sidecar {side.name} with the statements' arguments")
    try:
        data = json.loads(side.read_text())
    except json.JSONDecodeError as exc:
        raise ConfigError(f"{side}: not valid JSON: {exc}") from None
    if not isinstance(data.get("statements"), list):
        raise ConfigError(f"{side}: needs a list 'statements'")
    return data


def _resample(t: np.ndarray, x: np.ndarray, at: np.ndarray) -> np.ndarray:
    return np.stack([np.interp(at, t, x[:, i]) for i in range(x.shape[1])], -1)


def load_samples(data_dir: str | Path, skill, skill_name: str, robot=None, samples: int = 16) -> list[Sample]:
    """Every statement named ``skill_name`` in the recordings of ``data_dir``, with the prior's
    prediction from the recorded start state and arguments (``samples`` time steps)."""
    data_dir = Path(data_dir)
    if not data_dir.is_dir():
        raise ConfigError(f"{data_dir}: no such data folder")
    files = sorted(data_dir.glob("*.csv"))
    if not files:
        raise ConfigError(f"{data_dir}: no recordings (*.csv with a .json sidecar)")
    base_robot = robot or Robot.ur5(elbow_limit=ELBOW_LIMIT)
    slots = numeric_slots(skill, skill_name)
    out: list[Sample] = []
    for f in files:
        side = _sidecar(f)
        rec = read_rtde_csv(f)
        rob = base_robot
        if side.get("tcp") is not None:
            rob = rob.with_tcp(vec_to_pose(torch.tensor(side["tcp"], dtype=torch.float64)))
        task = dict(side.get("task", {}))
        for st in side["statements"]:
            if st.get("name") != skill_name:
                continue
            if "rows" in st:
                lo, hi = int(st["rows"][0]), int(st["rows"][1])
                rows = np.arange(lo, hi + 1)
            else:
                rows = np.nonzero(rec.statement == int(st["record"]))[0]
            if len(rows) == 0:
                continue
            first, last = int(rows[0]), int(rows[-1])
            prev = first - 1 if first > 0 else None
            q0 = rec.q[prev] if prev is not None else np.asarray(side.get("start_q", rec.q[first]), dtype=float)
            t0 = rec.timestamp[prev] if prev is not None else rec.timestamp[first] - float(side.get("dt", 0.008))
            p0 = rec.tcp[prev, :3] if prev is not None else rec.tcp[first, :3]
            duration = float(rec.timestamp[last] - t0)
            success = float(st.get("success", bool(rec.success[last])))
            args = {k: st["args"][k] for k in slots if k in st.get("args", {})}
            missing = [k for k in slots if k not in args]
            if missing:
                raise ConfigError(f"{f.with_suffix('.json')}: statement {skill_name} lacks argument(s) "
                                  f"{', '.join(missing)}")
            ctx = SkillContext(robot=rob, task=task, samples=samples, generator=torch.Generator().manual_seed(0))
            state = RobotState(torch.as_tensor(q0, dtype=torch.float64)[None])
            targs = {k: ctx.tensor(v) for k, v in args.items()}
            with torch.no_grad():
                prior = skill.forward(Statement(int(st.get("index", 0)), skill_name, int(st.get("line", 0))),
                                      targs, state, ctx)
            n = prior.tcp.shape[1]
            tr = np.concatenate(([0.0], rec.timestamp[rows] - t0))
            pos = np.concatenate((p0[None], rec.tcp[rows, :3]))
            wr = np.concatenate((rec.force[rows[:1]], rec.force[rows]))
            at = np.linspace(0.0, duration, n)
            out.append(Sample(f.name, skill_name, args, prior, np.asarray(p0, dtype=float),
                              _resample(tr, pos, at), _resample(tr, wr, at), duration, success))
    return out
