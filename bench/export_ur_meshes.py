"""Write UR's collision meshes into spidp's package data, placed in spidp's link frames.

Usage: python bench/export_ur_meshes.py [--data DIR] [--models ur3,ur5e,...] [--out DIR] [--smoke]

The output check measures the arm as UR's own collision meshes (docs/robot-model.md). UR's
description data (DIR as in bench/sphere_coverage.py) holds them in ROS link frames; this script
places each at its nominal collision origin (``sphere_coverage.mesh_origins``: the same placement
the shipped spheres were fitted to and checked against) and writes
``<out>/<model>/collision/<link>.stl`` (binary STL, metres, the base in the controller's base
frame, every other link in its joint frame as spidp's FK gives it). The UR20 and UR30 have no
meshes in the data: their stand-in (the UR10e's meshes scaled to their kinematics,
``sphere_coverage.stand_in_meshes``) is written instead, and ``<out>/<model>/collision/SOURCE``
says which. UR's licence (BSD-3-Clause) is copied beside them. Prints a line per model and a
final JSON line. ``--smoke`` (the test suite's run, seconds): the UR5e only (unless --models),
into a temporary folder (unless --out).
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
from pathlib import Path

from sphere_coverage import ROOT, SMOKE_MODEL, STAND_IN, default_data_dir, link_meshes
from spidp.planner.robot import UR_MODELS


def export(data: Path, model: str, out: Path) -> dict:
    folder = out / model / "collision"
    folder.mkdir(parents=True, exist_ok=True)
    faces = {}
    for link, mesh in link_meshes(data, model).items():
        mesh.export(folder / f"{link}.stl", file_type="stl")
        faces[link] = int(len(mesh.faces))
    source = (f"stand-in: the {STAND_IN[model]} collision meshes of UR's description data scaled to the "
              f"{model}'s kinematics (bench/sphere_coverage.py stand_in_meshes)" if model in STAND_IN
              else "UR's collision meshes (UniversalRobots/Universal_Robots_ROS2_Description 2.4.5), "
                   "placed in spidp's link frames (bench/sphere_coverage.py mesh_origins)")
    (folder / "SOURCE").write_text(source + "\n")
    return {"model": model, "stand_in": STAND_IN.get(model), "faces": faces}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=default_data_dir())
    ap.add_argument("--models", default=None, help="comma-separated (default all, smoke ur5e)")
    ap.add_argument("--out", type=Path, default=None, help="default: spidp's package data; smoke: a temporary folder")
    ap.add_argument("--smoke", action="store_true", help="the UR5e into a temporary folder (seconds)")
    args = ap.parse_args(argv)
    if not (args.data / "meshes").is_dir():
        raise SystemExit(f"UR description data not found at {args.data} (--data or $SPIDP_UR_DESCRIPTION)")
    models = (args.models or (SMOKE_MODEL if args.smoke else ",".join(UR_MODELS))).split(",")
    if args.out is not None or not args.smoke:
        return write_all(args.data, models, args.out or ROOT / "spidp" / "data" / "robots")
    with tempfile.TemporaryDirectory(prefix="spidp-meshes-") as tmp:   # the shipped meshes stay as they are
        return write_all(args.data, models, Path(tmp))


def write_all(data: Path, models: list[str], out: Path) -> int:
    rows = [export(data, m, out) for m in models]
    shutil.copyfile(data / "LICENSE", out / "LICENSE-ur-description")
    for r in rows:
        print(f"{r['model']}: {sum(r['faces'].values())} faces" + (f" (stand-in from {r['stand_in']})" if r["stand_in"] else ""))
    print(json.dumps({"bench": "export_ur_meshes", "models": rows}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
