"""Place UR's collision meshes in spidp's link frames and measure how the shipped spheres cover them.

Usage: python bench/sphere_coverage.py [--data DIR] [--models ur5,ur5e,...] [--smoke]

DIR holds UR's description data (config/<model>/*.yaml, meshes/<model>/collision/*.stl, see its
README); default ``$SPIDP_UR_DESCRIPTION`` or ``../shared/data/ur_description`` beside the
repository. It is development data: spidp ships only the fitted spheres and the kinematics.

Frames: UR's ROS description puts the DH base (URScript BASE) at ``base_link_inertia``, turned by
pi about z from ROS ``base_link``; from there its joint origins (default_kinematics.yaml) give
link frames that are spidp's link frames (checked here by FK at random configurations against
spidp's model, whose FK the tests check against the DH product). Each mesh sits in its link frame
at the collision origin of ur_macro.xacro. The wrist meshes' offsets along their joint axes come
from visual_parameters.yaml, which the data does not hold: they are taken as the ROS1 link
frames put them (wrist 1 at d4 - elbow_offset, wrist 2 at d5, wrist 3 at d6 back from the link
origin), and every mesh that sits at an offset along its link's z axis (upper arm, forearm,
wrists) is checked (and fitted, by bench/fit_ur_spheres.py) at every shift within
PLACEMENT_TOLERANCE along that axis. The UR20 and UR30 have no meshes here: their stand-in shape
is the UR10e's meshes scaled to their kinematics (``stand_in_meshes``).

Prints, per model and link: spheres, max distance of mesh surface points outside the spheres
(over the placement shifts), uncovered fraction of the mesh volume, max bloat of the sphere union
outside the mesh; then a JSON line. ``--smoke`` (the test suite's run, seconds): the UR5e only
(unless --models), with a tenth of the measuring points (SMOKE_POINTS).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import trimesh
import yaml
from scipy.spatial import cKDTree
from trimesh.transformations import euler_matrix

from spidp.planner.robot import UR_MODELS, Robot, ur_urdf_path
from spidp.planner.spheres import SphereSet, inside_mesh, load_sphere_toml, mesh_surface_cover

ROOT = Path(__file__).resolve().parents[1]
LINKS = ("base_link", "shoulder_link", "upper_arm_link", "forearm_link", "wrist_1_link", "wrist_2_link",
         "wrist_3_link")
JOINTS = ("shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint", "wrist_1_joint", "wrist_2_joint",
          "wrist_3_joint")
ROS_JOINT_KEYS = ("shoulder", "upper_arm", "forearm", "wrist_1", "wrist_2", "wrist_3")  # default_kinematics.yaml
MESH_STEMS = {"base_link": "base", "shoulder_link": "shoulder", "upper_arm_link": "upperarm",
              "forearm_link": "forearm", "wrist_1_link": "wrist1", "wrist_2_link": "wrist2", "wrist_3_link": "wrist3"}
OFFSET_LINKS = ("upper_arm_link", "forearm_link", "wrist_1_link", "wrist_2_link", "wrist_3_link")
PLACEMENT_TOLERANCE = 0.002      # m, along the link z axis, for the meshes placed at an offset
SHIFT_STEP = 0.001               # m between the checked (and fitted) placement shifts
STAND_IN = {"ur20": "ur10e", "ur30": "ur10e"}   # models without meshes: scaled from this one
COVER_H = 0.002                  # m, cover radius of the proven surface samples (bloat grows with it)
CHUNK = 512                      # points per winding-number batch (memory: ~ CHUNK x faces x 100 B)
MEASURE_POINTS = 20000           # surface samples and volume candidates per link mesh (``measure``)
SMOKE_POINTS = 2000              # the same in the smoke runs of this script and bench/fit_ur_spheres.py
SMOKE_MODEL = "ur5e"


def default_data_dir() -> Path:
    env = os.environ.get("SPIDP_UR_DESCRIPTION")
    return Path(env) if env else ROOT.parent / "shared" / "data" / "ur_description"


class _Loader(yaml.SafeLoader):
    """UR's yaml files write angles as ``!degrees 180.0``."""


_Loader.add_constructor("!degrees", lambda loader, node: math.radians(float(loader.construct_scalar(node))))


