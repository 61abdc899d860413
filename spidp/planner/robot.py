"""The robot model: fused serial-chain kinematics, collision spheres, Jacobians and IK.

A plain serial URDF chain (revolute and fixed joints) is read from the XML; anything else is
described by pytorch-kinematics (imported only then, or for ``Robot.chain``). The per-joint static
transforms and axes are folded into a short fused chain (one matmul per joint), which is several
times faster for the planner's small batches. Tests check the fused path against
pytorch-kinematics and UR's DH formula. IK uses the UR closed form for the shipped UR arms and
Levenberg-Marquardt. All methods are batched over leading dims and keep the input's dtype and
device.
"""
from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from functools import cached_property
from typing import Callable
from importlib import resources
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from spidp.lang.diagnostics import ConfigError
from .attachments import Attachment
from .lie import hat, pose_to_vec, rotation_error, so3_exp, so3_log, vec_to_pose
from .spheres import SphereSet, fit_link_spheres, load_sphere_toml

__all__ = ["Robot", "UR_MODELS", "UR_DH", "ur_urdf_path", "pose_to_vec", "vec_to_pose", "so3_log", "so3_exp"]


def ur_urdf_path(model: str) -> Path:
    """The shipped URDF of a UR model (``UR_MODELS``); its sphere sidecar lies beside it."""
    return Path(str(resources.files("spidp.data") / "robots" / model / f"{model}.urdf"))


def _read_urdf(urdf: Path, end_link: str, base_link: str | None) -> tuple[bytes, ET.Element]:
    """The URDF's bytes and XML root, its mistakes turned into ConfigErrors."""
    if not urdf.is_file():
        raise ConfigError(f"URDF file not found: {urdf}", path=str(urdf))
    data = urdf.read_bytes()
    try:
        root = ET.fromstring(data)
    except ET.ParseError as exc:
        raise ConfigError(f"URDF is not valid XML: {exc}", path=str(urdf)) from None
    links = [el.get("name") for el in root.findall("link")]
    for wanted in (end_link, base_link):
        if wanted is not None and wanted not in links:
            raise ConfigError(f"link '{wanted}' is not in the URDF", path=str(urdf),
                              notes=[f"links: {', '.join(str(n) for n in links)}"])
    return data, root


def _load_chain(urdf: Path, end_link: str, base_link: str | None):
    """Build a pytorch-kinematics serial chain, turning its failures into ConfigErrors."""
    import pytorch_kinematics as pk  # imports matplotlib (~30 MB): only when really needed

    data, root = _read_urdf(urdf, end_link, base_link)
    try:
        chain = pk.build_serial_chain_from_urdf(data, end_link, root_link_name=base_link or "")
    except Exception as exc:  # pytorch-kinematics raises assorted types for bad URDFs
        raise ConfigError(f"cannot build a kinematic chain to '{end_link}': {exc}", path=str(urdf)) from None
    return chain, root


def _xml_joints(root: ET.Element) -> dict[str, tuple[Tensor, Tensor]]:
    """Joint origin (4x4) and axis per joint name, parsed in float64.

    pytorch-kinematics stores URDF numbers as float32, which costs ~1e-8 m on a UR5; the fused
    chain takes its numbers from here and its structure from pytorch-kinematics.
    """
    out = {}
    for j in root.findall("joint"):
        origin = j.find("origin")
        xyz = [float(v) for v in ((origin.get("xyz") if origin is not None else None) or "0 0 0").split()]
        r, p, y = [float(v) for v in ((origin.get("rpy") if origin is not None else None) or "0 0 0").split()]
        axis_el = j.find("axis")
        axis = torch.tensor([float(v) for v in ((axis_el.get("xyz") if axis_el is not None else None)
                                                or "1 0 0").split()], dtype=torch.float64)
        rot = (so3_exp(torch.tensor([0.0, 0.0, y], dtype=torch.float64))
               @ so3_exp(torch.tensor([0.0, p, 0.0], dtype=torch.float64))
               @ so3_exp(torch.tensor([r, 0.0, 0.0], dtype=torch.float64)))
        m = torch.eye(4, dtype=torch.float64)
        m[:3, :3], m[:3, 3] = rot, torch.tensor(xyz, dtype=torch.float64)
        out[j.get("name")] = (m, axis / axis.norm())
    return out


def _xml_serial(root: ET.Element, end_link: str, base_link: str | None):
    """The joints from the base (``base_link`` or the URDF's root) to ``end_link`` when they form a
    plain chain of revolute (with lower/upper/velocity limits) and fixed joints; else None (then
    pytorch-kinematics builds the chain). Returns (root link, [joint elements])."""
    by_child = {}
    for j in root.findall("joint"):
        child, parent = j.find("child"), j.find("parent")
        if child is None or parent is None or child.get("link") in by_child:
            return None
        by_child[child.get("link")] = j
    path, link = [], end_link
    while link in by_child and link != base_link:
        path.append(by_child[link])
        link = by_child[link].find("parent").get("link")
        if len(path) > len(by_child):
            return None
    if base_link is not None and link != base_link:
        return None
    for j in path:
        kind, limit = j.get("type"), j.find("limit")
        if j.find("mimic") is not None or kind not in ("revolute", "fixed"):
            return None
        if kind == "revolute" and (limit is None or any(limit.get(k) is None for k in ("lower", "upper", "velocity"))):
            return None
    return link, path[::-1]


