"""Pose targets that a program computes from known values, as the controller evaluates them:
``pose_trans(a, b)`` (``a`` then ``b`` in ``a``'s frame) and ``pose_add(a, b)`` (positions added,
``b``'s rotation applied after ``a``'s) of parameters, literal poses and such expressions, e.g.
``movel(pose_trans(Hole_p, p[0, 0, 0.015, 0, 0, 0]))``. ``get_actual_tcp_pose()`` is the TCP where
the shadow's previous statement ended (where the controller stands when it evaluates the target,
e.g. on from where a search found the hole). Differentiable in the parameters; a target that
depends on anything else (a variable set at run time, a socket) stays unknown."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

from torch import Tensor

from spidp.lang import ir
from spidp.params.find import Parameter
from spidp.planner.lie import vec_to_pose

FUNCTIONS = {"pose_trans": ("p_from", "p_from_to"), "pose_add": ("p_1", "p_2")}
ACTUAL_TCP = "get_actual_tcp_pose"      # an operand: the TCP where the robot stands


@dataclass
class ComputedPose:
    function: str                       # "pose_trans" or "pose_add"
    operands: tuple                     # each a Parameter, a literal pose [x, y, z, rx, ry, rz], ACTUAL_TCP or a ComputedPose

    @property
    def reads_tcp(self) -> bool:
        """Whether the pose depends on where the robot stands (``get_actual_tcp_pose()``)."""
        return any(op == ACTUAL_TCP if isinstance(op, str) else isinstance(op, ComputedPose) and op.reads_tcp
                   for op in self.operands)


def computed_pose(expr: ir.Node, calls_index: dict[int, int], by_use: dict) -> ComputedPose | None:
    """The computed pose ``expr`` stands for, or None when it is not one of known values."""
    if not (isinstance(expr, ir.Call) and expr.name in FUNCTIONS):
        return None
    args = [a for a in expr.args if a.keyword is None]
    if len(args) != 2 or len(expr.args) != 2:
        return None
    operands = []
    for slot, arg in zip(FUNCTIONS[expr.name], args):
        if isinstance(arg.value, ir.Call) and arg.value.name == ACTUAL_TCP and not arg.value.args:
            operands.append(ACTUAL_TCP)
            continue
        use = (calls_index[id(expr)], slot)
        if use in by_use:
            operands.append(by_use[use])
            continue
        inner = computed_pose(arg.value, calls_index, by_use)
        if inner is not None:
            operands.append(inner)
            continue
        try:
            value = ir.literal_value(arg.value)
        except ValueError:
            return None
        if not (isinstance(value, list) and len(value) == 6 and all(isinstance(v, (int, float)) for v in value)):
            return None
        operands.append(value)
    return ComputedPose(expr.name, tuple(operands))


def evaluate(pose: ComputedPose, value_of: Callable[[Parameter], Tensor | None],
             tensor: Callable[[list], Tensor], tcp: Tensor | None = None) -> Tensor | None:
    """The pose (K, 4, 4) for the parameter values ``value_of`` gives (a pose (K, 4, 4) per
    parameter; None where one is unknown) with the robot's TCP at ``tcp`` (K, 4, 4; None: not
    known here)."""
    mats = []
    for op in pose.operands:
        if isinstance(op, ComputedPose):
            m = evaluate(op, value_of, tensor, tcp)
        elif isinstance(op, str):
            m = tcp
        elif isinstance(op, Parameter):
            m = value_of(op)
        else:
            m = vec_to_pose(tensor(op)[None])
        if m is None or m.shape[-2:] != (4, 4):
            return None
        mats.append(m)
    a, b = mats
    if pose.function == "pose_trans":
        return a @ b
    out = (b @ a).clone()                        # pose_add: rotation R_b R_a ...
    out[..., :3, 3] = a[..., :3, 3] + b[..., :3, 3]   # ... position p_a + p_b
    return out
