"""Write spidp's UR arm models from UR's description data: a URDF (DH kinematics, limits) and
collision spheres fitted to the link meshes, per model; then measure them.

Usage: python bench/fit_ur_spheres.py [--data DIR] [--models ur3,ur5e,...] [--out DIR] [--smoke]

For each model (default: all nine; DIR as in bench/sphere_coverage.py):
1. the DH parameters that default_kinematics.yaml implies must equal spidp's ``UR_DH`` (UR's
   published values) to 1e-12;
2. ``<out>/<model>/<model>.urdf`` is written from those DH parameters (joint i's origin
   Tx(a[i-1]) Rx(alpha[i-1]) Tz(d[i]), so the link frames are UR's ROS link frames and tool0 is
   DH frame 6, in the controller's base frame) and joint_limits.yaml (position, velocity, effort);
   a joint without position limits (UR3/UR3e wrist 3) gets +-CONTINUOUS_RANGE;
3. its FK must equal the DH product (< 1e-9 m) and UR's ROS link frames (< 1e-8) at random q;
4. per link, COUNTS spheres are fitted (``fit_link``: ``spheres.fit_cover`` on surface samples
   with proven cover radii, so the union holds the whole mesh surface, at every placement shift
   of sphere_coverage.placement_shifts) and rounded outward; the UR20/UR30 stand-in shapes get
   STAND_IN_MARGIN more on every radius; written to ``<model>_spheres.toml``;
5. the coverage figures of bench/sphere_coverage.py are printed, then a JSON line.

``--smoke`` (the test suite's run, seconds): the UR5e only (unless --models), a tenth of the
interior candidates and of the measuring points, written into a temporary folder (unless --out).
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch
import trimesh

from sphere_coverage import (CHUNK, LINKS, JOINTS, MEASURE_POINTS, PLACEMENT_TOLERANCE, ROOT, SMOKE_MODEL,
                             SMOKE_POINTS, STAND_IN, Description, coverage, default_data_dir, frame_error,
                             link_meshes, print_rows, read_description, shifted, stand_in_scales, surface_cover)
from spidp.planner.robot import UR_DH, UR_MODELS, Robot, dh_transform
from spidp.planner.spheres import SphereSet, dump_sphere_toml, fit_cover, inside_mesh

CONTINUOUS_RANGE = 8 * math.pi   # +-4 turns for a joint UR gives no position limit
STAND_IN_MARGIN = 0.010          # m added to every sphere of a stand-in shape (UR20, UR30)
COUNTS = {"base_link": 4, "shoulder_link": 7, "upper_arm_link": 16, "forearm_link": 12, "wrist_1_link": 6,
          "wrist_2_link": 6, "wrist_3_link": 6}
LONG_LINKS = ("upper_arm_link", "forearm_link")
SAMPLES = 6000                   # interior candidates per link mesh
HALF_PI = "1.5707963267948966"


def dh_product(dh: tuple[float, ...], q: torch.Tensor) -> torch.Tensor:
    """UR's standard DH chain T_i = Rz(q_i) Tz(d_i) Tx(a_i) Rx(alpha_i): (N, 6) -> (N, 4, 4)."""
    d1, a2, a3, d4, d5, d6 = dh
    rows = zip((d1, 0, 0, d4, d5, d6), (0, a2, a3, 0, 0, 0), (math.pi / 2, 0, 0, math.pi / 2, -math.pi / 2, 0))
    t = torch.eye(4, dtype=torch.float64).expand(len(q), 4, 4)
    for i, (d, a, alpha) in enumerate(rows):
        t = t @ dh_transform(q[:, i], d, a, alpha)
    return t


