"""Shadow skills for motions: URScript movej/movel/movep and the pseudocode MoveArm family.

Semantics (documented in docs/skills.md):
- movej: joint-space move; the target is a joint vector or a pose (solved by IK from the
  current configuration). Duration follows UR's trapezoidal profile on the leading joint's
  distance with ``v`` (rad/s) and ``a`` (rad/s^2), ``v`` capped so that no joint (all moving
  in sync) exceeds the robot's ``max_velocity``; ``t > 0`` overrides it.
- movel / movep: straight TCP line; duration from the TCP distance with ``v`` (m/s) and ``a``
  (m/s^2). The predicted TCP samples lie on the line; the joint samples interpolate the start
  and end configurations (an approximation of the controller's Cartesian interpolation).
- A blend radius ``r > 0`` lets the robot pass the target without stopping: the saved time is
  modelled as ``v/(2a) * (1 - exp(-r a / v^2))``, at most the deceleration phase. ``r`` is a TCP
  distance; a joint move takes it in leading-joint radians (``r`` times the move's joint distance
  per metre of TCP travel), so the formula never mixes metres with rad/s.
- movel / movep / Approach / Transfer / Depart are never faster than their slowest joint allows:
  the duration is at least ``max_j |dq_j| / vmax_j`` of the robot model.
- MoveArm / Approach / Transfer / Depart: MoveArm moves in joint space (``v`` in rad/s and
  ``a`` in rad/s^2 of the leading joint, movej's defaults 1.05 / 1.4) and plans by default;
  Approach, Depart and Transfer move the tool linearly (m/s, m/s^2) unless planned.
  ``offset = d`` stops d back from the target along the target's tool z axis (above it, for a
  tool pointing down); ``Depart(offset=d)`` without a target moves d back along the tool z axis
  from the current pose. ``blend`` is the blend radius (URScript ``r``). A planned motion goes
  through DGPMP2-ND with the scene, the held object and an optional demonstration (the
  ``demonstration`` argument: a CSV file of TCP poses, or joint configurations; the
  ``waypoints`` argument sets the number of planner waypoints; annotation/``[plan]`` options
  win). A demonstration makes the motion planned unless ``planned=false`` is given. The
  gradient of the planned path reaches the target pose through the planner.
"""
from __future__ import annotations

import torch
from torch import Tensor

from spidp.motion import (cycles, joint_chain, line_blend_time, path_clearance, plan_motion, remembered,
                          rotation_error, sample_count, so3_exp, so3_log, synchronized_speed, tcp_positions,
                          trapezoid_duration, trapezoid_fraction)
from spidp.robot import Robot, collision_free, solve_ik
from spidp.signatures import default_table
from spidp.skill import RobotState, ShadowSkill, SkillContext, SkillOutput, Statement, hold

_TABLE = default_table()


def _is_pose(value: Tensor) -> bool:
    return value.dim() >= 2 and tuple(value.shape[-2:]) == (4, 4)


def back_off(pose: Tensor, d: Tensor) -> Tensor:
    """The poses (K, 4, 4) moved by d (K,) back along their own tool z axis: ``pose @ trans(0, 0, -d)``."""
    out = pose.clone()
    out[:, :3, 3] = pose[:, :3, 3] - d[:, None] * pose[:, :3, 2]
    return out


def track_line(robot: Robot, poses: Tensor, seed: Tensor, steps: int = 3) -> Tensor:
    """Joints (K, M, dof) reaching the TCP ``poses`` (K, M, 4, 4) of a line, as the controller
    tracks it by IK: Gauss-Newton steps from ``seed`` (the joint-linear interpolation of the line's
    end configurations, on the branch the robot is on). Differentiable in the poses and the seed."""
    q = seed
    eye = 1e-9 * torch.eye(robot.dof, dtype=q.dtype, device=q.device)
    for _ in range(steps):
        tcp, jac = robot.tcp_jacobian(q)
        e = torch.cat((poses[..., :3, 3] - tcp[..., :3, 3],
                       rotation_error(tcp[..., :3, :3], poses[..., :3, :3])), -1)
        jt = jac.transpose(-1, -2)
        q = q + torch.linalg.solve(jt @ jac + eye, (jt @ e.unsqueeze(-1))).squeeze(-1)
    return q


