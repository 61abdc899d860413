"""Forward and inverse kinematics as the executor's controller uses them: numpy in and out,
float64, IK per control step seeded from the step before (shared by the interpreter and the
kinematic world)."""
from __future__ import annotations

import numpy as np
import torch


class Kinematics:
    """FK/IK of ``robot`` (its TCP offset and tool included); ``robot`` may be replaced
    (``set_tcp``)."""

    def __init__(self, robot, ik_chunk: int = 48, ik_jump: float = 0.5) -> None:
        self.robot = robot
        self.ik_chunk = int(ik_chunk)    # control steps solved per IK batch (seeded from the batch before)
        self.ik_jump = float(ik_jump)    # rad; a larger joint change in one control step is an IK failure

    def fk(self, q: np.ndarray) -> np.ndarray:
        """TCP poses (..., 4, 4) of joints (..., dof)."""
        with torch.no_grad():
            return self.robot.tcp_pose(torch.as_tensor(q, dtype=torch.float64)).numpy()

    def ik(self, pose: np.ndarray, seed: np.ndarray) -> np.ndarray:
        """The IK solution of one pose nearest ``seed``; RuntimeError when there is none."""
        q, ok = self.ik_batch(pose[None], seed, jump=False)
        if not ok:
            raise RuntimeError("target out of reach (no IK solution)")
        return q[0]

    def ik_batch(self, poses: np.ndarray, seed: np.ndarray, jump: bool = True) -> tuple[np.ndarray, bool]:
        """IK of consecutive control steps (n, 4, 4), each batch of ``ik_chunk`` steps seeded with
        the last solution of the batch before; ``ok`` is False when a pose has no solution or
        (``jump``) a joint changes by more than ``ik_jump`` in one step (a singularity or a branch
        switch).

        Solved in two calls instead of one per batch (a call costs about the same for 48 poses as
        for 300): the last step of every batch seeded with ``seed``, then every step, each batch
        seeded with the first call's solution at the end of the batch before. Where the second
        call ends a batch on that same solution, the next batch had its true seed; from the first
        batch where it does not, the rest is solved again from its true seed. The result is the
        batch-by-batch one exactly (each pose's solution depends only on its own pose and seed)."""
        poses = np.asarray(poses, dtype=float)
        s = np.asarray(seed, dtype=float)
        c, n = self.ik_chunk, len(poses)
        if n <= c:
            q, ok = self._solve(poses, np.broadcast_to(s, (n, len(s))))
        else:
            ends = np.arange(c - 1, n - 1, c)                      # last step of every batch but the final one
            first, _ = self._solve(poses[ends], np.broadcast_to(s, (len(ends), len(s))))
            seeds = np.concatenate((np.broadcast_to(s, (c, len(s))), np.repeat(first, c, axis=0)))[:n]
            q, ok = self._solve(poses, seeds)
            differ = np.flatnonzero((q[ends] != first).any(axis=1))
            if len(differ):
                cut = ends[differ[0]] + 1                          # the first batch whose seed was not its true one
                rest, rest_ok = self.ik_batch(poses[cut:], q[cut - 1], jump=False)
                q, ok = np.concatenate((q[:cut], rest)), ok[:cut].all() & rest_ok
        ok = bool(np.all(ok))
        if jump:
            ok &= bool(np.abs(np.diff(np.concatenate((s[None], q)), axis=0)).max() <= self.ik_jump)
        return q, ok

    def _solve(self, poses: np.ndarray, seeds: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``Robot.inverse_kinematics`` of each pose from its own seed: solutions (n, dof), converged (n,)."""
        with torch.no_grad():
            q, ok = self.robot.inverse_kinematics(torch.as_tensor(poses, dtype=torch.float64),
                                                  torch.tensor(seeds, dtype=torch.float64))
        return q.numpy(), ok.numpy()