@dataclass(frozen=True)
class _FusedChain:
    """Per actuated joint: the static transform before it and its axis; then the end offset.

    ``link_parent[name]``/``link_offset[name]`` place every link of the chain (fixed ones too)
    relative to the frame of the actuated joint that moves it (-1 = the base).
    """

    pre: Tensor          # (dof, 4, 4)
    axes: Tensor         # (dof, 3)
    post: Tensor         # (4, 4) last joint frame -> end link
    link_parent: dict[str, int]
    link_offset: dict[str, Tensor]

    @staticmethod
    def from_chain(chain, xml_joints: dict[str, tuple[Tensor, Tensor]], dtype: torch.dtype) -> "_FusedChain":
        eye = torch.eye(4, dtype=dtype)
        acc = eye.clone()
        pre, axes = [], []
        parent: dict[str, int] = {}
        offset: dict[str, Tensor] = {}
        names = chain.get_frame_names(exclude_fixed=False)
        for i, name in enumerate(names):
            frame = chain.find_frame(name)
            if i > 0:  # the serial chain's root has no incoming transform
                jo = frame.joint.offset.get_matrix()[0].to(dtype) if frame.joint.offset is not None else eye
                if frame.joint.name in xml_joints:
                    jo = xml_joints[frame.joint.name][0].to(dtype)
                lo = frame.link.offset.get_matrix()[0].to(dtype) if frame.link.offset is not None else eye
                acc = acc @ lo @ jo
            if i > 0 and frame.joint.joint_type == "revolute":
                pre.append(acc)
                axes.append(xml_joints[frame.joint.name][1].to(dtype) if frame.joint.name in xml_joints
                            else frame.joint.axis.to(dtype))
                acc = eye.clone()
            elif i > 0 and frame.joint.joint_type != "fixed":
                raise ConfigError(f"joint '{frame.joint.name}' is {frame.joint.joint_type}; "
                                  "only revolute and fixed joints are supported")
            link_name = frame.link.name or name
            parent[link_name] = len(pre) - 1
            offset[link_name] = acc.clone()
        return _FusedChain(torch.stack(pre), torch.stack(axes), acc, parent, offset)

    @staticmethod
    def from_xml(base: str, joints: list[ET.Element], xml_joints: dict[str, tuple[Tensor, Tensor]],
                 dtype: torch.dtype) -> "_FusedChain":
        """The same fused chain as ``from_chain``, read from a plain serial URDF chain directly."""
        eye = torch.eye(4, dtype=dtype)
        acc = eye.clone()
        pre, axes = [], []
        parent: dict[str, int] = {base: -1}
        offset: dict[str, Tensor] = {base: eye.clone()}
        for j in joints:
            origin, axis = xml_joints[j.get("name")]
            acc = acc @ origin.to(dtype)
            if j.get("type") == "revolute":
                pre.append(acc)
                axes.append(axis.to(dtype))
                acc = eye.clone()
            link = j.find("child").get("link")
            parent[link] = len(pre) - 1
            offset[link] = acc.clone()
        return _FusedChain(torch.stack(pre), torch.stack(axes), acc, parent, offset)

    @cached_property
    def local_basis(self) -> Tensor:
        """(dof, 3, 16) ``[A, B, C]`` per joint, flattened: joint j's transform at angle q is
        ``A_j + sin(q) B_j + (1 - cos(q)) C_j``, i.e. ``pre_j`` times the Rodrigues rotation
        ``I + sin(q) K + (1 - cos(q)) K^2`` (K = hat(axis_j)) about the joint's axis; made once
        per chain, so all joints' transforms are one product with ``[1, sin q, 1 - cos q]``."""
        k = hat(self.axes)
        rot = self.pre[:, :3, :3]
        b, c = torch.zeros_like(self.pre), torch.zeros_like(self.pre)
        b[:, :3, :3], c[:, :3, :3] = rot @ k, rot @ (k @ k)
        return torch.stack((self.pre, b, c), 1).reshape(-1, 3, 16)

    @cached_property
    def axis_column(self) -> int | None:
        """k where every joint turns about the unit vector e_k of its own frame (UR's arms: z),
        else None: each axis in the base frame is then column k of its frame's rotation."""
        for k in range(3):
            if bool((self.axes == torch.eye(3, dtype=self.axes.dtype, device=self.axes.device)[k]).all()):
                return k
        return None

    def to(self, device, dtype) -> "_FusedChain":
        return _FusedChain(self.pre.to(device, dtype), self.axes.to(device, dtype), self.post.to(device, dtype),
                           dict(self.link_parent), {k: v.to(device, dtype) for k, v in self.link_offset.items()})


TOOL_LINK = "tool"  # the link name of the spheres of the flange-mounted tool

# UR's published DH parameters (d1, a2, a3, d4, d5, d6 in metres; alpha = (pi/2, 0, 0, pi/2, -pi/2, 0),
# all other a and d zero) of every shipped arm: CB3 first, then e-Series and the UR20/UR30.
UR_DH: dict[str, tuple[float, float, float, float, float, float]] = {
    "ur3": (0.1519, -0.24365, -0.21325, 0.11235, 0.08535, 0.0819),
    "ur5": (0.089159, -0.425, -0.39225, 0.10915, 0.09465, 0.0823),
    "ur10": (0.1273, -0.612, -0.5723, 0.163941, 0.1157, 0.0922),
    "ur3e": (0.15185, -0.24355, -0.2132, 0.13105, 0.08535, 0.0921),
    "ur5e": (0.1625, -0.425, -0.3922, 0.1333, 0.0997, 0.0996),
    "ur10e": (0.1807, -0.6127, -0.57155, 0.17415, 0.11985, 0.11655),
    "ur16e": (0.1807, -0.4784, -0.36, 0.17415, 0.11985, 0.11655),
    "ur20": (0.2363, -0.862, -0.7287, 0.201, 0.1593, 0.1543),
    "ur30": (0.2363, -0.637, -0.5037, 0.201, 0.1593, 0.1543),
}
UR_MODELS = tuple(UR_DH)
#: rad: the elbow's planning limit (+-pi, UR's joint_limits.yaml for ROS planners; the manual's
#: +-2 pi is the joint's own). The job's arm, the executors' default arm and the learned
#: residuals' base arm take it (``Robot.ur(model, elbow_limit=ELBOW_LIMIT)``), so IK stays on the
#: usual elbow branches; the controller's IK choice uses the URDF's limits (``spidp.shadow.ikgrad``).
ELBOW_LIMIT = math.pi


@dataclass(frozen=True)
class IKRetry:
    """How inverse kinematics is retried where the seeded solve fails: the one policy of spidp (a
    shadow program's targets, a planned motion's goal, the planner's pose goals). Seeds: the given
    one turned about joint 1 in ``turns`` equal steps over a full turn (the other shoulder
    branches), then ``random_seeds`` uniform ones within the joint limits (drawn from a generator
    seeded with ``generator_seed``, so a retry is reproducible); each is solved with
    ``max_iters`` LM iterations, and per target the converged (and valid) solution nearest the
    given seed wins (``Robot.retry_ik``)."""

    turns: int = 12
    random_seeds: int = 12
    max_iters: int = 100
    generator_seed: int = 0

    def seeds(self, robot: "Robot", seed: Tensor) -> Tensor:
        """The retry seeds (turns + random_seeds, *seed.shape) for ``seed`` (..., dof)."""
        seeds = seed.expand(self.turns + self.random_seeds, *seed.shape).clone()
        if self.turns:
            steps = torch.linspace(-math.pi, math.pi, self.turns + 1, dtype=seed.dtype)[:-1].to(seed.device)
            seeds[:self.turns, ..., 0] = seeds[:self.turns, ..., 0] + steps.view(-1, *([1] * (seed.dim() - 1)))
        if self.random_seeds:
            gen = torch.Generator().manual_seed(self.generator_seed)
            lo, hi = robot.lower.to(seed), robot.upper.to(seed)
            u = torch.rand(self.random_seeds, *seed.shape, generator=gen, dtype=torch.float64).to(seed)
            seeds[self.turns:] = lo + u * (hi - lo)
        return seeds


