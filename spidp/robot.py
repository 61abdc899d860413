"""The plugin API for the arm (stable path): the robot model a skill's ``ctx.robot`` is, the
objects it can hold, and inverse kinematics as the controller solves it.

- ``Robot``: forward kinematics (``tcp_pose``, ``tcp_jacobian``), joint limits and speeds
  (``lower``, ``upper``, ``max_velocity``), the covering spheres the planner sees (``spheres``);
- ``Attachment``: an object held at the flange (``RobotState.attachment``), e.g.
  ``Attachment.cylinder(...)``, ``Attachment.cup()``;
- ``solve_ik(robot, pose, seed, ...)``: the joints (K, dof) the controller moves to for a pose
  target (the solution nearest ``seed``), differentiable in the pose; an unreachable pose is an
  ``InfeasibleError`` naming ``what``;
- ``collision_free(ctx)``: a ``valid`` test for ``solve_ik`` (every sphere clear of the scene),
  for the goal of a planned motion.

Built-in skills use exactly these; the implementation lives in ``spidp.planner.robot`` and
``spidp.shadow.ikgrad``. Importing this module imports torch.
"""
from spidp.planner.robot import Attachment, Robot  # noqa: F401
from spidp.shadow.ikgrad import collision_free, solve_ik  # noqa: F401

__all__ = ["Attachment", "Robot", "collision_free", "solve_ik"]
