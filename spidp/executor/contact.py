"""The executor's own contact physics: a time-stepped model of the peg (or held object) against
the real geometry of the part. Nothing here is shared with the shadow skills (skills/contact.py):
those are smooth priors for gradients; this is the ground truth the optimized program is judged
against. Every number is listed in ``DEFAULTS`` (overridable in the ``[task]`` table) and in
docs/executor.md.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

DEFAULTS = {
    # part and hole noise (drawn once per run from the seed)
    "part_offset": [0.0, 0.0, 0.0],     # m, a known systematic offset of the part (holes and surface)
    "position_uncertainty": 0.0,        # m, the part is offset uniformly by up to +- this ...
    "uncertainty_axis": [1.0, 0.0, 0.0],  # ... along this base-frame axis
    "hole_sigma": 0.0003,               # m, in-plane std. dev. of each hole around its nominal position
    "friction": 0.3,                    # Coulomb coefficient peg/part surface (mean)
    "friction_sigma": 0.05,             # std. dev. of the coefficient per run (clipped to >= 0.02)
    # peg and hole geometry
    "peg_diameter": 0.008,              # m, one peg for every hole (as the MuJoCo judge): hole size matters
    "chamfer": 0.0005,                  # m, chamfer width (and depth) at the hole's edge
    "capture_depth": 0.005,             # m, how far the peg sinks when it drops into the hole
    # force control (lateral compliance of the search, force build-up)
    "effective_mass": 0.5,              # kg, moving mass seen by the contact
    "lateral_stiffness": 10000.0,       # N/m, force-controlled robot pulling the peg laterally
    "lateral_damping_ratio": 0.7,
    "force_time_constant": 0.02,        # s, first-order lag of the force controller
    "approach_speed": 0.01,             # m/s, descent under force control until first contact
    "max_contact_gap": 0.02,            # m, a search/place that starts farther from contact fails
    "search_servo_dt": 0.008,           # s, servo period of a URScript spiral def (angle step per cycle)
    # insertion
    "insert_normal_force": 10.0,        # N, wall normal force of the peg in the hole (friction: mu * this)
    "insert_damping": 2000.0,           # N s/m, insertion speed = (F - friction) / damping, <= commanded speed
    "insert_force_max": 45.0,           # N, jamming above this (mean) ...
    "jam_force_sigma": 3.0,             # N, ... with this std. dev. per run
    "jam_depth": 0.002,                 # m, a jam occurs this far into the insertion
    "insert_timeout": 10.0,             # s, an insertion that has not reached its depth fails
    # placing
    "contact_stiffness": 20000.0,       # N/m, object/support contact
    "place_force_min": 2.0,             # N, below: the object is not seated
    "place_force_max": 25.0,            # N, above: damage
    "place_max_travel": 0.1,            # m, descent without contact beyond this fails
    "place_speed_default": 0.05,
    "place_acceleration": 1.2,          # m/s^2, ramp of the placing motion (movel's default), at the placing speed
    # where the task object stands before it is grasped (its placing error: the gripper holds it where it is)
    "object_position": None,            # [x, y, z] base frame, centre of its bottom; None: it appears in the gripper
    "object_position_sigma": 0.0005,    # m, in-plane std. dev. of that standing position per run
    "gripper_time": 0.5,                # s, close/open time of the gripper
}

OBJECTS = {"cup": (0.04, 0.10), "wine_glass": (0.035, 0.16), "peg": (None, 0.04)}   # radius, height (m) from the TCP


def value(task: dict, key: str):
    v = task.get(key)
    return DEFAULTS[key] if v is None else v


@dataclass
class Hole:
    name: str
    nominal: np.ndarray      # (3,) centre of the opening, base frame
    true: np.ndarray         # (3,) after part offset and noise
    diameter: float
    depth: float


@dataclass
class World:
    """One sampled realisation of the task's uncertainty."""

    holes: list[Hole]
    part_shift: np.ndarray   # (3,) total part offset applied
    friction: float
    jam_force: float
    task: dict = field(default_factory=dict)
    object_start: np.ndarray | None = None    # (4, 4) grasp frame of the standing task object (``standing_pose``)
    released: list = field(default_factory=list)   # (4, 4) grasp frame of the object where each release left it

    @property
    def object_final(self) -> np.ndarray | None:
        """Where the task object ended up: its last release (None: never released)."""
        return self.released[-1] if self.released else None

    @classmethod
    def sample(cls, task: dict, rng: np.random.Generator) -> "World":
        axis = np.asarray(value(task, "uncertainty_axis"), dtype=float)
        axis = axis / max(np.linalg.norm(axis), 1e-12)
        u = rng.uniform(-1.0, 1.0)
        shift = np.asarray(value(task, "part_offset"), dtype=float) + u * float(value(task, "position_uncertainty")) * axis
        mu = max(0.02, rng.normal(float(value(task, "friction")), float(value(task, "friction_sigma"))))
        jam = rng.normal(float(value(task, "insert_force_max")), float(value(task, "jam_force_sigma")))
        sigma = float(value(task, "hole_sigma"))
        holes = []
        for i, h in enumerate(task.get("hole", []) or []):
            if "position" not in h:
                continue
            nominal = np.asarray(h["position"], dtype=float)
            noise = np.array([rng.normal(0, sigma), rng.normal(0, sigma), 0.0])
            holes.append(Hole(str(h.get("name", f"hole{i}")), nominal, nominal + shift + noise,
                              float(h.get("diameter", 0.01)), float(h.get("depth", 0.05))))
        return cls(holes, shift, float(mu), float(jam), dict(task))

    def part_poses(self, scene) -> dict[str, np.ndarray]:
        """The part where this run put it: every obstacle that a declared hole opens into (the
        hole's nominal centre on its top face) at its pose moved by ``part_shift``, by name. Both
        judges collide and measure against the part there (the output check: where declared)."""
        out: dict[str, np.ndarray] = {}
        for o in (scene.obstacles if scene is not None else []):
            bounds = obstacle_bounds(o)
            if bounds is None:
                continue
            lo, hi = bounds
            inv = np.linalg.inv(o.pose_np)
            for h in self.holes:
                p = (inv @ np.append(h.nominal, 1.0))[:3]
                if abs(p[2] - hi[2]) < 1e-3 and np.all(p[:2] > lo[:2]) and np.all(p[:2] < hi[:2]):
                    pose = o.pose_np.copy()
                    pose[:3, 3] += self.part_shift
                    out[o.name] = pose
                    break
        return out

    def nearest_hole(self, p: np.ndarray) -> Hole | None:
        if not self.holes:
            return None
        return min(self.holes, key=lambda h: float(np.linalg.norm((h.nominal - p)[:2])))

    def peg_radius(self) -> float:
        """The one peg of the task, the same for every hole (``peg_diameter``)."""
        return 0.5 * float(value(self.task, "peg_diameter"))

    def capture_radius(self, hole: Hole) -> float:
        """The peg drops when its centre comes this close to the hole's centre: the radial
        clearance plus the chamfer, so a wider hole is easier to find. A peg as wide as the
        hole or wider never drops (-1)."""
        clearance = 0.5 * hole.diameter - self.peg_radius()
        return clearance + float(value(self.task, "chamfer")) if clearance > 0.0 else -1.0

    def drop_dwell(self, force: float) -> float:
        """Time the peg centre must stay inside the capture disc to drop in under ``force``: the
        force controller's lag plus the time to fall the chamfer depth h under F (h = F t^2 / 2m).
        A faster search passes the disc in less time, so it needs more force."""
        if force <= 0.0:
            return math.inf
        h = float(value(self.task, "chamfer"))
        m = float(value(self.task, "effective_mass"))
        return float(value(self.task, "force_time_constant")) + math.sqrt(2.0 * h * m / force)