#: the retry policy unless a caller's option says otherwise (``PlannerConfig.ik_random_seeds``)
IK_RETRY = IKRetry()


def ur_analytic_ik(flange: Tensor, dh: tuple[float, ...]) -> Tensor:
    """The 8 closed-form UR solutions (Hawkins 2013) for flange poses (B, 4, 4) -> (8, B, 6).

    Standard DH with alpha = (pi/2, 0, 0, pi/2, -pi/2, 0) and a1 = a4 = a5 = a6 = 0, d2 = d3 = 0.
    Branches (shoulder, wrist, elbow) = bits of the leading index. Unreachable branches and the
    singular wrist (sin q5 = 0, q6 then free: set to 0) come out NaN or approximate; callers
    refine every branch by Levenberg-Marquardt and keep only the converged ones. The branches are
    leading dimensions (shoulder 2 x wrist 2 x elbow 2) of every operation: one pass of ~200
    torch calls instead of a loop over the branches of ~900 (the same arithmetic per branch).
    """
    d1, a2, a3, d4, d5, d6 = dh
    sign = torch.tensor([1.0, -1.0], dtype=flange.dtype, device=flange.device)
    r, p = flange[:, :3, :3], flange[:, :3, 3]
    p05 = p - d6 * r[:, :, 2]
    rho = torch.sqrt(p05[:, 0] ** 2 + p05[:, 1] ** 2)
    psi = torch.atan2(p05[:, 1], p05[:, 0])
    phi = torch.acos((d4 / rho).clamp(-1.0, 1.0))
    phi = torch.where(rho < abs(d4), torch.nan, phi)
    q1 = psi + sign[:, None] * phi + math.pi / 2                                     # (2, B): shoulder
    c1, n1 = torch.cos(q1), torch.sin(q1)
    arg5 = (p[:, 0] * n1 - p[:, 1] * c1 - d4) / d6
    bad5 = arg5.abs() > 1.0 + 1e-9
    q5 = sign[:, None] * torch.acos(arg5.clamp(-1.0, 1.0))[:, None]                 # (2, 2, B): wrist
    c1, n1 = c1[:, None], n1[:, None]
    sn5 = torch.sin(q5)
    small = sn5.abs() < 1e-9
    safe = torch.where(small, torch.ones_like(sn5), sn5)
    q6 = torch.atan2((-r[:, 0, 1] * n1 + r[:, 1, 1] * c1) / safe, (r[:, 0, 0] * n1 - r[:, 1, 0] * c1) / safe)
    q6 = torch.where(small, torch.zeros_like(q6), q6)
    # T14 = T01^-1 T06 T56^-1 T45^-1
    t01 = dh_transform(q1, d1, 0.0, math.pi / 2)[:, None]
    t45 = dh_transform(q5, d5, 0.0, -math.pi / 2)
    t56 = dh_transform(q6, d6, 0.0, 0.0)
    t14 = torch.linalg.solve(t01, flange) @ torch.linalg.inv(t45 @ t56)
    # frames 1..4 form a planar 2-link arm in the x-y plane of frame 1 (d4 along its z)
    x, y = t14[..., 0, 3], t14[..., 1, 3]
    arg3 = (x * x + y * y - a2 * a2 - a3 * a3) / (2 * a2 * a3)
    bad3 = arg3.abs() > 1.0 + 1e-9
    q3 = sign[:, None] * torch.acos(arg3.clamp(-1.0, 1.0))[..., None, :]           # (2, 2, 2, B): elbow
    q2 = torch.atan2(y, x)[..., None, :] - torch.atan2(a3 * torch.sin(q3), a2 + a3 * torch.cos(q3))
    t12 = dh_transform(q2, 0.0, a2, 0.0)
    t23 = dh_transform(q3, 0.0, a3, 0.0)
    t34 = torch.linalg.solve(t12 @ t23, t14[:, :, None])
    q4 = torch.atan2(t34[..., 1, 0], t34[..., 0, 0])
    shape = q3.shape
    q = torch.stack([v.expand(shape) for v in (q1[:, None, None], q2, q3, q4, q5[:, :, None], q6[:, :, None])], -1)
    bad = bad5[:, None, None] | bad3[:, :, None]
    return torch.where(bad[..., None], torch.nan, q).reshape(8, *flange.shape[:1], 6)


def dh_transform(theta: Tensor, d: float, a: float, alpha: float) -> Tensor:
    """Standard DH transforms Rz(theta) Tz(d) Tx(a) Rx(alpha), (B,) -> (B, 4, 4)."""
    ct, st = torch.cos(theta), torch.sin(theta)
    ca, sa = math.cos(alpha), math.sin(alpha)
    z, o = torch.zeros_like(ct), torch.ones_like(ct)
    return torch.stack([ct, -st * ca, st * sa, a * ct, st, ct * ca, -ct * sa, a * st,
                        z, z + sa, z + ca, z + d, z, z, z, o], -1).unflatten(-1, (4, 4))


def _cross(a: Tensor, b: Tensor) -> Tensor:
    """Broadcasting cross product over the last dim (elementwise; avoids expand copies)."""
    ax, ay, az = a[..., 0], a[..., 1], a[..., 2]
    bx, by, bz = b[..., 0], b[..., 1], b[..., 2]
    return torch.stack((ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx), dim=-1)


