"""Shadow skills for contact: spiral search, insertion and force-controlled placing.

The analytic priors below are smooth in every parameter so that gradients are informative.
Task quantities (hole position and its uncertainty, capture clearance, force bands, the
support surface) come from the ``[task]`` table of the scene or config file; the defaults are
listed in ``TASK_DEFAULTS`` and in docs/skills.md.

SpiralSearch: an Archimedean spiral r = pitch * theta / (2 pi) in the plane normal to the tool
axis, centred on the TCP position where the search starts (the approach pose), out to the
spiral extents at ``speed``. The hole is one of M Monte-Carlo samples of the declared
uncertainty (drawn once per optimization with the seeded generator, so the objective is
deterministic). A sample is found with probability
    covered(rho / extent) * capture(pitch) * force_ok(contact_force, speed)
with smooth sigmoids. The search first descends from the TCP to the part's surface (the hole's
height, along the tool z) at ``approach_speed`` (10 mm/s); the spiral then reaches a hole at
distance rho once it has covered rho minus the capture clearance, after
pi (rho - c)^2 / (pitch * speed), and the whole pattern takes pi R^2 / (pitch * speed). Success
is the mean found probability, duration the expected search time (unfound samples take the whole
pattern).

Insert: success = sigmoid((F - F_lo)/w) * sigmoid((F_hi - F)/w) * sigmoid((v_max - speed)/w_v);
duration = depth / speed + settle.

Place: force-controlled placing, slow over the whole placing motion: the line to the target and
then the descent until contact with the support surface both run at ``speed`` (ramps of
``place_acceleration``, 1.2 m/s^2 by default, movel's). The gap between the held object's lowest
point and the support is measured in the scene's SDF (or against ``support_z``), so the duration
grows with the length of the placing motion (start to target, target to the surface); success
depends on the contact force staying in its band.
"""
from __future__ import annotations

import math

import torch
from torch import Tensor

from spidp.motion import trapezoid_duration
from spidp.robot import solve_ik
from spidp.signatures import default_table
from spidp.skill import SKILL_TASK_DEFAULTS, RobotState, ShadowSkill, SkillContext, SkillOutput, Statement

_TABLE = default_table()

TASK_DEFAULTS = SKILL_TASK_DEFAULTS  # the shadow skills' task defaults (spidp.params.task)
PLACE_ACCELERATION = 1.2             # m/s^2, ramp of the placing motion unless [task] place_acceleration says otherwise
OBJECT_SIZE = {"cup": (0.04, 0.10), "wine_glass": (0.035, 0.16), "peg": (0.004, 0.04)}  # m: radius, height from the TCP
APPROACH_SPEED = 0.01                # m/s, a search descends to the part's surface at this speed unless [task] approach_speed says
SMOOTH = 0.02                        # width of the smooth clamp of the spiral radius still to cover (in units of the extents)


def object_size(task, holding: str | None) -> tuple[float, float]:
    """The held object's real cylinder (radius, height: m from the TCP along the tool z) that
    stands on the support when placed: ``[task] object_radius`` / ``object_height``, else the
    task object's size (``OBJECT_SIZE``); a peg's tip is the TCP, nothing held: the TCP."""
    if holding is None or holding not in OBJECT_SIZE:
        return 0.0, 0.0
    radius, height = OBJECT_SIZE[holding]
    radius = float(task.get("object_radius", radius))
    height = 0.0 if holding == "peg" else float(task.get("object_height", height))
    return radius, height


def task_value(ctx: SkillContext, key: str):
    return ctx.task.get(key, TASK_DEFAULTS[key])


def _band(x: Tensor, lo: float, hi: float, width: float) -> Tensor:
    return torch.sigmoid((x - lo) / width) * torch.sigmoid((hi - x) / width)


def _scalar(args, name: str, ctx: SkillContext, k: int) -> Tensor:
    return ctx.tensor(args[name]).reshape(-1).expand(k) if args[name] is not None else None


