"""Run-to-run determinism where it was lost: the via-chain chosen for a fixed plan
(``spidp.shadow.viachain.choose``: thinning, ``refine``, ``fit_radii``) has the same bits in two
fresh processes and on repeats inside one. Its refinement once solved with
``torch.linalg.lstsq``, whose CPU default (MKL's gelsy) returned last-bit different solutions
depending on where its buffers lay; the rounds amplified that into via-points 1e-3 rad apart and
a control cycle of cycle time between two runs of the same cupboard trial."""
from __future__ import annotations

import subprocess
import sys

CHOOSE = """
import hashlib, math
import torch
from spidp.planner.robot import Robot
from spidp.shadow import viachain
from spidp.shadow.blends import tcp_positions

torch.set_num_threads(1)
s = torch.linspace(0.0, 1.0, 24, dtype=torch.float64)[:, None]
qa = torch.tensor([2.4208, -1.231, 2.0539, -2.3937, -1.5708, 0.85], dtype=torch.float64)
qb = torch.tensor([3.435, -1.231, 2.0539, -2.3937, -1.5708, 1.8642], dtype=torch.float64)
q = qa + s * (qb - qa)
bump = torch.sin(math.pi * s[:, 0])
q[:, 0] += 0.05 * torch.sin(3 * math.pi * s[:, 0])      # a curved plan: refine moves every via-point
q[:, 1] -= 0.3 * bump
q[:, 2] -= 0.15 * bump
robot = Robot.ur5(elbow_limit=math.pi)
held = []
for k in range(3):                                      # repeats, with other buffers allocated between them
    held.append(torch.empty(1 + 37 * k, dtype=torch.float64))
    c = viachain.choose(tcp_positions(robot), q, torch.tensor(1.05, dtype=torch.float64),
                        torch.tensor(1.4, dtype=torch.float64), robot.max_velocity.to(q))
    assert c.count > 2 and bool(c.offsets.abs().max() > 1e-4), "refine did not move the via-points"
    h = hashlib.sha256(repr(c.kept).encode() + c.radii.numpy().tobytes() + c.offsets.numpy().tobytes())
    print(h.hexdigest(), c.duration.hex())
"""


def test_via_chain_of_a_plan_is_bit_identical_across_processes_and_repeats() -> None:
    runs = [subprocess.Popen([sys.executable, "-c", CHOOSE], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            for _ in range(2)]
    outputs = []
    for run in runs:
        out, err = run.communicate(timeout=300)
        assert run.returncode == 0, err
        outputs += out.splitlines()
    assert len(outputs) == 6 and len(set(outputs)) == 1, outputs
