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
        """IK of consecutive control steps (n, 4, 4), each batch seeded with the last solution of
        the batch before; ``ok`` is False when a pose has no solution or (``jump``) a joint
        changes by more than ``ik_jump`` in one step (a singularity or a branch switch)."""
        out, ok_all, s = [], True, np.asarray(seed, dtype=float)
        c = self.ik_chunk
        with torch.no_grad():
            for i in range(0, len(poses), c):
                p = torch.as_tensor(poses[i:i + c], dtype=torch.float64)
                q, ok = self.robot.inverse_kinematics(p, torch.as_tensor(s).expand(len(p), -1))
                q = q.numpy()
                ok_all &= bool(ok.all())
                prev = np.concatenate((s[None], q[:-1]))
                if jump:
                    ok_all &= bool(np.abs(q - prev).max() <= self.ik_jump)
                out.append(q)
                s = q[-1]
        return np.concatenate(out), ok_all
