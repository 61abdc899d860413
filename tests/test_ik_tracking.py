"""Kinematics.ik_batch (the controller's IK of TCP lines, control step by control step) solves in
two calls what was a call per batch: the same solutions, bit for bit, as the batch-by-batch loop."""
from __future__ import annotations

import numpy as np
import torch

from spidp.executor.ik_tracking import Kinematics
from spidp.planner.robot import Robot
from spidp.planner.scene import rotvec_to_matrix

SEED = np.array([0.3, -1.6, 1.7, -1.67, -1.57, 0.0])


def _batch_by_batch(kin: Kinematics, poses: np.ndarray, seed: np.ndarray) -> tuple[np.ndarray, bool]:
    """The definition: each batch of ``ik_chunk`` steps seeded with the last solution before it."""
    out, ok_all, s = [], True, seed
    for i in range(0, len(poses), kin.ik_chunk):
        with torch.no_grad():
            p = torch.as_tensor(poses[i:i + kin.ik_chunk])
            q, ok = kin.robot.inverse_kinematics(p, torch.as_tensor(s).expand(len(p), -1))
        q = q.numpy()
        ok_all &= bool(ok.all()) and bool(np.abs(np.diff(np.concatenate((s[None], q)), axis=0)).max() <= kin.ik_jump)
        out.append(q)
        s = q[-1]
    return np.concatenate(out), ok_all


def _line(robot: Robot, turns: float, n: int) -> np.ndarray:
    """n TCP poses from SEED's: 12 cm along x while turning ``turns`` about the tool axis."""
    start = robot.tcp_pose(torch.as_tensor(SEED)).numpy()
    poses = np.repeat(start[None], n, axis=0)
    for k, s in enumerate(np.linspace(0.0, 1.0, n)):
        poses[k, :3, 3] += (0.12 * s, 0.0, 0.0)
        poses[k, :3, :3] = start[:3, :3] @ rotvec_to_matrix([0.0, 0.0, 2 * np.pi * turns * s])
    return poses


def test_two_calls_give_the_batch_by_batch_solutions(monkeypatch):
    robot = Robot.ur5()
    kin = Kinematics(robot, ik_chunk=48, ik_jump=0.5)
    calls = []
    solve = kin._solve
    monkeypatch.setattr(kin, "_solve", lambda poses, seeds: calls.append(len(poses)) or solve(poses, seeds))
    for turns, n, least_calls in ((0.0, 300, 2), (0.9, 300, 3), (0.0, 30, 1)):
        calls.clear()
        poses = _line(robot, turns, n)
        q, ok = kin.ik_batch(poses, SEED)
        ref_q, ref_ok = _batch_by_batch(kin, poses, SEED)
        assert ok == ref_ok and ok
        assert np.array_equal(q, ref_q)
        # one call for a single batch; a turn of the wrist past half a turn from the seed: the
        # first call's batch ends wrap, and the rest is solved again from the true seed
        assert len(calls) >= least_calls and (n > kin.ik_chunk or len(calls) == 1), calls