class SpiralSearch(ShadowSkill):
    signatures = (_TABLE.lookup("SpiralSearch"),)
    doc = "Archimedean spiral search under hole-position uncertainty"

    def hole_samples(self, ctx: SkillContext, centre: Tensor, index: int = 0) -> Tensor:
        """(M, 3) hole positions: the declared hole nearest the initial search centre (``[[task.hole]]``
        entries with a ``position``; default: the search centre itself) plus Gaussian in-plane
        noise and a uniform offset of up to +-position_uncertainty along uncertainty_axis."""
        key = ("hole_samples", index)
        if key not in ctx.cache:
            m = int(task_value(ctx, "monte_carlo_samples"))
            gen = ctx.generator or torch.Generator().manual_seed(0)
            hole = self.nearest_hole(ctx, centre, index)
            base = ctx.tensor(hole["position"]) if hole is not None else centre.detach()[0]
            noise = torch.randn(m, 3, generator=gen, dtype=torch.float64).to(ctx.device, ctx.dtype)
            noise[:, 2] = 0.0
            u = 2.0 * torch.rand(m, 1, generator=gen, dtype=torch.float64).to(ctx.device, ctx.dtype) - 1.0
            axis = ctx.tensor(task_value(ctx, "uncertainty_axis"))
            ctx.cache[key] = base + noise * float(task_value(ctx, "hole_sigma")) \
                + u * float(task_value(ctx, "position_uncertainty")) * axis / axis.norm()
        return ctx.cache[key]

    def nearest_hole(self, ctx: SkillContext, centre: Tensor, index: int = 0) -> dict | None:
        """The ``[[task.hole]]`` with a ``position`` nearest the initial search centre (None: none declared)."""
        key = ("nearest_hole", index)
        if key not in ctx.cache:
            c0 = centre.detach()[0]
            holes = [h for h in ctx.task.get("hole", []) if "position" in h]
            ctx.cache[key] = min(holes, key=lambda h: float((ctx.tensor(h["position"]) - c0).norm())) if holes else None
        return ctx.cache[key]

    def capture_clearance(self, ctx: SkillContext, hole: dict | None) -> float:
        """How close the peg must pass the hole's centre to drop in: the radial clearance of the
        task's one peg (``peg_diameter``) in the hole (its ``diameter``) when both are declared, so
        a wider hole tolerates a coarser pitch; else ``capture_clearance``. A peg that does not
        fit gets a vanishing clearance (never found)."""
        peg = ctx.task.get("peg_diameter")
        if peg is None or hole is None or "diameter" not in hole:
            return float(task_value(ctx, "capture_clearance"))
        return max(0.5 * (float(hole["diameter"]) - float(peg)), 1e-6)

    def forward(self, stmt: Statement, args, state: RobotState, ctx: SkillContext) -> SkillOutput:
        k = state.q.shape[0]
        tcp = ctx.robot.tcp_pose(state.q)                                # (K, 4, 4)
        centre, rot = tcp[:, :3, 3], tcp[:, :3, :3]
        ext = ctx.tensor(args["spiral_extents"])
        if ext.dim() >= 2:                     # (K or 1, 1 or 2): per start, one value or [ex, ey]
            ext = ext.reshape(ext.shape[0], -1).expand(k, -1)
        elif ext.numel() in (1, k):            # a scalar, or one scalar per start (a scalar parameter)
            ext = ext.reshape(-1, 1).expand(k, 1)
        else:                                  # one [ex, ey] for every start
            ext = ext.reshape(1, -1).expand(k, -1)
        ex, ey = ext[:, 0], ext[:, -1]
        force = _scalar(args, "contact_force", ctx, k)
        pitch = self.scalar(args, "pitch", ctx, k)
        speed = self.scalar(args, "speed", ctx, k)
        holes = self.hole_samples(ctx, centre, stmt.index)                           # (M, 3)
        d = holes[None] - centre[:, None]                                # (K, M, 3)
        local = (rot.transpose(-1, -2)[:, None] @ d[..., None]).squeeze(-1)
        rho_e = torch.sqrt((local[..., 0] / ex[:, None]) ** 2 + (local[..., 1] / ey[:, None]) ** 2 + 1e-12)
        covered = torch.sigmoid((1.0 - rho_e) / 0.05)
        cap = self.capture_clearance(ctx, self.nearest_hole(ctx, centre, stmt.index))
        capture = torch.sigmoid((2.0 * cap - pitch) / (0.1 * cap))
        f_min = float(task_value(ctx, "search_force_min")) + float(task_value(ctx, "search_force_per_speed")) * speed
        force_ok = torch.sigmoid((force - f_min) / 1.0) * torch.sigmoid((float(task_value(ctx, "search_force_max")) - force) / 1.0)
        found = covered * (capture * force_ok)[:, None]                  # (K, M)
        # time: the descent under force control from the TCP to the part's surface (at the hole's
        # height, along the tool z), then the spiral out to where it passes within the capture
        # clearance of the hole (the whole pattern when it misses it)
        area_rate = pitch * speed                                        # m^2/s swept
        if self.nearest_hole(ctx, centre, stmt.index) is not None:     # without a declared part: no descent
            gap = (d * rot[:, None, :, 2]).sum(-1).clamp_min(0.0)        # (K, M) to the surface along the tool z
            t_descent = gap / float(ctx.task.get("approach_speed", APPROACH_SPEED))
        else:
            t_descent = torch.zeros_like(rho_e)
        reach = SMOOTH * torch.nn.functional.softplus((rho_e - cap / torch.sqrt(ex * ey)[:, None]) / SMOOTH)
        t_found = math.pi * reach ** 2 * (ex * ey)[:, None] / area_rate[:, None] + t_descent
        t_full = (math.pi * ex * ey / area_rate)[:, None] + t_descent
        duration = (found * t_found + (1.0 - found) * t_full).mean(-1)
        success = found.mean(-1)
        # predicted TCP path: the spiral up to the expected search time
        n = ctx.samples
        s = torch.linspace(0.0, 1.0, n, dtype=ctx.dtype, device=ctx.device)
        r_end = torch.sqrt((duration * area_rate / math.pi).clamp_min(1e-12)).clamp(max=torch.maximum(ex, ey))
        radius = r_end[:, None] * torch.sqrt(s)[None]
        theta = 2.0 * math.pi * radius / pitch[:, None]
        offs = torch.stack((radius * torch.cos(theta), radius * torch.sin(theta), torch.zeros_like(radius)), -1)
        path = tcp[:, None].expand(k, n, 4, 4).clone()
        path[..., :3, 3] = centre[:, None] + (rot[:, None] @ offs[..., None]).squeeze(-1)
        wrench = torch.zeros(k, n, 6, dtype=ctx.dtype, device=ctx.device)
        wrench[..., 2] = force[:, None]
        q = state.q[:, None].expand(k, n, -1)
        return SkillOutput(q=q, tcp=path, wrench=wrench, duration=duration, success=success, end=state,
                           terms={"contact_force": force})