def _interp_pose(t0: Tensor, t1: Tensor, frac: Tensor) -> Tensor:
    """Poses on the straight line from t0 to t1 (K,4,4) at fractions (K, N): linear position,
    geodesic rotation."""
    p = t0[:, None, :3, 3] + frac[..., None] * (t1[:, None, :3, 3] - t0[:, None, :3, 3])
    delta = so3_log(t1[:, :3, :3] @ t0[:, :3, :3].transpose(-1, -2))          # (K, 3)
    rot = so3_exp(frac[..., None] * delta[:, None, :]) @ t0[:, None, :3, :3]
    out = t0[:, None].expand(-1, frac.shape[1], 4, 4).clone()
    out[..., :3, :3] = rot
    out[..., :3, 3] = p
    return out


class _Motion(ShadowSkill):
    """Common machinery: resolve the target to joints, time the move, sample it, plan if asked."""

    target_slot = "q"
    joint_space = True       # duration from joint distance (rad) instead of TCP distance (m)
    plans_by_default = False

    def forward(self, stmt: Statement, args, state: RobotState, ctx: SkillContext) -> SkillOutput:
        robot = ctx.robot
        k = state.q.shape[0]
        offset = args.get("offset")
        if self.target_slot not in args and self._target_optional() and offset is not None:
            # Depart(offset=d) without a target: back along the tool z axis from where the robot is.
            target = robot.tcp_pose(state.q)
        else:
            target = args.get(self.target_slot)
        if target is None:
            # A target computed at run time (pose_trans(...), get_actual_tcp_pose()) cannot be predicted:
            # the statement is kept in place with no motion and no time, and the report says so.
            return self._stay(state, ctx)
        pose, seed = None, state.q
        if _is_pose(target):
            pose = target.expand(k, 4, 4)
        elif offset is not None:
            seed = target.expand(k, robot.dof)
            pose = robot.tcp_pose(seed)       # a joint target backed off along its tool z: solve by IK
        if pose is not None and offset is not None:
            pose = back_off(pose, ctx.tensor(offset).reshape(-1).expand(k))
        qnear = args.get("qnear")
        if pose is not None and qnear is not None:
            # get_inverse_kin(x, qnear=q): the controller takes the solution nearest q, colliding or not
            q1 = solve_ik(robot, pose, ctx.tensor(qnear).reshape(-1, robot.dof).expand(k, -1),
                          what=f"{stmt.name} target at line {stmt.line}", cache=ctx.cache,
                          key=("ik", stmt.index, "target"))
        elif pose is not None:
            # the controller's solution (nearest the current joints); only a planned motion's goal, which
            # its via-points lead to, may be another one whose arm is clear (a held object may rest on its support)
            planned = self._planned(stmt, args)
            q1 = solve_ik(robot, pose, seed, what=f"{stmt.name} target at line {stmt.line}",
                          cache=ctx.cache, key=("ik", stmt.index, "target"),
                          valid=collision_free(ctx) if planned else None, strict=planned)
        else:
            q1 = target.expand(k, robot.dof)
        v, a = self.scalar(args, "v", ctx, k), self.scalar(args, "a", ctx, k)
        if self._planned(stmt, args):
            return self._planned_motion(stmt, state, q1, pose, v, a, ctx, args)
        r = self._radius(args, ctx, k) if stmt.blends else None    # nothing to blend into: it stops
        s = torch.linspace(0.0, 1.0, ctx.samples, dtype=state.q.dtype, device=state.q.device).expand(k, -1)
        # clearance samples, evenly along the path (start included)
        u = torch.linspace(0.0, 1.0, sample_count(state.q, q1), dtype=state.q.dtype, device=state.q.device)
        u = u.expand(k, -1)
        if self.joint_space:   # the leading joint, at a speed no joint's limit is exceeded by
            dist, v_lead = synchronized_speed((q1 - state.q).abs(), v, robot.max_velocity)
            duration = self._joint_duration(args, state.q, q1, dist, v, v_lead, a, r, ctx)
            frac = trapezoid_fraction(s, v_lead, a, dist)
            q = state.q[:, None] + frac[..., None] * (q1 - state.q)[:, None]
            tcp = robot.tcp_pose(q)
        else:                  # the TCP line, the joints tracking it by IK from the start
            tcp0 = robot.tcp_pose(state.q)
            tcp1 = pose if pose is not None else robot.tcp_pose(q1)
            length = (tcp1[:, :3, 3] - tcp0[:, :3, 3]).norm(dim=-1)
            angle = so3_log(tcp1[:, :3, :3] @ tcp0[:, :3, :3].transpose(-1, -2)).norm(dim=-1)
            key = torch.where(length < 1e-6, angle, length)      # a pure reorientation is timed by its angle
            duration = self._line_duration(args, key, length, v, a, r, ctx)
            floor = ((q1 - state.q).abs() / robot.max_velocity.to(q1)).amax(-1)   # no faster than its slowest joint
            duration = torch.maximum(duration, floor)
            frac = trapezoid_fraction(s, v, a, key)
            tcp = _interp_pose(tcp0, tcp1, frac)
            q = track_line(robot, tcp, state.q[:, None] + frac[..., None] * (q1 - state.q)[:, None])
        terms = {}
        clear = self._clearance(stmt, state, q1, u, ctx, None if self.joint_space else (tcp0, tcp1))
        if clear is not None:
            terms["clearance"] = clear
        return SkillOutput(q=q, tcp=tcp, wrench=q.new_zeros(k, ctx.samples, 6), duration=duration,
                           success=q.new_ones(k), end=RobotState(q1, state.attachment, state.holding), terms=terms)

    def _clearance(self, stmt: Statement, state: RobotState, q1: Tensor, u: Tensor, ctx: SkillContext,
                   line: tuple[Tensor, Tensor] | None) -> Tensor | None:
        """The clearance term of the commanded path at the fractions ``u`` (K, N) of the move: the
        joint-linear path, or with ``line`` (its end TCP poses) the TCP line tracked by IK. It
        depends on where the move starts and ends, not on its speed: a move whose ends no free
        value moves samples the same path every outer iteration (``remembered``)."""
        def compute() -> Tensor | None:
            if line is None:
                path = state.q[:, None] + u[..., None] * (q1 - state.q)[:, None]
            else:
                seed = state.q[:, None] + u[..., None] * (q1 - state.q)[:, None]
                path = track_line(ctx.robot, _interp_pose(line[0], line[1], u), seed)
            return path_clearance(path, state.attachment, ctx)
        ends = (state.q, q1) if line is None else (state.q, q1, *line)
        return remembered(ctx.cache, ("clearance", stmt.index), (ctx.robot, state.attachment, u, *ends), compute)

    def pure(self, stmt: Statement, args) -> bool:
        """A planned motion warm-starts from the last plan and keeps its via-points; any other is a
        function of its target, its speeds and where it starts."""
        return not self._planned(stmt, args)

    def _target_optional(self) -> bool:
        slot = self.signatures[0].slot(self.target_slot)
        return slot is not None and slot.default is None

    # ------------------------------------------------------------------ pieces
    def _radius(self, args, ctx: SkillContext, k: int) -> Tensor | None:
        """The blend radius (K,) in m at the TCP (URScript ``r``, the MoveArm family's ``blend``)."""
        r = args.get("r", args.get("blend"))
        return None if r is None else ctx.tensor(r).reshape(-1).expand(k).clamp_min(0.0)

    def _fixed_time(self, args, duration: Tensor, k: int, ctx: SkillContext) -> Tensor:
        """``t > 0`` fixes the duration (URScript semantics; ``t = 0`` keeps the profile)."""
        if "t" in args:
            t = ctx.tensor(args["t"]).reshape(-1).expand(k)
            duration = torch.where(t > 0, cycles(t.clamp_min(1e-9)), duration)
        return duration

    def _joint_duration(self, args, q0, q1, dist, v, v_lead, a, r, ctx: SkillContext) -> Tensor:
        """A joint move in control cycles; with ``r > 0`` until the TCP comes within ``r`` of the
        target, where the next motion starts (``spidp.shadow.blends``)."""
        duration = cycles(trapezoid_duration(dist, v_lead, a))
        if r is not None and bool((r > 0).any()):
            positions = tcp_positions(ctx.robot)
            vmax = ctx.robot.max_velocity.to(q0)
            blended = torch.stack([joint_chain(positions, q0[i], q1[i][None], r[i:i + 1], v[i], a[i], vmax).durations[0]
                                   for i in range(len(q0))])
            duration = torch.where(r > 0, blended, duration)
        return self._fixed_time(args, duration, len(q0), ctx)

    def _line_duration(self, args, key, length, v, a, r, ctx: SkillContext) -> Tensor:
        """A TCP line in control cycles; with ``r > 0`` until the TCP comes within ``r`` of the target."""
        if r is None:
            duration = cycles(trapezoid_duration(key, v, a))
        else:
            duration = line_blend_time(length, key, r, v, a)
        return self._fixed_time(args, duration, len(key), ctx)

    def _planned(self, stmt: Statement, args) -> bool:
        flag = stmt.options.get("planned", args.get("planned"))
        if isinstance(flag, Tensor):
            flag = bool(flag.flatten()[0])
        if flag is None and args.get("demonstration") is not None:
            return True                       # a demonstration is only used by the planner
        return self.plans_by_default if flag is None else bool(flag)

    def _stay(self, state: RobotState, ctx: SkillContext) -> SkillOutput:
        return hold(state, ctx, 0.0)

    def _planned_motion(self, stmt, state, q1, pose, v, a, ctx, args=None) -> SkillOutput:
        args = args or {}
        r = args.get("r", args.get("blend")) if stmt.blends else None
        return plan_motion(stmt, state, q1, pose, v, a, ctx, demo=args.get("demonstration"),
                           waypoints=args.get("waypoints"), tool_space=not self.joint_space,
                           r=None if r is None else ctx.tensor(r))


class MoveJ(_Motion):
    signatures = (_TABLE.lookup("movej"),)
    doc = "joint-space move with a trapezoidal profile on the leading joint"


class MoveL(_Motion):
    signatures = (_TABLE.lookup("movel"),)
    target_slot = "pose"
    joint_space = False
    doc = "linear TCP move with a trapezoidal profile on the TCP distance"


class MoveP(MoveL):
    signatures = (_TABLE.lookup("movep"),)
    doc = "process move: linear TCP move at constant speed with blends"


class MoveArm(_Motion):
    signatures = (_TABLE.lookup("MoveArm"),)
    target_slot = "target"
    plans_by_default = True
    doc = "move to a target in joint space (v in rad/s of the leading joint); planned by default"


class Approach(MoveL):
    signatures = (_TABLE.lookup("Approach"),)
    target_slot = "target"
    doc = "linear move towards an object, stopping offset back from it along the tool z axis"


class Depart(Approach):
    signatures = (_TABLE.lookup("Depart"),)
    doc = "linear move away from an object; without a target, offset back along the tool z axis"


class Transfer(Approach):
    signatures = (_TABLE.lookup("Transfer"),)
    doc = "carry an object to a target (plan it with planned=true for a collision-free path)"