@dataclass(frozen=True)
class Description:
    """What UR's description data says about one arm (SI units, radians)."""

    model: str
    dh: tuple[float, ...]            # d1, a2, a3, d4, d5, d6 as the kinematics yaml implies them
    joint_origins: list[np.ndarray]  # ROS joint origins (4x4), parent link frame -> joint frame
    lower: np.ndarray                # (6,) position limits; +-inf where the joint has none
    upper: np.ndarray
    velocity: np.ndarray             # (6,) rad/s
    effort: np.ndarray               # (6,) N m
    shoulder_offset: float           # physical_parameters.yaml: lateral offsets of the arm tubes
    elbow_offset: float
    sources: tuple[str, ...]         # the manuals joint_limits.yaml names


def _origin(x: float, y: float, z: float, roll: float, pitch: float, yaw: float) -> np.ndarray:
    m = euler_matrix(roll, pitch, yaw, "sxyz")
    m[:3, 3] = (x, y, z)
    return m


def read_description(data: Path, model: str) -> Description:
    cfg = data / "config" / model
    kin = yaml.load((cfg / "default_kinematics.yaml").read_text(), Loader=_Loader)["kinematics"]
    lim_text = (cfg / "joint_limits.yaml").read_text()
    lim = yaml.load(lim_text, Loader=_Loader)["joint_limits"]
    phys = yaml.load((cfg / "physical_parameters.yaml").read_text(), Loader=_Loader)
    origins = [_origin(*(float(kin[k][f]) for f in ("x", "y", "z", "roll", "pitch", "yaw"))) for k in ROS_JOINT_KEYS]
    dh = (kin["shoulder"]["z"], kin["forearm"]["x"], kin["wrist_1"]["x"], kin["wrist_1"]["z"],
          -kin["wrist_2"]["y"], kin["wrist_3"]["y"])
    lower, upper = [], []
    for j in JOINTS:
        limited = lim[j]["has_position_limits"]
        lower.append(lim[j]["min_position"] if limited else -math.inf)
        upper.append(lim[j]["max_position"] if limited else math.inf)
    sources = tuple(line.split("-", 1)[1].strip() for line in lim_text.splitlines()
                    if line.startswith("#  - ") and "Manual" in line)
    return Description(model, tuple(float(v) for v in dh), origins, np.array(lower), np.array(upper),
                       np.array([lim[j]["max_velocity"] for j in JOINTS]),
                       np.array([float(lim[j]["max_effort"]) for j in JOINTS]),
                       float(phys["offsets"]["shoulder_offset"]), float(phys["offsets"]["elbow_offset"]), sources)


def _rz(q: np.ndarray) -> np.ndarray:
    m = np.zeros((*q.shape, 4, 4))
    c, s = np.cos(q), np.sin(q)
    m[..., 0, 0], m[..., 0, 1], m[..., 1, 0], m[..., 1, 1] = c, -s, s, c
    m[..., 2, 2] = m[..., 3, 3] = 1.0
    return m


def ros_link_frames(desc: Description, q: np.ndarray) -> np.ndarray:
    """The ROS link frames of shoulder .. wrist 3 in the DH base (``base_link_inertia``): (N, 6, 4, 4)."""
    t = np.broadcast_to(np.eye(4), (len(q), 4, 4))
    out = []
    for j, origin in enumerate(desc.joint_origins):
        t = t @ origin @ _rz(q[:, j])
        out.append(t)
    return np.stack(out, 1)


def frame_error(desc: Description, robot: Robot, n: int = 200, seed: int = 0) -> float:
    """Largest difference (m, or rotation-matrix entries) between the ROS link frames and spidp's."""
    q = np.random.default_rng(seed).uniform(-2 * math.pi, 2 * math.pi, (n, 6))
    ours = robot.fk(torch.from_numpy(q)).numpy()[:, :6]
    return float(np.abs(ours - ros_link_frames(desc, q)).max())


def mesh_origins(desc: Description) -> dict[str, np.ndarray]:
    """Each collision mesh's pose in its (ROS = spidp) link frame, as ur_macro.xacro places it;
    the base's in the DH base frame (``base_link_inertia``). Wrist offsets: see the module doc."""
    d4, d5, d6 = desc.dh[3:]
    half = math.pi / 2
    return {"base_link": _origin(0, 0, 0, 0, 0, math.pi),
            "shoulder_link": _origin(0, 0, 0, 0, 0, math.pi),
            "upper_arm_link": _origin(0, 0, desc.shoulder_offset, half, 0, -half),
            "forearm_link": _origin(0, 0, desc.elbow_offset, half, 0, -half),
            "wrist_1_link": _origin(0, 0, -(d4 - desc.elbow_offset), half, 0, 0),
            "wrist_2_link": _origin(0, 0, -d5, 0, 0, 0),
            "wrist_3_link": _origin(0, 0, -d6, half, 0, 0)}


