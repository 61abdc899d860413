"""Run-to-run determinism where it was lost: the via-chain chosen for a fixed plan
(``spidp.shadow.viachain.choose``: thinning, ``refine``, ``fit_radii``) has the same bits in two
fresh processes and on repeats inside one, and float noise in the plan moves it by as little.
Its refinement once solved with ``torch.linalg.lstsq``, whose CPU default (MKL's gelsy) returned
last-bit different solutions depending on where its buffers lay; the rounds amplified that into
via-points 1e-5..1e-3 rad apart and a control cycle of cycle time between two runs of the same
cupboard trial. Run as a script, this file prints the digests of REPEATS repeats."""
from __future__ import annotations

import hashlib
import math
import subprocess
import sys

import pytest
import torch

from spidp.planner.robot import Robot
from spidp.shadow import viachain
from spidp.shadow.blends import tcp_positions

REPEATS = 6         # choices per process (the lstsq refine differed in 3 of 4 processes within 6)


def curved_plan() -> torch.Tensor:
    """A planned-like path (24, 6) over an obstacle, curved sideways: refine moves every via-point."""
    s = torch.linspace(0.0, 1.0, 24, dtype=torch.float64)[:, None]
    qa = torch.tensor([2.4208, -1.231, 2.0539, -2.3937, -1.5708, 0.85], dtype=torch.float64)
    qb = torch.tensor([3.435, -1.231, 2.0539, -2.3937, -1.5708, 1.8642], dtype=torch.float64)
    q = qa + s * (qb - qa)
    bump = torch.sin(math.pi * s[:, 0])
    q[:, 0] += 0.05 * torch.sin(3 * math.pi * s[:, 0])
    q[:, 1] -= 0.3 * bump
    q[:, 2] -= 0.15 * bump
    return q


def choose(q: torch.Tensor) -> viachain.ViaChain:
    robot = Robot.ur5(elbow_limit=math.pi)
    chain = viachain.choose(tcp_positions(robot), q, torch.tensor(1.05, dtype=torch.float64),
                            torch.tensor(1.4, dtype=torch.float64), robot.max_velocity.to(q))
    assert chain.count > 2 and float(chain.offsets.abs().max()) > 1e-4, "refine did not move the via-points"
    return chain


def digest(chain: viachain.ViaChain) -> str:
    h = hashlib.sha256(repr(chain.kept).encode() + chain.radii.numpy().tobytes() + chain.offsets.numpy().tobytes())
    return f"{h.hexdigest()} {chain.duration.hex()}"


@pytest.mark.slow      # two fresh processes (12 s of the fast part)
def test_via_chain_of_a_plan_is_bit_identical_across_processes_and_repeats() -> None:
    runs = [subprocess.Popen([sys.executable, __file__], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            for _ in range(2)]
    outputs = []
    for run in runs:
        out, err = run.communicate(timeout=300)
        assert run.returncode == 0, err
        outputs += out.splitlines()
    assert len(outputs) == 2 * REPEATS and len(set(outputs)) == 1, outputs


def test_via_chain_moves_as_little_as_the_noise_in_its_plan() -> None:
    """1e-9 rad of noise on every joint of the plan: the same via-points (kept, stops, time) within
    1e-7 rad and blends within 1e-7 m (measured: 3e-9; with the lstsq refine they moved 2e-5)."""
    q = curved_plan()
    base = choose(q)
    gen = torch.Generator().manual_seed(0)
    for _ in range(2):
        noisy = choose(q + 1e-9 * (2 * torch.rand(q.shape, generator=gen, dtype=q.dtype) - 1))
        assert noisy.kept == base.kept and noisy.stops == base.stops
        assert abs(noisy.duration - base.duration) < viachain.TIE
        assert float((noisy.points(q) - base.points(q)).abs().max()) < 1e-7
        assert float((noisy.radii - base.radii).abs().max()) < 1e-7


if __name__ == "__main__":
    torch.set_num_threads(1)
    plan, held = curved_plan(), []
    for k in range(REPEATS):                # with other buffers allocated between them
        held.append(torch.empty(1 + 97 * k, dtype=torch.float64))
        print(digest(choose(plan)))