def urdf_text(desc: Description) -> str:
    """The model's URDF: DH joint origins and UR's published joint limits, no collision geometry
    (the spheres are the collision model)."""
    d1, a2, a3, d4, d5, d6 = desc.dh
    origins = [(f"0 0 {d1!r}", "0 0 0"), ("0 0 0", f"{HALF_PI} 0 0"), (f"{a2!r} 0 0", "0 0 0"),
               (f"{a3!r} 0 {d4!r}", "0 0 0"), (f"0 {-d5!r} 0", f"{HALF_PI} 0 0"), (f"0 {d6!r} 0", f"-{HALF_PI} 0 0")]
    free = [j for j, lo in zip(JOINTS, desc.lower) if not math.isfinite(lo)]
    lines = ['<?xml version="1.0"?>',
             f"<!-- {desc.model.upper()} for spidp, written by bench/fit_ur_spheres.py from UR's published DH",
             "     parameters and joint limits. base_link IS the controller's DH base frame (URScript BASE; the",
             "     ROS base_link is rotated by pi about z from it). Joint i's origin is Tx(a[i-1]) Rx(alpha[i-1])",
             "     Tz(d[i]), so each link frame sits on its joint axis and tool0 (the flange) equals DH frame 6.",
             f"     d1={d1!r} a2={a2!r} a3={a3!r} d4={d4!r} d5={d5!r} d6={d6!r}; alpha1=alpha4=pi/2, alpha5=-pi/2.",
             f"     Limits: {'; '.join(desc.sources)} (via UR's joint_limits.yaml; its elbow +-pi is a ROS",
             "     planning limit, half the manual's +-2 pi: Robot.ur(model, elbow_limit=math.pi) applies it)."]
    if free:
        lines.append(f"     {', '.join(free)}: no position limit (continuous); +-{CONTINUOUS_RANGE / math.pi:g} pi here.")
    lines += ["     Collision model: the sphere file beside this one (docs/robot-model.md). -->",
              f'<robot name="{desc.model}">', '  <link name="base_link"/>']
    for j, (joint, (xyz, rpy)) in enumerate(zip(JOINTS, origins)):
        lo, hi = (float(v) if math.isfinite(v) else math.copysign(CONTINUOUS_RANGE, v)
                  for v in (desc.lower[j], desc.upper[j]))
        if joint == "elbow_joint":   # the yaml halves the manual's +-2 pi for ROS planners (its comment)
            lo, hi = 2 * lo, 2 * hi
        lines += [f'  <joint name="{joint}" type="revolute">',
                  f'    <parent link="{LINKS[j]}"/><child link="{LINKS[j + 1]}"/>',
                  f'    <origin xyz="{xyz}" rpy="{rpy}"/><axis xyz="0 0 1"/>',
                  f'    <limit lower="{lo!r}" upper="{hi!r}" velocity="{float(desc.velocity[j])!r}" '
                  f'effort="{float(desc.effort[j]):g}"/>',
                  "  </joint>", f'  <link name="{LINKS[j + 1]}"/>']
    lines += ['  <joint name="flange_fixed_joint" type="fixed">',
              '    <parent link="wrist_3_link"/><child link="tool0"/>', '    <origin xyz="0 0 0" rpy="0 0 0"/>',
              "  </joint>", '  <link name="tool0"/>', "</robot>", ""]
    return "\n".join(lines)


