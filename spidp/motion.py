"""The plugin API for motion skills (stable path): UR's time laws, blends, the clearance term and
the planned-motion helper, all differentiable and batched over K starts. A third-party motion
skill is written with these as the built-in ``MoveJ``/``MoveArm`` are (``spidp.skills.motion``).

Time laws (UR's trapezoidal profile, C1 in distance, speed and acceleration):
``trapezoid_duration(distance, v, a)``, ``trapezoid_fraction(s, v, a, distance)`` (the share of
the distance covered at normalized time ``s``), ``synchronized_speed(distance, v, vmax)`` (a
joint move's leading distance and its speed capped by every joint's limit), ``cycles(duration)``
(a duration in whole control cycles of ``DT``).

Blends: ``tcp_positions(robot)``, ``joint_chain(...)`` (consecutive blended joint moves as the
controller runs them), ``line_blend_time(...)`` (a TCP line that blends into the next motion).

Clearance: ``sample_count(q0, q1)`` and ``path_clearance(q, attachment, ctx)`` (the objective's
clearance term of a joint path; None without a scene).

Planning: ``plan_motion(stmt, state, q_goal, pose, v, a, ctx, ...)`` plans a collision-free
motion with DGPMP2-ND inside the forward pass and returns its ``SkillOutput`` (timed as what is
written for it: via-points and blends).

Memory: ``remembered(ctx.cache, key, inputs, compute)`` gives back the last result at a call
site whose inputs are the same bits as last time and need no gradient (a pure computation that
no free value reaches runs once, not every outer iteration).

Pose maths: ``so3_exp``, ``so3_log``, ``rotation_error``, ``vec_to_pose``.

The implementations live in ``spidp.shadow`` and ``spidp.planner.lie``. Importing this module
imports torch.
"""
from spidp.planner.lie import rotation_error, so3_exp, so3_log, vec_to_pose  # noqa: F401
from spidp.shadow.blends import DT, cycles, joint_chain, line_blend_time, tcp_positions  # noqa: F401
from spidp.shadow.clearance import path_clearance, sample_count  # noqa: F401
from spidp.shadow.memo import remembered  # noqa: F401
from spidp.shadow.planned import plan_motion  # noqa: F401
from spidp.shadow.trapezoid import synchronized_speed, trapezoid_duration, trapezoid_fraction  # noqa: F401

__all__ = ["DT", "cycles", "joint_chain", "line_blend_time", "path_clearance", "plan_motion", "remembered",
           "rotation_error", "sample_count", "so3_exp", "so3_log", "synchronized_speed", "tcp_positions",
           "trapezoid_duration", "trapezoid_fraction", "vec_to_pose"]