def _mesh_owner(model: str, link: str, data: Path) -> str:
    """The model whose mesh a link uses (the UR16e has only its own upper arm and forearm)."""
    own = data / "meshes" / model / "collision" / f"{MESH_STEMS[link]}.stl"
    return model if own.is_file() else "ur10e"


def real_meshes(data: Path, model: str) -> dict[str, trimesh.Trimesh]:
    """UR's collision meshes of ``model`` in spidp's link frames (the base in the base frame)."""
    out = {}
    for link in LINKS:
        owner = _mesh_owner(model, link, data)
        mesh = trimesh.load(data / "meshes" / owner / "collision" / f"{MESH_STEMS[link]}.stl", force="mesh")
        mesh.apply_transform(mesh_origins(read_description(data, owner))[link])
        out[link] = mesh
    return out


def stand_in_scales(desc: Description, ref: Description) -> tuple[float, float]:
    """(s, r1): s = the largest ratio of the lateral dimensions (d1, d4, d5, d6 and the two tube
    offsets) of ``desc`` to ``ref``, used for every cross-section; r1 = the d1 ratio, used for the
    base's height and for the shoulder below joint 2, so they stay above the mounting plane."""
    pick = lambda d: (d.dh[0], d.dh[3], d.dh[4], d.dh[5], d.shoulder_offset, d.elbow_offset)  # noqa: E731
    s = max(a / b for a, b in zip(pick(desc), pick(ref)))
    return s, desc.dh[0] / ref.dh[0]


def stand_in_meshes(data: Path, model: str) -> dict[str, trimesh.Trimesh]:
    """A conservative stand-in for an arm without meshes (UR20, UR30): the reference arm's meshes
    in their link frames, cross-sections scaled by ``stand_in_scales``' s; the upper arm and
    forearm scaled about each of their two joints, one half each (the halves overlap, as s times
    the reference length exceeds the new one), centred at the model's own tube offsets and swept
    (``placement_shifts``) to where the plain scaling by s would put them (for the UR20 forearm:
    0.043 m and s 0.0393 = 0.058 m), so that the stand-in covers both and its elbow is closed."""
    ref_model = STAND_IN[model]
    desc, ref = read_description(data, model), read_description(data, ref_model)
    s, r1 = stand_in_scales(desc, ref)
    out = {}
    for link, mesh in real_meshes(data, ref_model).items():
        v = mesh.vertices.copy()
        x, y, z = v[:, 0], v[:, 1], v[:, 2]
        if link == "base_link":
            v = np.stack((s * x, s * y, r1 * z), 1)
        elif link == "shoulder_link":
            v = np.stack((s * x, s * y, np.where(z < 0, r1 * z, s * z)), 1)
        elif link in ("upper_arm_link", "forearm_link"):
            a, a_new = (ref.dh[1], desc.dh[1]) if link == "upper_arm_link" else (ref.dh[2], desc.dh[2])
            off, off_new = ((ref.shoulder_offset, desc.shoulder_offset) if link == "upper_arm_link"
                            else (ref.elbow_offset, desc.elbow_offset))
            far = x < a / 2                                   # the half at the far joint (x = a)
            v = np.stack((np.where(far, a_new + s * (x - a), s * x), s * y, off_new + s * (z - off)), 1)
        else:
            v = s * v
        out[link] = trimesh.Trimesh(v, mesh.faces, process=False)
        if link in ("upper_arm_link", "forearm_link"):   # the tube centred at its own offset, or where
            gap = s * off - off_new                         # scaling puts it: fitted at every shift between
            out[link].metadata["lateral_range"] = (min(0.0, gap), max(0.0, gap))
    return out


def link_meshes(data: Path, model: str) -> dict[str, trimesh.Trimesh]:
    return stand_in_meshes(data, model) if model in STAND_IN else real_meshes(data, model)


