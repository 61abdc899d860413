"""The shipped collision meshes: one per link for all nine arms, in the frames spidp's FK gives
the links (every mesh vertex lies inside its own link's covering spheres, which were fitted to
UR's meshes in those frames), and the same meshes as UR's data when it is present."""
from __future__ import annotations

import math
import os
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from spidp.planner.meshes import MESH_LINKS, has_meshes, link_meshes, mesh_source
from spidp.planner.robot import UR_MODELS, Robot

ROOT = Path(__file__).parents[1]
# UR's description data (development data, not shipped), where test_ur_models looks for it
DATA = Path(os.environ.get("SPIDP_UR_DESCRIPTION") or ROOT.parent / "shared" / "data" / "ur_description")


@pytest.mark.parametrize("model", UR_MODELS)
def test_meshes_lie_in_their_link_spheres(model):
    assert has_meshes(model)
    robot = Robot.ur(model)
    meshes = link_meshes(model)
    assert tuple(meshes) == MESH_LINKS
    q = (torch.rand(3, 6, generator=torch.Generator().manual_seed(1), dtype=torch.float64) * 2 - 1) * math.pi
    frames = robot.fk(q).numpy()
    centers, radii = robot.spheres(q)
    names = np.array(robot.sphere_link_names)
    for k, link in enumerate(MESH_LINKS[1:]):
        sel = names == link
        assert sel.any(), link
        v = np.asarray(meshes[link].vertices)
        for n in range(len(q)):
            placed = v @ frames[n, k, :3, :3].T + frames[n, k, :3, 3]
            c, r = centers[n, sel].numpy(), radii[sel].numpy()
            outside = (np.linalg.norm(placed[:, None] - c[None], axis=-1) - r[None]).min(1)
            assert outside.max() <= 1e-6, (model, link, float(outside.max()))


def test_stand_ins_say_so():
    assert mesh_source("ur20").startswith("stand-in") and mesh_source("ur30").startswith("stand-in")
    assert not mesh_source("ur5e").startswith("stand-in")


@pytest.mark.skipif(not (DATA / "meshes").is_dir(), reason=f"UR's description data not found at {DATA} (set SPIDP_UR_DESCRIPTION)")
@pytest.mark.parametrize("model", ["ur5", "ur5e", "ur16e", "ur30"])
def test_shipped_meshes_are_the_exported_ones(model):
    sys.path.insert(0, str(ROOT / "bench"))
    from sphere_coverage import link_meshes as from_data

    ours = link_meshes(model)
    for link, mesh in from_data(DATA, model).items():
        assert len(ours[link].faces) == len(mesh.faces)
        assert np.allclose(np.sort(ours[link].vertices, axis=0), np.sort(mesh.vertices, axis=0), atol=1e-6)