def _local_transforms(sin: Tensor, cos: Tensor, basis: Tensor) -> Tensor:
    """Every joint's local transform (dof, N, 4, 4) at once: one product of ``[1, sin q,
    1 - cos q]`` (``sin``, ``cos`` (N, dof)) with ``_FusedChain.local_basis`` (dof, 3, 16)."""
    coef = torch.stack((torch.ones_like(sin), sin, 1.0 - cos), -1).transpose(0, 1)
    return (coef @ basis).view(sin.shape[-1], -1, 4, 4)


def _chain_frames(flat: Tensor, basis: Tensor, end: Tensor) -> list[Tensor]:
    """The joint frames (N, 4, 4) along the chain and the TCP last (``Robot.fk``): the local
    transforms (``_local_transforms``), then one 4x4 product per joint."""
    joints = _local_transforms(torch.sin(flat), torch.cos(flat), basis).unbind(0)
    frames = [joints[0]]
    for m in joints[1:]:
        frames.append(frames[-1] @ m)
    frames.append(frames[-1] @ end)
    return frames


class _ChainFrames(torch.autograd.Function):
    """``_chain_frames`` stacked (N, dof+1, 4, 4), differentiable in the joint values only, with a
    backward that keeps just them: autograd of the chain keeps both (N, 4, 4) operands of every
    joint's product (an unrolled plan's largest saved tensors), this backward recomputes the
    chain from q and runs it in reverse (adjoint of frame j: its own gradient plus the next
    one's times the next local transform, transposed), then d/dq of ``A + sin q B + (1 - cos q) C``
    is ``cos q B + sin q C``. First order only (the planner never differentiates twice)."""

    @staticmethod
    def forward(ctx, flat: Tensor, basis: Tensor, end: Tensor) -> Tensor:
        ctx.save_for_backward(flat)
        ctx.basis, ctx.end = basis, end     # constants (fk takes this path only when they need no gradient)
        return torch.stack(_chain_frames(flat, basis, end), -3)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad: Tensor) -> tuple[Tensor, None, None]:
        (flat,) = ctx.saved_tensors
        basis, end = ctx.basis, ctx.end
        dof = flat.shape[-1]
        sin, cos = torch.sin(flat), torch.cos(flat)
        joints = _local_transforms(sin, cos, basis)
        frames = [joints[0]]
        for j in range(1, dof - 1):
            frames.append(frames[-1] @ joints[j])
        adj = grad[:, dof - 1] + grad[:, dof] @ end.mT                         # d loss / d frame_j
        local = [None] * dof                                                   # d loss / d joint j's transform
        for j in range(dof - 1, 0, -1):
            local[j] = frames[j - 1].mT @ adj
            adj = grad[:, j - 1] + adj @ joints[j].mT
        local[0] = adj
        dcoef = torch.stack(local).view(dof, -1, 16) @ basis.mT                # (dof, N, 3)
        return (dcoef[..., 1] * cos.T + dcoef[..., 2] * sin.T).T, None, None


class _ConstMatmul(torch.autograd.Function):
    """``x @ k`` for a constant ``k`` that broadcasts against the batch dims of ``x``, whose
    backward keeps only ``k``: torch's broadcasting matmul keeps ``k`` expanded to every batch
    element (the sphere centres' (B, T, S, 4, 1) copy, the joint axes' (N, dof, 3, 1))."""

    @staticmethod
    def forward(ctx, x: Tensor, k: Tensor) -> Tensor:
        ctx.k = k
        return x @ k

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad: Tensor) -> tuple[Tensor, None]:
        return grad @ ctx.k.mT, None


def _const_matmul(x: Tensor, k: Tensor) -> Tensor:
    """``x @ k``, through ``_ConstMatmul`` where only ``x`` needs a gradient (and ``x`` carries
    the batch dims of the product)."""
    if torch.is_grad_enabled() and x.requires_grad and not k.requires_grad and x.dim() >= k.dim():
        return _ConstMatmul.apply(x, k)
    return x @ k


_LAST_ROW = np.array([0.0, 0.0, 0.0, 1.0])  # of every homogeneous transform


def homogeneous(local: Tensor) -> Tensor:
    """Points (S, 3) as homogeneous columns (S, 4, 1): ``Robot._place``'s operand."""
    return torch.cat((local, local.new_ones(local.shape[0], 1)), 1)[:, :, None]


def placement(idx: Tensor, local: Tensor, n_frames: int) -> Tensor:
    """The (F 4, S) matrix whose column s holds sphere s's homogeneous centre (``local`` (S, 3))
    in the four rows of its frame ``idx[s]`` (>= 0) and zeros elsewhere: ``place``'s operand."""
    s = idx.shape[0]
    m = local.new_zeros(n_frames, 4, s)
    m[idx, :, torch.arange(s, device=idx.device)] = homogeneous(local)[..., 0]
    return m.reshape(n_frames * 4, s)


def place(frames: Tensor, m: Tensor) -> Tensor:
    """Sphere centres (..., S, 3) on ``frames`` (..., F, 4, 4) with their ``placement`` matrix m:
    every centre of every configuration in one product, the frames' top rows (..., 3, F 4) @ m
    (against ``Robot._place``'s gather of each sphere's frame and a 3x4 @ 4x1 product per sphere:
    0.5x the time for one plan's 32 waypoints, 0.4x for 16 plans'; the same numbers up to
    rounding, the four products summed with zeros). Contiguous: strided centres slow the
    products with them."""
    a = frames[..., :3, :].transpose(-3, -2).reshape(-1, m.shape[0])
    return (a @ m).reshape(*frames.shape[:-3], 3, m.shape[1]).transpose(-1, -2).contiguous()


