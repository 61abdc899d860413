"""The SPI-DP outer loop: Ctrl-C keeps the best result, patience stops a stalled run."""
from __future__ import annotations

import pytest

from spidp.frontends import urscript
from spidp.optimize.optimizer import OptimizerConfig, optimize
from spidp.app.api import load_job
from spidp.app.job import JobOptions

TINY = """# spidp: free movel[1].v bounds=[0.05, 0.8]
movej([0, -1.5708, 1.5708, -1.5708, -1.5708, 0], a=1.4, v=1.05)
movel(p[0.3, -0.3, 0.3, 0, 3.1416, 0], a=0.5, v=0.1)
"""


def _job():
    return load_job("tiny.script", JobOptions(write_program=False), text=TINY)


def test_ctrl_c_stops_cleanly_and_keeps_the_best_so_far():
    job = _job()
    calls = {"n": 0}
    cycle = job.world().objectives["cycle_time"]

    def interrupting(traj, ctx):
        calls["n"] += 1
        if calls["n"] == 6:  # the user presses Ctrl-C during the 6th forward pass
            raise KeyboardInterrupt
        return cycle(traj, ctx)

    objectives = {**job.world().objectives, "interrupting": interrupting}
    res = optimize(job.world().shadow, job.free, job.world().start_q, {"interrupting": 1.0}, objectives,
                   OptimizerConfig(iterations=50, lr=0.05))
    assert res.stop_reason == "interrupted"
    assert res.iterations == 5 and len(res.history) == 5
    assert 0.1 < res.values["movel[1].v"][0] <= 0.8          # five Adam steps toward a faster move
    assert res.objective_after == pytest.approx(res.history[-1])
    assert res.cycle_time_after < res.cycle_time_before


def test_patience_stops_when_nothing_improves():
    job = _job()
    flat = lambda traj, ctx: traj.cycle_time * 0.0 + 1.0  # noqa: E731  (no gradient signal)
    res = optimize(job.world().shadow, job.free, job.world().start_q, {"flat": 1.0}, {"flat": flat},
                   OptimizerConfig(iterations=50, patience=3))
    assert res.stop_reason == "patience" and res.iterations == 3
    assert res.values == res.initial