def _fit_slabs(pts: np.ndarray, cover: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """For a link long along x (the arm tubes): cut it into slabs along x no wider than the
    tube's radius, so that no ball has to span a whole tube section, give each slab one ball and
    the rest, one at a time, to the slab whose largest ball is largest (``fit_cover`` per slab)."""
    edges = np.quantile(pts[:, 0], np.linspace(0, 1, 41))
    sections = [pts[(pts[:, 0] >= a) & (pts[:, 0] <= b), 1:] for a, b in zip(edges[:-1], edges[1:])]
    radius = float(np.median([np.linalg.norm(p - np.median(p, 0), axis=1).max() for p in sections]))
    lo, hi = pts[:, 0].min(), pts[:, 0].max()
    k = min(n, max(1, math.ceil((hi - lo) / radius)))
    cuts = np.linspace(lo, hi, k + 1)
    cuts[-1] = np.inf
    slabs = [(pts[:, 0] >= a) & (pts[:, 0] < b) for a, b in zip(cuts[:-1], cuts[1:])]
    counts = [1] * k
    fits = [fit_cover(pts[m], cover[m], 1) for m in slabs]
    for _ in range(n - k):
        worst = int(np.argmax([f[1].max() for f in fits]))
        counts[worst] += 1
        fits[worst] = fit_cover(pts[slabs[worst]], cover[slabs[worst]], counts[worst])
    return np.concatenate([f[0] for f in fits]), np.concatenate([f[1] for f in fits])


def fit_link(mesh: trimesh.Trimesh, link: str, n: int, margin: float,
             rng: np.random.Generator, samples: int = SAMPLES) -> tuple[np.ndarray, np.ndarray]:
    """``n`` balls whose union provably holds the mesh surface at every placement shift
    (``spheres.fit_cover`` on ``surface_cover``, with interior samples so that the balls sit
    inside the link), each radius + ``margin``, then rounded outward to the 0.1 mm of the
    sphere file so that the written spheres still hold it."""
    pts, cover = surface_cover(mesh, link)
    lo, hi = mesh.bounds
    cand = rng.uniform(lo, hi, size=(samples, 3))
    inner = shifted(cand[inside_mesh(mesh, cand, chunk=CHUNK)], mesh, link)
    pts, cover = np.concatenate([pts, inner]), np.concatenate([cover, np.zeros(len(inner))])
    c, r = _fit_slabs(pts, cover, n) if link in LONG_LINKS else fit_cover(pts, cover, n)
    c_round = np.round(c, 4)
    return c_round, np.ceil((r + margin + np.linalg.norm(c_round - c, axis=1)) * 1e4) / 1e4


def fit_model(meshes: dict[str, trimesh.Trimesh], margin: float, seed: int = 0, samples: int = SAMPLES) -> SphereSet:
    """Spheres per link (``COUNTS``) covering its mesh at every placement shift (``fit_link``)."""
    rng = np.random.default_rng(seed)
    names, cs, rs = [], [], []
    for link in LINKS:
        c, r = fit_link(meshes[link], link, COUNTS[link], margin, rng, samples)
        names += [link] * len(r)
        cs.append(c)
        rs.append(r)
    return SphereSet(names, torch.from_numpy(np.concatenate(cs)), torch.from_numpy(np.concatenate(rs)))


def sphere_header(desc: Description, data: Path) -> str:
    head = (f"{desc.model.upper()} collision spheres (link frames of spidp's {desc.model}.urdf, metres).\n"
            "Generated by bench/fit_ur_spheres.py from UR's collision meshes")
    if desc.model in STAND_IN:
        s, r1 = stand_in_scales(desc, read_description(data, STAND_IN[desc.model]))
        head = (head.split("\n")[0] + "\n"
                f"No {desc.model.upper()} meshes: generated by bench/fit_ur_spheres.py from a stand-in, the "
                f"{STAND_IN[desc.model].upper()} meshes\nscaled by {s:.3f} across (largest ratio of the lateral "
                f"dimensions), base and lower shoulder by {r1:.3f} in height,\nstretched to its link lengths, "
                "the tubes swept between their own and the scaled lateral offsets,\n"
                f"+{1000 * STAND_IN_MARGIN:.0f} mm on every radius: an estimate, see docs/robot-model.md")
    return head + (f"; offset-placed meshes (upper arm, forearm, wrists)\nfitted at every shift within "
                   f"+-{1000 * PLACEMENT_TOLERANCE:g} mm along their link z axis.")


def check_kinematics(desc: Description, robot: Robot) -> dict[str, float]:
    if max(abs(a - b) for a, b in zip(desc.dh, UR_DH[desc.model])) > 1e-12:
        raise SystemExit(f"{desc.model}: kinematics yaml implies DH {desc.dh}, spidp's table has {UR_DH[desc.model]}")
    q = (torch.rand(500, 6, generator=torch.Generator().manual_seed(0), dtype=torch.float64) * 2 - 1) * 2 * math.pi
    fig = {"fk_vs_dh_m": float((robot.tcp_pose(q) - dh_product(desc.dh, q)).abs().max()),
           "ros_frames_vs_spidp": frame_error(desc, robot)}
    if fig["fk_vs_dh_m"] > 1e-9 or fig["ros_frames_vs_spidp"] > 1e-8:
        raise SystemExit(f"{desc.model}: frames disagree: {fig}")
    return fig


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=default_data_dir())
    ap.add_argument("--models", default=None, help="comma-separated (default all, smoke ur5e)")
    ap.add_argument("--out", type=Path, default=None,
                    help="where the model folders are written (default: the shipped ones; smoke: a temporary folder)")
    ap.add_argument("--smoke", action="store_true",
                    help="the UR5e, a tenth of the samples, into a temporary folder (seconds)")
    args = ap.parse_args(argv)
    if not (args.data / "config").is_dir():
        raise SystemExit(f"UR description data not found at {args.data} (--data or $SPIDP_UR_DESCRIPTION)")
    models = (args.models or (SMOKE_MODEL if args.smoke else ",".join(UR_MODELS))).split(",")
    if set(models) - set(UR_MODELS):
        raise SystemExit(f"unknown models {sorted(set(models) - set(UR_MODELS))}; known: {', '.join(UR_MODELS)}")
    if args.out is not None or not args.smoke:
        return write_models(args.data, models, args.out or ROOT / "spidp" / "data" / "robots", args.smoke)
    with tempfile.TemporaryDirectory(prefix="spidp-fit-") as tmp:   # the shipped models stay as they are
        return write_models(args.data, models, Path(tmp), args.smoke)


def write_models(data: Path, models: list[str], root: Path, smoke: bool) -> int:
    """Steps 1-5 for each model into ``root``/<model>/ (a tenth of the samples when ``smoke``)."""
    samples, points = (SAMPLES // 10, SMOKE_POINTS) if smoke else (SAMPLES, MEASURE_POINTS)
    out = {}
    for model in models:
        desc = read_description(data, model)
        folder = root / model
        folder.mkdir(parents=True, exist_ok=True)
        urdf = folder / f"{model}.urdf"
        urdf.write_text(urdf_text(desc))
        kin = check_kinematics(desc, Robot.from_urdf(urdf, "tool0", fit_spheres=False))
        meshes = link_meshes(data, model)
        spheres = fit_model(meshes, STAND_IN_MARGIN if model in STAND_IN else 0.0, samples=samples)
        urdf.with_name(f"{model}_spheres.toml").write_text(dump_sphere_toml(spheres, sphere_header(desc, data)))
        fig = coverage(data, model, urdf, meshes, points)
        print_rows(fig)
        print(f"  FK vs DH product {kin['fk_vs_dh_m']:.1e} m")
        out[model] = {**kin, **{k: v for k, v in fig.items() if k != "model"}}
    print(json.dumps({"bench": "fit_ur_spheres", "placement_tolerance_mm": 1000 * PLACEMENT_TOLERANCE,
                      "samples": samples, "measure_points": points, "models": out}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