def obstacle_bounds(obstacle) -> tuple[np.ndarray, np.ndarray] | None:
    """The local bounding box (lo, hi) of a box or mesh obstacle, None for other kinds."""
    if obstacle.kind == "box":
        half = 0.5 * np.asarray(obstacle.size, dtype=float)
        return -half, half
    if obstacle.kind == "mesh":
        lo, hi = obstacle.mesh.bounds
        return np.asarray(lo, dtype=float), np.asarray(hi, dtype=float)
    return None


@dataclass
class SearchResult:
    found: bool
    times: list[float]              # per control step, relative to the search start
    positions: list[np.ndarray]     # peg centre (3,) per step
    forces: list[np.ndarray]        # reaction wrench (6,) on the TCP per step, base frame
    events: list[str]
    hole: Hole | None


def spiral_search(world: World, start: np.ndarray, rot: np.ndarray, extents: tuple[float, float], pitch: float,
                  force: float, dt: float, speed: float | None = None, angle_step: float | None = None,
                  time_limit: float = 120.0) -> SearchResult:
    """Time-step a force-controlled Archimedean spiral search from the TCP position ``start``
    with tool rotation ``rot`` (the spiral lies in the tool xy plane). The commanded point moves
    along r = pitch * theta / 2 pi at tangential ``speed`` (skill) or ``angle_step`` rad per servo
    cycle (URScript def); a spring-damper pulls the peg after it against Coulomb friction
    mu * F. The peg first descends at ``approach_speed`` until it touches the part surface (the
    top face at the hole's height). It drops when its centre has stayed within the capture
    radius for ``drop_dwell(F)``."""
    task = world.task
    events: list[str] = []
    hole = world.nearest_hole(start)
    if hole is None:
        events.append("no hole declared in [task]: searching a flat surface at the start height")
        surface_z = float(start[2])
    else:
        surface_z = float(hole.true[2])
    times, positions, forces = [], [], []
    t = 0.0
    p = np.array(start, dtype=float)
    gap = p[2] - surface_z
    if gap > float(value(task, "max_contact_gap")):
        events.append(f"no contact: the tool is {gap * 1000:.1f} mm above the part surface")
        return SearchResult(False, [0.0], [p.copy()], [np.zeros(6)], events, hole)
    if force <= 0.0:
        events.append("no contact force: the peg does not press on the surface")
    v_app = float(value(task, "approach_speed"))
    while p[2] > surface_z + 1e-9 and force > 0.0:           # descend to contact under force control
        t += dt
        p[2] = max(surface_z, p[2] - v_app * dt)
        times.append(t), positions.append(p.copy()), forces.append(np.zeros(6))
    if p[2] < surface_z:                                      # started below the surface (inside the part)
        p[2] = surface_z
    centre = p.copy()
    m = float(value(task, "effective_mass"))
    k = float(value(task, "lateral_stiffness"))
    c = 2.0 * float(value(task, "lateral_damping_ratio")) * math.sqrt(k * m)
    tau_f = float(value(task, "force_time_constant"))
    mu = world.friction
    ex, ey = extents
    b = pitch / (2.0 * math.pi)
    theta = 0.0
    peg = centre[:2].copy()
    u = np.zeros(2)
    f_n = 0.0
    dwell = 0.0
    cap = world.capture_radius(hole) if hole is not None else -1.0
    need = world.drop_dwell(force)
    sub = 8
    h = dt / sub
    servo = float(value(task, "search_servo_dt"))
    x_axis, y_axis = rot[:, 0], rot[:, 1]
    t0 = t
    while True:
        # commanded spiral point (ellipse-scaled to the extents)
        r = b * theta
        if r >= max(ex, ey) or t - t0 > time_limit:
            events.append(f"pattern finished without finding the hole (r = {r * 1000:.2f} mm)")
            break
        if angle_step is not None:
            theta += angle_step * dt / servo
        else:
            theta += speed * dt / math.sqrt(r * r + b * b)
        r = b * theta
        scale_x, scale_y = (ex / max(ex, ey), ey / max(ex, ey))
        off = r * math.cos(theta) * scale_x * x_axis + r * math.sin(theta) * scale_y * y_axis
        target = centre[:2] + off[:2]
        for _ in range(sub):                                 # semi-implicit Euler with Coulomb friction
            f_n += (force - f_n) * (1.0 - math.exp(-h / tau_f))
            spring = k * (target - peg) - c * u
            u = u + h * spring / m
            fric = mu * f_n * h / m
            sp = float(np.linalg.norm(u))
            u = np.zeros(2) if sp <= fric else u * (1.0 - fric / sp)
            peg = peg + h * u
        t += dt
        sp = float(np.linalg.norm(u))
        fr = -mu * f_n * u / sp if sp > 1e-9 else np.zeros(2)
        pos = np.array([peg[0], peg[1], surface_z])
        times.append(t), positions.append(pos), forces.append(np.array([-fr[0], -fr[1], f_n, 0, 0, 0]))
        if hole is not None:
            if float(np.linalg.norm(peg - hole.true[:2])) <= cap:
                dwell += dt
                if dwell >= need:
                    depth = float(value(task, "capture_depth"))
                    pos = np.array([hole.true[0], hole.true[1], surface_z - depth])
                    t += dt
                    times.append(t), positions.append(pos), forces.append(np.array([0, 0, force, 0, 0, 0.0]))
                    events.append(f"peg dropped into {hole.name} at t = {t:.3f} s "
                                  f"({float(np.linalg.norm((hole.true - centre)[:2])) * 1000:.2f} mm from the start)")
                    return SearchResult(True, times, positions, forces, events, hole)
            else:
                dwell = 0.0
    return SearchResult(False, times, positions, forces, events, hole)