class Insert(ShadowSkill):
    signatures = (_TABLE.lookup("Insert"),)
    doc = "force-controlled insertion along the tool axis"

    def forward(self, stmt: Statement, args, state: RobotState, ctx: SkillContext) -> SkillOutput:
        k = state.q.shape[0]
        depth = _scalar(args, "depth", ctx, k)
        force = _scalar(args, "pushing_force", ctx, k)
        speed = self.scalar(args, "speed", ctx, k)
        success = _band(force, float(task_value(ctx, "insert_force_min")), float(task_value(ctx, "insert_force_max")), 1.5) \
            * torch.sigmoid((float(task_value(ctx, "insert_speed_max")) - speed) / 0.002)
        duration = depth.abs() / speed + 0.1
        tcp0 = ctx.robot.tcp_pose(state.q)
        end_pose = tcp0.clone()
        end_pose[:, :3, 3] = tcp0[:, :3, 3] + depth[:, None] * tcp0[:, :3, 2]
        q1 = solve_ik(ctx.robot, end_pose, state.q, what=f"insertion end at line {stmt.line}",
                      cache=ctx.cache, key=("ik", stmt.index, "end"))
        n = ctx.samples
        s = torch.linspace(0.0, 1.0, n, dtype=ctx.dtype, device=ctx.device)
        q = state.q[:, None] + s[None, :, None] * (q1 - state.q)[:, None]
        wrench = torch.zeros(k, n, 6, dtype=ctx.dtype, device=ctx.device)
        wrench[..., 2] = force[:, None]
        return SkillOutput(q=q, tcp=ctx.robot.tcp_pose(q), wrench=wrench, duration=duration, success=success,
                           end=RobotState(q1, state.attachment, state.holding), terms={"contact_force": force})