def placement_shifts(mesh: trimesh.Trimesh, link: str) -> np.ndarray:
    """The shifts along the link z axis at which a mesh is checked and fitted, SHIFT_STEP apart:
    none for the base and shoulder; +-PLACEMENT_TOLERANCE for the offset-placed links, widened by
    the range a stand-in tube's lateral position is uncertain in (``metadata["lateral_range"]``)."""
    if link not in OFFSET_LINKS:
        return np.zeros(1)
    lo, hi = mesh.metadata.get("lateral_range", (0.0, 0.0))
    lo, hi = lo - PLACEMENT_TOLERANCE, hi + PLACEMENT_TOLERANCE
    return np.linspace(lo, hi, math.ceil((hi - lo) / SHIFT_STEP - 1e-9) + 1)


def shifted(points: np.ndarray, mesh: trimesh.Trimesh, link: str) -> np.ndarray:
    """The points at every placement shift of the mesh along the link z axis."""
    return np.concatenate([points + np.array([0.0, 0.0, dz]) for dz in placement_shifts(mesh, link)])


def surface_cover(mesh: trimesh.Trimesh, link: str) -> tuple[np.ndarray, np.ndarray]:
    """Samples with proven cover radii (``spheres.mesh_surface_cover``, COVER_H) of the mesh
    surface at every placement shift; each radius grows by half the shift step, so the samples
    cover the surface at every shift in between as well."""
    pts, cover = mesh_surface_cover(np.asarray(mesh.triangles), COVER_H)
    shifts = placement_shifts(mesh, link)
    step = float(shifts[1] - shifts[0]) if len(shifts) > 1 else 0.0
    return shifted(pts, mesh, link), np.tile(cover + 0.5 * step, len(shifts))