@dataclass
class InsertResult:
    success: bool
    times: list[float]
    progress: list[float]          # m along the tool axis from the start
    forces: list[float]            # N along the tool axis
    events: list[str]


def insertion(world: World, in_hole: bool, depth: float, force: float, speed: float, dt: float,
              already: float = 0.0) -> InsertResult:
    """Push ``depth`` along the tool axis with ``force`` at up to ``speed``. The force builds up
    with the force controller's lag; the peg advances at min(speed, (F - mu N) / damping); beyond
    the jam force (noisy per run) it wedges at ``jam_depth``; a peg that is not in a hole pushes
    on the surface and does not advance."""
    task = world.task
    tau = float(value(task, "force_time_constant"))
    b = float(value(task, "insert_damping"))
    f_fric = world.friction * float(value(task, "insert_normal_force"))
    jam_at = float(value(task, "jam_depth"))
    limit = float(value(task, "insert_timeout"))
    times, prog, forces, events = [], [], [], []
    t, x, f = 0.0, 0.0, 0.0
    target = abs(depth) - already
    if target <= 0:
        return InsertResult(True, [dt], [0.0], [force], ["already at depth"])
    while True:
        t += dt
        f += (force - f) * (1.0 - math.exp(-dt / tau))
        if not in_hole:
            times.append(t), prog.append(x), forces.append(f)
            if t >= 5 * tau:
                events.append("peg is not in a hole: it pushes on the surface and does not advance")
                return InsertResult(False, times, prog, forces, events)
            continue
        if f > world.jam_force and x >= jam_at:
            times.append(t), prog.append(x), forces.append(f)
            events.append(f"jammed at {x * 1000:.2f} mm: force {f:.1f} N above the jam force "
                          f"{world.jam_force:.1f} N")
            return InsertResult(False, times, prog, forces, events)
        v = min(speed, max(0.0, (f - f_fric) / b))
        x = min(target, x + v * dt)
        times.append(t), prog.append(x), forces.append(f)
        if x >= target - 1e-12:
            events.append(f"inserted {abs(depth) * 1000:.1f} mm")
            return InsertResult(True, times, prog, forces, events)
        if t >= limit:
            events.append(f"timeout after {t:.1f} s at {x * 1000:.2f} mm (force {f:.1f} N, friction {f_fric:.1f} N)")
            return InsertResult(False, times, prog, forces, events)