class Place(ShadowSkill):
    signatures = (_TABLE.lookup("Place"),)
    doc = "move to the target, then descend until contact: all of it force-controlled at the placing speed"

    def pure(self, stmt: Statement, args) -> bool:
        return True

    def support_gap(self, pose: Tensor, state: RobotState, ctx: SkillContext) -> Tensor:
        """Vertical gap (K,) between the held object's (or the TCP's) lowest point and the support."""
        att = state.attachment
        if att is not None:
            c = (pose[:, None, :3, :3] @ att.centers.to(pose)[None, :, :, None]).squeeze(-1) + pose[:, None, :3, 3]
            r = att.radii.to(pose)
        else:
            c, r = pose[:, None, :3, 3], pose.new_zeros(1)
        if ctx.sdf is not None:
            dist, _ = ctx.sdf.query(c)
            gaps = dist - r
        else:
            gaps = c[..., 2] - r - float(ctx.task.get("support_z", 0.0))
        return -0.002 * torch.logsumexp(-gaps / 0.002, dim=-1)

    def descent(self, pose: Tensor, state: RobotState, ctx: SkillContext) -> Tensor:
        """How far (K,) the held object's real bottom (its rim and centre, ``OBJECT_SIZE``; the TCP
        when nothing is held, the tip for a peg) descends from ``pose`` to its support: the time of
        the descent. The covering spheres of ``support_gap`` reach lower (conservative, for the
        clearance term), so they would cut the descent short."""
        radius, height = object_size(ctx.task, state.holding)
        a = torch.linspace(0.0, 2.0 * math.pi, 17, dtype=pose.dtype, device=pose.device)[:-1]
        rim = torch.stack((radius * torch.cos(a), radius * torch.sin(a), torch.full_like(a, height)), -1)
        local = torch.cat((rim, rim.new_tensor([[0.0, 0.0, height]])))
        points = (pose[:, None, :3, :3] @ local[None, :, :, None]).squeeze(-1) + pose[:, None, :3, 3]
        if ctx.sdf is not None:
            gaps = ctx.sdf.query(points)[0]
        else:
            gaps = points[..., 2] - float(ctx.task.get("support_z", 0.0))
        return gaps.amin(-1)

    def forward(self, stmt: Statement, args, state: RobotState, ctx: SkillContext) -> SkillOutput:
        k = state.q.shape[0]
        target = ctx.tensor(args["target"]).expand(k, 4, 4)
        force = self.scalar(args, "force", ctx, k)
        speed = self.scalar(args, "speed", ctx, k)
        tcp0 = ctx.robot.tcp_pose(state.q)
        travel = (target[:, :3, 3] - tcp0[:, :3, 3]).norm(dim=-1)
        accel = float(ctx.task.get("place_acceleration", PLACE_ACCELERATION))
        t_move = trapezoid_duration(travel, speed, ctx.tensor(accel).expand(k))
        clearance = self.support_gap(target, state, ctx)   # < 0: the object is inside the support
        gap = self.descent(target, state, ctx).clamp_min(0.0)
        duration = t_move + gap / speed + float(task_value(ctx, "place_settle"))
        success = _band(force, float(task_value(ctx, "place_force_min")), float(task_value(ctx, "place_force_max")), 1.0)
        contact = target.clone()
        contact[:, 2, 3] = target[:, 2, 3] - gap
        q_t = solve_ik(ctx.robot, target, state.q, what=f"place target at line {stmt.line}",
                       cache=ctx.cache, key=("ik", stmt.index, "target"))
        q_c = solve_ik(ctx.robot, contact, q_t, what=f"place contact pose at line {stmt.line}",
                       cache=ctx.cache, key=("ik", stmt.index, "contact"))
        n = ctx.samples
        s = torch.linspace(0.0, 1.0, n, dtype=ctx.dtype, device=ctx.device)[None, :, None]
        half = n // 2
        q = torch.cat((state.q[:, None] + s[:, :half] / s[:, half - 1:half] * (q_t - state.q)[:, None],
                       q_t[:, None] + (s[:, half:] - s[:, half:half + 1]) / (1 - s[:, half:half + 1]).clamp_min(1e-9)
                       * (q_c - q_t)[:, None]), 1)
        wrench = torch.zeros(k, n, 6, dtype=ctx.dtype, device=ctx.device)
        wrench[:, -1, 2] = force
        return SkillOutput(q=q, tcp=ctx.robot.tcp_pose(q), wrench=wrench, duration=duration, success=success,
                           end=RobotState(q_c, state.attachment, state.holding),
                           # the motion to the target must not end in the support: the clearance objective
                           # keeps the held object [task] clearance_margin above it there
                           terms={"contact_force": force, "place_gap": gap, "clearance": clearance})