def _padded(n: int) -> int:
    """A row length of at least ``n`` doubles that is an odd number of 64-byte lines: the
    transposing copy out of ``Robot._fk_numpy``'s rows then spreads them over the cache sets (rows
    of 512 or 1024 doubles all fall into the same sets: a 6x slower copy measured)."""
    lines = -(-n // 8)
    return 8 * (lines + 1 - lines % 2)


class Robot:
    """A serial-chain arm with collision spheres. Build with ``Robot.ur(name)`` or ``Robot.from_urdf``."""

    def __init__(self, name: str, joint_names: list[str], lower: Tensor, upper: Tensor, max_velocity: Tensor,
                 fused: _FusedChain, spheres: SphereSet, tcp_offset: Tensor, chain=None,
                 end_link: str = "", analytic_dh: tuple[float, ...] | None = None,
                 urdf: tuple[Path, str | None] | None = None, tool=None) -> None:
        self.name = name
        self.joint_names = list(joint_names)
        self.dof = len(joint_names)
        self.lower, self.upper, self.max_velocity = lower, upper, max_velocity
        self.tcp_offset = tcp_offset
        self._chain = chain  # the pytorch-kinematics chain (reference / tests), built lazily from ``urdf``
        self._urdf = urdf
        self.end_link = end_link
        self.analytic_dh = analytic_dh  # UR DH constants: closed-form IK seeds (the shipped UR arms)
        self._fused = fused
        self._kin_cache: dict = {}   # (dtype, device) -> (tcp_offset they were made with, _kinematics)
        self._sphere_set = spheres
        # Sphere centres expressed in the frame of the joint that moves them. Spheres fixed to the
        # base (no joint moves them) are left out of the collision model: the base stands on its
        # mounting surface, and no plan can move it away from an obstacle anyway.
        frame_idx, local, radii, names = [], [], [], []
        for link, center, radius in zip(spheres.link_names, spheres.centers, spheres.radii):
            k = fused.link_parent[link]
            if k < 0:
                continue
            off = fused.link_offset[link].to(center)
            frame_idx.append(k)
            local.append(off[:3, :3] @ center + off[:3, 3])
            radii.append(radius)
            names.append(link)
        # Tool spheres are given in the flange frame: they ride on the last joint's frame, placed
        # there through the chain's end offset (last joint -> flange), like any link sphere.
        self.tool = tool
        if tool is not None:
            post = fused.post.to(tcp_offset)
            centers = torch.as_tensor(tool.centers).to(tcp_offset).reshape(-1, 3)
            for center, radius in zip(centers, torch.as_tensor(tool.radii).to(tcp_offset).reshape(-1)):
                frame_idx.append(self.dof - 1)
                local.append(post[:3, :3] @ center + post[:3, 3])
                radii.append(radius)
                names.append(TOOL_LINK)
        self.sphere_link_names = names
        self.n_spheres = len(names)
        ref = tcp_offset
        self._sphere_frame = torch.tensor(frame_idx, dtype=torch.long, device=ref.device)
        self._sphere_local = (torch.stack(local) if local else torch.zeros(0, 3)).to(ref)
        self._sphere_radii = (torch.stack(radii) if radii else torch.zeros(0)).to(ref)

    @property
    def chain(self):
        """The pytorch-kinematics chain of the URDF (float64), for reference; built on first use."""
        if self._chain is None and self._urdf is not None:
            chain, _ = _load_chain(self._urdf[0], self.end_link, self._urdf[1])
            self._chain = chain.to(dtype=torch.float64)
        return self._chain

    # ----------------------------------------------------------------------------- builders
    @classmethod
    def ur(cls, name: str, tcp_offset: Tensor | None = None, elbow_limit: float | None = None) -> "Robot":
        """A shipped UR arm by model name (``UR_MODELS``, any case) in the controller's BASE frame,
        with its own kinematics, joint limits, joint speed limits and collision spheres;
        ``elbow_limit`` e.g. ``ELBOW_LIMIT``. An unknown name is a ConfigError listing the known ones."""
        model = name.strip().lower() if isinstance(name, str) else name
        if model not in UR_DH:
            raise ConfigError(f"unknown robot model '{name}'", notes=[f"known models: {', '.join(UR_MODELS)}"])
        path = ur_urdf_path(model)
        robot = cls.from_urdf(path, "tool0", spheres=path.with_name(f"{model}_spheres.toml"))
        robot.name = model
        robot.analytic_dh = UR_DH[model]
        if elbow_limit is not None:
            robot.lower = robot.lower.clone()
            robot.upper = robot.upper.clone()
            robot.lower[2], robot.upper[2] = -abs(elbow_limit), abs(elbow_limit)
        return robot.with_tcp(tcp_offset) if tcp_offset is not None else robot

    @classmethod
    def ur5(cls, tcp_offset: Tensor | None = None, elbow_limit: float | None = None) -> "Robot":
        """The shipped UR5 (CB3): ``Robot.ur("ur5", ...)``, the default arm."""
        return cls.ur("ur5", tcp_offset=tcp_offset, elbow_limit=elbow_limit)

    @classmethod
    def from_urdf(cls, path: str | Path, end_link: str, spheres: str | Path | None = None,
                  fit_spheres: bool = True, base_link: str | None = None) -> "Robot":
        """Any serial URDF; spheres from a sidecar TOML, or fitted from its <collision> elements."""
        path = Path(path)
        _, xml_root = _read_urdf(path, end_link, base_link)
        serial = _xml_serial(xml_root, end_link, base_link)
        if serial is not None:   # a plain chain: no pytorch-kinematics (and matplotlib) import
            chain = None
            fused = _FusedChain.from_xml(*serial, _xml_joints(xml_root), torch.float64)
            revolute = [j for j in serial[1] if j.get("type") == "revolute"]
            joint_names = [j.get("name") for j in revolute]
            lim = lambda key: torch.tensor([float(j.find("limit").get(key)) for j in revolute],  # noqa: E731
                                           dtype=torch.float64)
            lower, upper, vel = lim("lower"), lim("upper"), lim("velocity").abs()
        else:
            chain, _ = _load_chain(path, end_link, base_link)
            chain = chain.to(dtype=torch.float64)
            fused = _FusedChain.from_chain(chain, _xml_joints(xml_root), torch.float64)
            joint_names = chain.get_joint_parameter_names()
            lower, upper = (torch.as_tensor(x, dtype=torch.float64) for x in chain.get_joint_limits())
            vel = torch.as_tensor(chain.get_joint_velocity_limits()[1], dtype=torch.float64).abs()
        if spheres is not None:
            sphere_set = load_sphere_toml(Path(spheres), known_links=list(fused.link_parent))
        elif fit_spheres:
            sphere_set = fit_link_spheres(xml_root, path.parent, list(fused.link_parent))
        else:
            sphere_set = SphereSet.empty()
        name = xml_root.get("name") or path.stem
        return cls(name, joint_names, lower, upper, vel, fused, sphere_set, torch.eye(4, dtype=torch.float64),
                   chain=chain, end_link=end_link, urdf=(path, base_link))

    def _copy(self, **changes) -> "Robot":
        args = dict(name=self.name, joint_names=self.joint_names, lower=self.lower, upper=self.upper,
                    max_velocity=self.max_velocity, fused=self._fused, spheres=self._sphere_set,
                    tcp_offset=self.tcp_offset, chain=self._chain, end_link=self.end_link,
                    analytic_dh=self.analytic_dh, urdf=self._urdf, tool=self.tool)
        args.update(changes)
        return Robot(**args)

    def to(self, device=None, dtype=None) -> "Robot":
        """A copy with every tensor on ``device``/``dtype`` (None keeps the current one)."""
        device = device if device is not None else self.tcp_offset.device
        dtype = dtype if dtype is not None else self.tcp_offset.dtype
        mv = lambda t: t.to(device=device, dtype=dtype)  # noqa: E731
        return self._copy(lower=mv(self.lower), upper=mv(self.upper), max_velocity=mv(self.max_velocity),
                          fused=self._fused.to(device, dtype), spheres=self._sphere_set.to(device, dtype),
                          tcp_offset=mv(self.tcp_offset))

    def with_tcp(self, tcp_offset: Tensor) -> "Robot":
        """A copy whose TCP is ``flange @ tcp_offset`` (4x4, e.g. from URScript set_tcp)."""
        return self._copy(tcp_offset=tcp_offset.to(self.tcp_offset))

    def with_tool(self, tool) -> "Robot":
        """A copy carrying ``tool`` on its flange: an object with ``centers`` (A, 3, flange frame)
        and ``radii`` (A,) of spheres covering it (``spidp.planner.tool.Tool``). Its spheres join
        the robot's own under the link name ``"tool"``, so the planner and every check see them;
        ``robot.tool`` keeps the object for checks of its exact geometry. ``None`` removes it."""
        return self._copy(tool=tool)

    # ----------------------------------------------------------------------------- kinematics
    def _consts(self, q: Tensor) -> _FusedChain:
        f = self._fused
        if f.pre.device != q.device or f.pre.dtype != q.dtype:
            f = f.to(q.device, q.dtype)
        return f

    def _kinematics(self, like: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``_FusedChain.local_basis``, the last joint frame -> TCP transform (4, 4) and the joint
        axes (dof, 3) in ``like``'s dtype and device, kept per dtype/device (and TCP)."""
        key = (like.dtype, like.device)
        hit = self._kin_cache.get(key)
        if hit is not None and hit[0] is self.tcp_offset:
            return hit[1]
        f = self._consts(like)
        end = f.post @ self.tcp_offset.to(like)
        consts = (f.local_basis, end, f.axes)
        if not end.requires_grad:
            self._kin_cache[key] = (self.tcp_offset, consts)
            if like.device.type == "cpu":
                # transposed for ``_fk_numpy``'s layout: (dof, 16, 3) and the TCP offset's transpose
                self._kin_cache[key + ("numpy",)] = (np.ascontiguousarray(f.local_basis.numpy().transpose(0, 2, 1)),
                                                     np.ascontiguousarray(end.numpy().T))
        return consts

    def _fk_numpy(self, q: Tensor) -> Tensor:
        """``fk`` in numpy (``_fk_rows``), as (..., dof+1, 4, 4)."""
        return self._fk_frames(self._fk_rows(q), q)

    def _fk_frames(self, rows: np.ndarray, q: Tensor) -> Tensor:
        """``fk``'s frames (..., dof+1, 4, 4) from ``_fk_rows``' rows, in one transposing copy."""
        dof, n = self.dof, rows.shape[-1]
        out = np.empty((n, dof + 1, 4, 4), dtype=rows.dtype)
        out[:, :, 3] = _LAST_ROW
        np.copyto(out[:, :, :3], rows.transpose(3, 0, 1, 2))
        out = torch.from_numpy(out)
        return out if q.dim() == 2 else out.reshape(*q.shape[:-1], dof + 1, 4, 4)

    def _fk_rows(self, q: Tensor) -> np.ndarray:
        """``fk`` in numpy, for configurations without autograd on the CPU: the products of
        ``_chain_frames`` (in the same order: the same frames to the last bit here) in a transposed
        layout, every matrix entry a row of the N configurations, so each product along the chain
        is one einsum over contiguous rows (numpy's stacked 4x4 matmul makes a BLAS call per
        matrix, ~140 ns each): rows 0-2 of every frame, (dof+1, 3, 4, N). Against those
        matmuls: 0.6x the time at 256 configurations, 0.9x at 64, 1.2x at 16 (an einsum's call
        costs more than a tiny matmul's)."""
        self._kinematics(q)
        basis_t, end_t = self._kin_cache[(q.dtype, q.device, "numpy")]
        dof = self.dof
        flat = q.detach().reshape(-1, dof).contiguous()   # sin and cos of strided rows (theta's q half): 2-3x slower
        n = flat.shape[0]
        # [1, sin q, 1 - cos q] per joint (dof, 3, N); the sines and cosines by torch of the same
        # (N, dof) array as in ``fk``'s own path (its vectorized float64 sine is ~3x numpy's on a
        # few thousand angles), then transposed
        coef = np.empty((dof, 3, n), dtype=basis_t.dtype)
        coef[:, 0] = 1.0
        coef[:, 1] = torch.sin(flat).numpy().T
        np.subtract(1.0, torch.cos(flat).numpy().T, out=coef[:, 2])
        local = (basis_t @ coef).reshape(dof, 4, 4, n)               # every joint's transform
        frames = np.empty((dof + 1, 3, 4, _padded(n)), dtype=basis_t.dtype)[..., :n]   # rows 0-2
        frames[0] = local[0, :3]
        for j in range(1, dof):
            np.einsum("rkn,kcn->rcn", frames[j - 1], local[j], out=frames[j])
        np.matmul(end_t, frames[dof - 1], out=frames[dof])
        return frames

    def _numpy_fk(self, q: Tensor) -> bool:
        """Whether ``fk`` of ``q`` runs in numpy (``_fk_rows``)."""
        return q.device.type == "cpu" and q.dtype in (torch.float64, torch.float32) and not (
            torch.is_grad_enabled() and q.requires_grad) and self.tcp_offset.device.type == "cpu" \
            and not self.tcp_offset.requires_grad

    def fk_axes(self, q: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``fk(q)`` and its frames' ``_axes_origins``: where FK runs in numpy, the axes and origins
        are copied out of its rows (two strided torch copies fewer, the same numbers)."""
        if self._fused.axis_column is None or not self._numpy_fk(q):
            frames = self.fk(q)
            return (frames, *self._axes_origins(frames))
        rows = self._fk_rows(q)
        lead = q.shape[:-1] + (self.dof, 3)
        z, o = (np.ascontiguousarray(rows[:-1, :, k].transpose(2, 0, 1)) for k in (self._fused.axis_column, 3))
        return self._fk_frames(rows, q), torch.from_numpy(z).reshape(lead), torch.from_numpy(o).reshape(lead)

    def fk(self, q: Tensor) -> Tensor:
        """Joint frames (after each joint's rotation) and the TCP last: (..., dof) -> (..., dof+1, 4, 4).

        All joints' local transforms at once, one product with ``_FusedChain.local_basis``, then
        one 4x4 product per joint along the chain (about 20 small ops, whatever the batch);
        differentiated in q by ``_ChainFrames``, which saves only q for its backward."""
        if q.shape[-1] != self.dof:
            raise ValueError(f"expected {self.dof} joint values, got shape {tuple(q.shape)}")
        if self._numpy_fk(q):
            return self._fk_numpy(q)
        basis, end, _ = self._kinematics(q)
        flat = q.reshape(-1, self.dof)
        if torch.is_grad_enabled() and q.requires_grad and not (basis.requires_grad or end.requires_grad):
            out = _ChainFrames.apply(flat, basis, end)
        else:
            out = torch.stack(_chain_frames(flat, basis, end), -3)
        return out.reshape(*q.shape[:-1], self.dof + 1, 4, 4)

    def tcp_pose(self, q: Tensor) -> Tensor:
        """TCP pose in the base frame: (..., dof) -> (..., 4, 4)."""
        return self.fk(q)[..., -1, :, :]

    def _axes_origins(self, frames: Tensor) -> tuple[Tensor, Tensor]:
        """The joint axes and origins (..., dof, 3) in the base frame, from ``fk``'s frames; both
        contiguous (the frames' columns, strided, made the products with them 2-4x slower)."""
        k = self._fused.axis_column
        if k is not None:   # a column of each rotation, the product's numbers without the product
            z = frames[..., :-1, :3, k].contiguous()
        else:
            axes = self._kinematics(frames)[2]
            z = _const_matmul(frames[..., :-1, :3, :3], axes[..., None]).squeeze(-1)   # (..., dof, 3)
        return z, frames[..., :-1, :3, 3].contiguous()

    def tcp_jacobian(self, q: Tensor, frames: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """TCP pose and geometric Jacobian (base frame, rows [v; w]): (..., 4, 4), (..., 6, dof);
        ``frames``: ``fk(q)`` when the caller has it already."""
        frames = self.fk(q) if frames is None else frames
        z, o = self._axes_origins(frames)
        p = frames[..., -1, :3, 3]
        v = _cross(z, p[..., None, :] - o)
        return frames[..., -1, :, :], torch.cat((v, z), dim=-1).transpose(-1, -2)

    def _all_spheres(self, attachment: Attachment | None, like: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """(frame index per sphere, local centre, radii), attachment spheres last on the TCP frame."""
        idx, local, radii = self._sphere_frame.to(like.device), self._sphere_local.to(like), self._sphere_radii.to(like)
        if attachment is not None:
            n = attachment.centers.shape[0]
            idx = torch.cat((idx, torch.full((n,), self.dof, dtype=torch.long, device=like.device)))
            local = torch.cat((local, attachment.centers.to(like)))
            radii = torch.cat((radii, attachment.radii.to(like)))
        return idx, local, radii

    def _place(self, frames: Tensor, idx: Tensor, local: Tensor) -> Tensor:
        """Centres (..., S, 3) of spheres ``local`` (S, 3) on frames ``idx`` (S,; >= 0: base-fixed
        spheres are not in the model) of ``frames`` (..., F, 4, 4): one gather of the frames,
        one product with the homogeneous centres (an elementwise sum over the 4 columns measured
        4x slower). The planner keeps a ``placement`` matrix per sphere model and calls ``place``
        (faster from ~64 configurations on; made on each call here, it doubled the time of a
        few)."""
        return _const_matmul(frames[..., :3, :].index_select(-3, idx), homogeneous(local)).squeeze(-1)

    def spheres(self, q: Tensor, attachment: Attachment | None = None) -> tuple[Tensor, Tensor]:
        """Sphere centres (..., S, 3) in the base frame and radii (S,); S = robot + attachment."""
        idx, local, radii = self._all_spheres(attachment, q)
        return self._place(self.fk(q), idx, local), radii

    def sphere_jacobian(self, q: Tensor, attachment: Attachment | None = None) -> tuple[Tensor, Tensor, Tensor]:
        """Centres (..., S, 3), radii (S,), and d(centre)/dq (..., S, 3, dof) = z_j x (c - o_j)."""
        frames = self.fk(q)
        idx, local, radii = self._all_spheres(attachment, q)
        centers = self._place(frames, idx, local)
        z, o = self._axes_origins(frames)                                   # (..., dof, 3)
        lever = centers[..., :, None, :] - o[..., None, :, :]               # (..., S, dof, 3)
        jac = _cross(z[..., None, :, :], lever)
        joints = torch.arange(self.dof, device=q.device)
        mask = (joints[None, :] <= idx[:, None]).to(q.dtype)                # joint j moves sphere s
        return centers, radii, (jac * mask[..., None]).transpose(-1, -2)

    # ----------------------------------------------------------------------------- inverse kinematics
    def inverse_kinematics(self, pose: Tensor, q_seed: Tensor, max_iters: int = 200, tol: float = 1e-10,
                           damping: float = 1e-2) -> tuple[Tensor, Tensor]:
        """Batched damped least squares (Levenberg-Marquardt) to a TCP pose, within joint limits.

        ``pose`` (..., 4, 4), ``q_seed`` (..., dof). The converged solution nearest the given seed
        (sum of absolute joint differences) wins. Returns ``(q, converged)`` where converged means
        the squared error norm [position; rotation] is below ``tol``.

        For the shipped UR arms (``analytic_dh`` set) the candidates are the 8 closed-form solutions,
        each joint moved by 2 pi k nearest the seed within the limits, polished by LM; they cover
        every solution, so LM from ``q_seed`` runs only where none converged or the wrist is
        singular. Other robots run LM from the given seed. Where that fails, ``retry_ik`` retries.
        """
        batch = torch.broadcast_shapes(pose.shape[:-2], q_seed.shape[:-1])
        pose = pose.expand(*batch, 4, 4).reshape(-1, 4, 4)
        q0 = q_seed.expand(*batch, self.dof).reshape(-1, self.dof)
        if self.analytic_dh is not None and self.dof == 6:
            q, err = self._analytic_candidates(pose, q0, max_iters, tol, damping)
        else:
            q, err = self._lm_solve(pose[None], q0[None], max_iters, tol, damping)
        q_best, ok = self._nearest(q, err, q0, tol)
        return q_best.reshape(*batch, self.dof), ok.reshape(batch)

    def retry_ik(self, pose: Tensor, seed: Tensor, policy: IKRetry = IK_RETRY,
                 valid: Callable[[Tensor], Tensor] | None = None, tol: float = 1e-10) -> tuple[Tensor, Tensor]:
        """``inverse_kinematics`` from every seed of ``policy`` (``IKRetry``); per target the
        converged solution (and ``valid(q)``, when given) nearest ``seed`` (..., dof), and whether
        there is one."""
        seeds = policy.seeds(self, seed)
        q, ok = self.inverse_kinematics(pose.expand(len(seeds), *pose.shape), seeds, tol=tol,
                                        max_iters=policy.max_iters)
        if valid is not None:
            ok = ok & valid(q)
        dist = (q - seed).abs().sum(-1) + torch.where(ok, 0.0, math.inf)
        best = dist.argmin(0)
        pick = torch.gather(q, 0, best[None, ..., None].expand(1, *q.shape[1:])).squeeze(0)
        return pick, torch.gather(ok, 0, best[None]).squeeze(0)

    def _analytic_candidates(self, pose: Tensor, q0: Tensor, max_iters: int, tol: float,
                             damping: float) -> tuple[Tensor, Tensor]:
        """The 8 closed-form solutions, each joint moved by 2 pi k nearest ``q0`` within the limits
        and polished by LM; LM from ``q0`` itself only where none of them converged or the wrist is
        singular (sin q5 ~ 0: a continuum of solutions, one of which may lie nearer the seed).
        Returns candidates (9, B, dof) and squared errors (9, B) (inf where not tried)."""
        lo, hi = self.lower.to(q0), self.upper.to(q0)
        flange = pose @ torch.linalg.inv(self.tcp_offset.to(pose))
        sols = ur_analytic_ik(flange, self.analytic_dh)                      # (8, B, 6)
        two_pi = 2 * math.pi
        sols = sols + two_pi * torch.round((q0 - sols) / two_pi)
        sols = torch.where(sols > hi, sols - two_pi, sols)
        sols = torch.where(sols < lo, sols + two_pi, sols)
        valid = ~torch.isnan(sols).any(-1)                 # unreachable branches are skipped
        q = torch.cat((q0[None], torch.where(valid[..., None], sols, q0)))
        err = torch.full(q.shape[:-1], math.inf, dtype=q.dtype, device=q.device)
        target = pose.expand(9, *pose.shape)
        rows = torch.cat((torch.zeros_like(valid[:1]), valid))
        q[rows], err[rows] = self._lm_solve(target[rows], q[rows], max_iters, tol, damping)
        singular = (valid & (torch.sin(sols[..., 4]).abs() < 1e-6)).any(0)
        need = ~(err[1:] < tol).any(0) | singular
        if bool(need.any()):
            q[0, need], err[0, need] = self._lm_solve(pose[need], q0[need], max_iters, tol, damping)
        return q, err

    @staticmethod
    def _nearest(q: Tensor, err: Tensor, q0: Tensor, tol: float) -> tuple[Tensor, Tensor]:
        """Per target, the converged candidate (of N, (N, B, dof)) nearest q0 (else the best)."""
        ok = err < tol
        dist = (q - q0).abs().sum(-1) + torch.where(ok, 0.0, math.inf) + err
        dist = torch.where(ok.any(0, keepdim=True), dist, err)       # none converged: least error
        best = dist.argmin(0)
        cols = torch.arange(q.shape[1], device=q.device)
        return q[best, cols], ok[best, cols]

    def _pose_error(self, q: Tensor, target: Tensor) -> tuple[Tensor, Tensor]:
        t, jac = self.tcp_jacobian(q)
        e = torch.cat((target[..., :3, 3] - t[..., :3, 3], rotation_error(t[..., :3, :3], target[..., :3, :3])), -1)
        return e, jac

    def _lm_solve(self, target: Tensor, q: Tensor, max_iters: int, tol: float, damping: float):
        """LM on every row of (..., dof) at once; a row leaves the batch once polished well below
        ``tol`` (err < 1e-8 tol: one or two quadratic steps after crossing it) or stalled (damping
        at its cap and the step still rejected)."""
        shape = q.shape
        lo, hi = self.lower.to(q), self.upper.to(q)
        target = target.reshape(-1, 4, 4)
        q = q.reshape(-1, self.dof).clamp(lo, hi)
        e, jac = self._pose_error(q, target)
        err = (e * e).sum(-1)
        lam = torch.full_like(err, damping)
        eye = torch.eye(6, dtype=q.dtype, device=q.device)
        polish = tol * 1e-8
        active = (err >= polish).nonzero().flatten()
        for _ in range(max_iters):
            if active.numel() == 0:
                break
            qa, ea, ja, la, erra = q[active], e[active], jac[active], lam[active], err[active]
            jt = ja.transpose(-1, -2)
            jjt = ja @ jt + (la * la)[:, None, None] * eye
            dq = (jt @ torch.linalg.solve(jjt, ea[:, :, None])).squeeze(-1)
            q_new = (qa + dq).clamp(lo, hi)
            e_new, j_new = self._pose_error(q_new, target[active])
            err_new = (e_new * e_new).sum(-1)
            better = err_new < erra
            q[active] = torch.where(better[:, None], q_new, qa)
            e[active] = torch.where(better[:, None], e_new, ea)
            jac[active] = torch.where(better[:, None, None], j_new, ja)
            err[active] = torch.where(better, err_new, erra)
            lam_new = torch.where(better, (la * 0.5).clamp_min(1e-6), (la * 4.0).clamp_max(1e3))
            lam[active] = lam_new
            keep = (err[active] >= polish) & ~(~better & (la >= 1e3))
            active = active[keep]
        return q.reshape(shape), err.reshape(shape[:-1])