def outside_distance(points: np.ndarray, centers: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """Distance of each point outside the union of balls (0 inside)."""
    d = np.linalg.norm(points[:, None, :] - centers[None], axis=-1) - radii[None]
    return np.maximum(d.min(1), 0.0)


def measure(mesh: trimesh.Trimesh, link: str, centers: np.ndarray, radii: np.ndarray,
            rng: np.random.Generator, points: int = MEASURE_POINTS) -> dict[str, float]:
    """Max distance of surface samples outside the spheres (over the placement shifts), whether
    some single sphere holds each cell of ``surface_cover`` (then the union holds the whole
    surface at every shift: a proof), uncovered volume fraction, and bloat: the largest distance
    of the sphere union's boundary outside the mesh."""
    surf, _ = trimesh.sample.sample_surface(mesh, points, seed=1)
    surf = shifted(np.concatenate([surf, mesh.vertices]), mesh, link)
    lo, hi = mesh.bounds
    cand = rng.uniform(lo, hi, size=(points, 3))
    inside = cand[inside_mesh(mesh, cand, chunk=CHUNK)]
    uncovered = float((outside_distance(shifted(inside, mesh, link), centers, radii) > 0).mean()) if len(inside) else 0.0
    dirs = rng.normal(size=(200, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    shell = (centers[:, None] + radii[:, None, None] * dirs[None]).reshape(-1, 3)
    shell = shell[outside_distance(shell, centers, radii * (1 - 1e-9)) <= 0]  # only the union's boundary
    shell = shell[~inside_mesh(mesh, shell, chunk=CHUNK)]
    dense, _ = trimesh.sample.sample_surface(mesh, 5 * points, seed=2)  # distance to mesh ~ to dense samples
    bloat = float(cKDTree(dense).query(shell)[0].max()) if len(shell) else 0.0
    pts, cover = surface_cover(mesh, link)
    proof = np.linalg.norm(pts[:, None, :] - centers[None], axis=-1) - radii[None] + cover[:, None]
    return {"max_outside_mm": 1000 * float(outside_distance(surf, centers, radii).max()),
            "surface_proven_covered": bool((proof.min(1) <= 1e-12).all()),
            "uncovered_volume_pct": 100 * uncovered, "max_bloat_mm": 1000 * bloat}


def contact_gaps(meshes: dict[str, trimesh.Trimesh], robot: Robot) -> list[float]:
    """Smallest distance (m) between each pair of neighbouring link meshes at q = 0: a misplaced
    mesh shows up as a gap between links that touch on the real arm. Meshes at their nominal
    placement; a stand-in tube over its whole lateral range."""
    frames = robot.fk(torch.zeros(6, dtype=torch.float64)).numpy()
    placed = []
    for k, link in enumerate(LINKS):
        pts, _ = trimesh.sample.sample_surface(meshes[link], 20000, seed=3)
        lo, hi = meshes[link].metadata.get("lateral_range", (0.0, 0.0))
        pts = np.concatenate([pts + np.array([0.0, 0.0, dz]) for dz in np.unique([lo, 0.0, hi])])
        t = np.eye(4) if k == 0 else frames[k - 1]
        placed.append(pts @ t[:3, :3].T + t[:3, 3])
    return [float(cKDTree(placed[k]).query(placed[k + 1])[0].min()) for k in range(len(LINKS) - 1)]


def model_robot(model: str, urdf: Path | None = None) -> tuple[Robot, SphereSet]:
    """The model as spidp loads it (``Robot.ur``), or from ``urdf`` and the sphere file beside it;
    with every sphere of its sidecar, base spheres included."""
    if urdf is None:
        robot, urdf = Robot.ur(model), ur_urdf_path(model)
    else:
        robot = Robot.from_urdf(urdf, "tool0", spheres=urdf.with_name(f"{model}_spheres.toml"))
    return robot, load_sphere_toml(urdf.with_name(f"{model}_spheres.toml"), known_links=list(LINKS) + ["tool0"])


def coverage(data: Path, model: str, urdf: Path | None = None,
             meshes: dict[str, trimesh.Trimesh] | None = None, points: int = MEASURE_POINTS) -> dict:
    """Figures of the spheres of ``model`` (shipped, or beside ``urdf``) against its (stand-in) meshes."""
    meshes = meshes if meshes is not None else link_meshes(data, model)
    robot, spheres = model_robot(model, urdf)
    rng = np.random.default_rng(0)
    rows = {}
    for link, mesh in meshes.items():
        sel = [i for i, n in enumerate(spheres.link_names) if n == link]
        c, r = spheres.centers[sel].numpy(), spheres.radii[sel].numpy()
        rows[link] = {"spheres": len(sel), **measure(mesh, link, c, r, rng, points)}
    return {"model": model, "stand_in": STAND_IN.get(model), "robot_spheres": robot.n_spheres,
            "total_spheres": len(spheres.link_names),
            "frame_error": frame_error(read_description(data, model), robot),
            "contact_gaps_mm": [round(1000 * g, 2) for g in contact_gaps(meshes, robot)],
            "max_outside_mm": max(v["max_outside_mm"] for v in rows.values()),
            "surface_proven_covered": all(v["surface_proven_covered"] for v in rows.values()),
            "max_uncovered_volume_pct": max(v["uncovered_volume_pct"] for v in rows.values()),
            "max_bloat_mm": max(v["max_bloat_mm"] for v in rows.values()),
            "max_bloat_moving_mm": max(v["max_bloat_mm"] for k, v in rows.items() if k != "base_link"),
            "links": rows}


def print_rows(fig: dict) -> None:
    what = f" (stand-in: {fig['stand_in']} meshes scaled)" if fig["stand_in"] else ""
    print(f"{fig['model']}{what}: {fig['total_spheres']} spheres ({fig['robot_spheres']} moving), "
          f"ROS vs spidp link frames {fig['frame_error']:.1e}, neighbour gaps at q=0 {fig['contact_gaps_mm']} mm")
    for link, row in fig["links"].items():
        print(f"  {link:16s} spheres={row['spheres']:2d} max_outside={row['max_outside_mm']:6.2f} mm  "
              f"proven={'yes' if row['surface_proven_covered'] else 'NO '}  "
              f"uncovered={row['uncovered_volume_pct']:5.2f} %  bloat={row['max_bloat_mm']:6.1f} mm")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=default_data_dir())
    ap.add_argument("--models", default=None, help="comma-separated (default all, smoke ur5e)")
    ap.add_argument("--smoke", action="store_true", help="the UR5e, a tenth of the measuring points (seconds)")
    args = ap.parse_args(argv)
    if not (args.data / "config").is_dir():
        raise SystemExit(f"UR description data not found at {args.data} (--data or $SPIDP_UR_DESCRIPTION)")
    models = args.models or (SMOKE_MODEL if args.smoke else ",".join(UR_MODELS))
    figures = []
    for model in models.split(","):
        fig = coverage(args.data, model, points=SMOKE_POINTS if args.smoke else MEASURE_POINTS)
        print_rows(fig)
        figures.append(fig)
    print(json.dumps({"bench": "sphere_coverage", "placement_tolerance_mm": 1000 * PLACEMENT_TOLERANCE,
                      "measure_points": SMOKE_POINTS if args.smoke else MEASURE_POINTS,
                      "models": {f["model"]: {k: v for k, v in f.items() if k != "model"} for f in figures}}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
