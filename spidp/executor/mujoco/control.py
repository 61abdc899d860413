"""The two controllers of the simulated UR, both on the MuJoCo model of the run.

- ``JointServo``: joint position control for free motion. MuJoCo's position actuators (stiff PD,
  the damping integrated implicitly) track the 125 Hz setpoints, linearly interpolated over the
  physics steps of a cycle, plus inverse-dynamics feed-forward at the reference (the controller
  knows its own arm, and a held object's mass is part of the tool body's).
- ``Admittance``: force_mode and the contact skills as UR's controller runs them, an outer loop
  on the same servo: each control cycle the commanded TCP moves along the compliant axes by the
  force error times a gain (clipped to the speed limit), with the measured contact wrench as the
  force/torque sensor; the other axes follow the commanded motion. Its static contact force is
  the commanded one (the loop integrates the error).
"""
from __future__ import annotations

import math

import numpy as np

from .config import require_mujoco


def full_inertia(mujoco, m, d) -> np.ndarray:
    out = np.zeros((m.nv, m.nv))
    try:
        mujoco.mj_fullM(m, d, out)            # mujoco >= 4
    except TypeError:
        mujoco.mj_fullM(m, out, d.qM)         # mujoco 3.x
    return out


def rotation_error(r_target: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Rotation vector (base frame) that turns ``r`` into ``r_target``."""
    e = r_target @ r.T
    c = max(-1.0, min(1.0, 0.5 * (np.trace(e) - 1.0)))
    w = np.array([e[2, 1] - e[1, 2], e[0, 2] - e[2, 0], e[1, 0] - e[0, 1]])
    angle = math.acos(c)
    s = math.sin(angle)
    if s < 1e-9:
        if c > 0:
            return 0.5 * w
        vals, vecs = np.linalg.eigh(0.5 * (e + e.T))   # 180 degrees: the axis is the +1 eigenvector
        return math.pi * vecs[:, np.argmax(vals)]
    return angle / (2.0 * s) * w


class JointServo:
    def __init__(self, model, data, kp: np.ndarray) -> None:
        self.mujoco = require_mujoco()
        self.model, self.m, self.d = model, model.mj, data
        self.scratch = self.mujoco.MjData(self.m)
        self.rne = np.zeros(self.m.nv)
        self.kp = np.asarray(kp, dtype=float)
        self.mujoco.mj_forward(self.m, self.d)
        inertia = np.diag(full_inertia(self.mujoco, self.m, self.d))[model.dofs]
        self.kv = 2.0 * np.sqrt(self.kp * inertia)      # critically damped at the start configuration
        n = model.dof
        self.m.actuator_gainprm[:n, 0] = self.kp
        self.m.actuator_biasprm[:n, 1] = -self.kp
        self.m.actuator_biasprm[:n, 2] = -self.kv

    def feedforward(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> np.ndarray:
        """Joint torques that make the reference (q, qd, qdd) an exact solution of the free arm
        (recursive Newton-Euler plus the rotor inertia; contacts are not the controller's to
        know), given the servo's own damping (-kv qd)."""
        s, md, mj = self.scratch, self.model, self.mujoco
        s.qpos[md.qpos] = q
        s.qvel[:] = 0.0
        s.qvel[md.dofs] = qd
        s.qacc[:] = 0.0
        s.qacc[md.dofs] = qdd
        mj.mj_kinematics(self.m, s)
        mj.mj_comPos(self.m, s)
        mj.mj_comVel(self.m, s)
        mj.mj_rne(self.m, s, 1, self.rne)
        return self.rne[md.dofs] + self.m.dof_armature[md.dofs] * qdd + self.kv * qd


class Admittance:
    """One compliant phase (force_mode, a contact skill): along the selected axes of ``frame``
    the commanded TCP moves at ``gain * (F_cmd - F_applied)``, clipped to the axis's speed
    limit, where F_applied is what the tool applies to the environment (minus the measured
    contact wrench); the other axes follow the nominal pose. ``gain`` per axis is 0.5 / (k dt)
    with k the servo's own Cartesian stiffness on that axis, so the loop through a rigid
    contact converges in about two cycles without overshoot."""

    def __init__(self, servo: JointServo, q: np.ndarray, frame: np.ndarray, dt: float) -> None:
        self.mujoco = require_mujoco()
        self.servo, self.model, self.m = servo, servo.model, servo.m
        self.frame = np.asarray(frame, dtype=float)                    # 3x3, axes in the base frame
        self.dt = dt
        self.force = np.zeros(6)        # commanded wrench on the environment, frame axes
        self.limit = np.full(6, math.inf)
        self.selected = np.zeros(6, dtype=bool)
        self.offset = np.zeros(6)       # compliant displacement so far, frame axes (m, rad)
        jac = self.jacobian(q)
        t = self._rotate()
        compliance = t @ jac @ np.diag(1.0 / servo.kp) @ jac.T @ t.T      # m/N and rad/Nm of the servo
        self.gain = 0.5 / (np.diag(compliance) ** -1 * dt)

    def _rotate(self) -> np.ndarray:
        t = np.zeros((6, 6))
        t[:3, :3] = t[3:, 3:] = self.frame.T
        return t

    def jacobian(self, q: np.ndarray) -> np.ndarray:
        """TCP Jacobian (6, dof; rows [v; w], base frame) at joints ``q``."""
        s, md = self.servo.scratch, self.model
        s.qpos[md.qpos] = q
        self.mujoco.mj_kinematics(self.m, s)
        self.mujoco.mj_comPos(self.m, s)
        jac = np.zeros((6, self.m.nv))
        self.mujoco.mj_jacSite(self.m, s, jac[:3], jac[3:], md.tcp_site)
        return jac[:, md.dofs]

    def target(self, nominal: np.ndarray, wrench: np.ndarray) -> np.ndarray:
        """The commanded TCP pose of this cycle: ``nominal`` moved by the compliant offset, after
        updating it with the measured ``wrench`` (environment on the tool, at the TCP, base frame)."""
        t = self._rotate()
        applied = -(t @ wrench)
        sel = self.selected
        v = np.clip(self.gain[sel] * (self.force[sel] - applied[sel]), -self.limit[sel], self.limit[sel])
        self.offset[sel] += v * self.dt
        shift = t.T @ self.offset
        out = nominal.copy()
        out[:3, 3] = nominal[:3, 3] + shift[:3]
        angle = float(np.linalg.norm(shift[3:]))
        if angle > 0.0:
            k = shift[3:] / angle
            kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
            out[:3, :3] = (np.eye(3) + math.sin(angle) * kx + (1 - math.cos(angle)) * kx @ kx) @ nominal[:3, :3]
        return out

    def joints(self, q: np.ndarray, pose: np.ndarray) -> np.ndarray:
        """One damped Newton step from ``q`` towards the TCP ``pose`` (the commands move a
        fraction of a millimetre per cycle, so one step per cycle tracks them)."""
        jac = self.jacobian(q)
        s = self.servo.scratch
        site = self.model.tcp_site
        rot = s.site_xmat[site].reshape(3, 3)
        e = np.concatenate((pose[:3, 3] - s.site_xpos[site], rotation_error(pose[:3, :3], rot)))
        return q + jac.T @ np.linalg.solve(jac @ jac.T + 1e-8 * np.eye(6), e)