def object_size(task: dict, name: str, world: "World | None" = None) -> tuple[float, float]:
    """Radius and height of the held object's cylinder: a standard one (``OBJECTS``; the peg's
    radius is that of the task's pegs), overridden by ``object_radius`` / ``object_height``."""
    radius, height = OBJECTS.get(name, OBJECTS["cup"])
    if radius is None:
        radius = 0.5 * float(value(task, "peg_diameter"))
    return float(task.get("object_radius", radius)), float(task.get("object_height", height))


def object_points(task: dict, holding: str | None, world: "World | None" = None) -> np.ndarray:
    """Points (P, 3) in the TCP frame whose lowest one meets the support: the bottom rim and
    centre of the held object's cylinder (it hangs along the tool z axis), or the TCP itself."""
    if holding is None:
        return np.zeros((1, 3))
    radius, height = object_size(task, holding, world)
    a = np.linspace(0, 2 * math.pi, 16, endpoint=False)
    bottom = 0.0 if holding == "peg" else height     # a peg's tip is the TCP
    rim = np.stack((radius * np.cos(a), radius * np.sin(a), np.full(16, bottom)), -1)
    return np.concatenate((rim, [[0.0, 0.0, bottom]]))


STANDING = np.diag([1.0, -1.0, -1.0])   # an upright object's grasp frame: z points down (from the rim to the bottom)


def standing_pose(task: dict, name: str | None, rng: np.random.Generator) -> np.ndarray | None:
    """The grasp frame (4, 4) of the task object standing upright at ``object_position`` (its
    bottom centre), moved in-plane by N(0, ``object_position_sigma``) per axis: drawn after
    ``World.sample`` from the same generator, as the MuJoCo judge draws it, so both judges stand
    the object at the same place. None without ``object_position`` (or without an object)."""
    where = value(task, "object_position")
    if where is None or name in (None, "none"):
        return None
    p = np.asarray(where, dtype=float).reshape(3).copy()
    p[:2] += rng.normal(0.0, float(value(task, "object_position_sigma")), 2)
    pose = np.eye(4)
    pose[:3, :3] = STANDING
    pose[:3, 3] = p + np.array([0.0, 0.0, 0.0 if name == "peg" else object_size(task, name)[1]])
    return pose
