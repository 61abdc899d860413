"""The shadow program: which calls one cycle executes, how skills chain, and the SPI-DP optimizer."""
from __future__ import annotations

from pathlib import Path

import pytest
import torch

import spidp
from spidp.executor import execute
from spidp.params.find import call_labels
from spidp.lang.diagnostics import InfeasibleError
from spidp.frontends import skillcode, urscript
from spidp.optimize.optimizer import OptimizerConfig, optimize
from spidp.app.api import load_job
from spidp.app.job import JobOptions
from spidp.plugins import manager as plugins
from spidp.shadow.program import executed_calls

FIXTURES = Path(__file__).parent / "fixtures"

POLYSCOPE = """\
def Program():
  set_tcp(p[0.0, 0.0, 0.1, 0.0, 0.0, 0.0])
  thread watcher():
    while True:
      movej([1, 1, 1, 1, 1, 1])
      sync()
    end
  end
  def helper():
    movel(p[0.3, -0.4, 0.3, 0, 3.1416, 0], a=1.2, v=0.25)
  end
  def unused():
    textmsg("never")
  end
  w = run watcher()
  while (True):
    movej([0, -1.5708, 1.5708, -1.5708, -1.5708, 0], a=1.4, v=1.05)
    helper()
    if x > 0:
      sleep(1.0)
    elif x < -1:
      sleep(3.0)
    else:
      sleep(2.0)
    end
  end
end
"""


def names(program) -> list[str]:
    return [c.name for _, c in executed_calls(program, plugins.skills())]


def test_polyscope_single_def_runs_its_body_once():
    program = urscript.parse(POLYSCOPE, "prog.script")
    calls = executed_calls(program, plugins.skills())
    # the thread's movej/sync, the uncalled def and the other if branches are not executed;
    # the user def is inlined; the while body runs once
    assert [c.name for _, c in calls] == ["set_tcp", "movej", "movel", "sleep"]
    sleep = calls[-1][1]
    assert POLYSCOPE[sleep.span.start:sleep.span.end] == "sleep(1.0)"
    # indices refer to program.calls() (source order)
    all_calls = list(program.calls())
    assert all(all_calls[i] is c for i, c in calls)
    assert [all_calls[i].name for i, _ in calls] == ["set_tcp", "movej", "movel", "sleep"]


def test_top_level_statements_run_and_defs_run_only_where_called():
    text = "def f():\n  movel(p[0.3, -0.4, 0.3, 0, 3.14, 0])\nend\nmovej([0, -1.57, 1.57, -1.57, -1.57, 0])\nf()\nf()\n"
    assert names(urscript.parse(text)) == ["movej", "movel", "movel"]


def test_recursion_stops_at_the_depth_limit():
    text = "def f():\n  sleep(0.1)\n  f()\nend\nf()\n"
    calls = names(urscript.parse(text))
    assert calls[:3] == ["sleep", "sleep", "sleep"] and calls[-1] == "f" and len(calls) == 33


def test_skillcode_sub_is_inlined():
    path = FIXTURES / "skillcode" / "peg_in_hole.spi"
    program = skillcode.parse(path.read_text(), str(path))
    assert names(program) == ["MoveArm", "MoveArm", "SpiralSearch", "Insert"]


def test_skillcode_pick_and_place_order():
    path = FIXTURES / "skillcode" / "pick_and_place.spi"
    program = skillcode.parse(path.read_text(), str(path))
    got = names(program)
    assert got.index("Grasp") < got.index("Place") and got.count("Approach") >= 3


# ---------------------------------------------------------------- chaining
CHAIN = """\
movej([0, -1.5708, 1.5708, -1.5708, -1.5708, 0], a=1.4, v=1.05)
movel(p[0.3, -0.4, 0.3, 0, 3.1416, 0], a=1.2, v=0.25)
sleep(0.5)
movej([0.3, -1.4, 1.5, -1.6, -1.5, 0.1], a=1.4, v=0.8)
textmsg("done")
"""


def test_shadow_program_chains_each_skill_from_the_previous_end_state():
    job = load_job("chain.script", JobOptions(write_program=False), text=CHAIN)
    start = torch.tensor([[0.1, -1.5, 1.5, -1.5, -1.5, 0.0]] * 2, dtype=torch.float64)
    traj = job.world().shadow.forward({}, start)
    assert [b.stmt.name for b in traj.statements] == ["movej", "movel", "sleep", "movej", "textmsg"]
    assert [b.opaque for b in traj.statements] == [False, False, False, False, True]
    assert torch.allclose(traj.segments[0].q[:, 0], start)
    for prev, seg in zip(traj.segments, traj.segments[1:]):
        assert torch.allclose(seg.q[:, 0], prev.end.q)
    assert torch.allclose(traj.segments[3].end.q, torch.tensor([0.3, -1.4, 1.5, -1.6, -1.5, 0.1], dtype=torch.float64))
    d = traj.durations
    assert d.shape == (2, 5) and float(d[0, 2]) == pytest.approx(0.5) and float(d[0, 4]) == 0.0
    assert torch.allclose(traj.starts, torch.cumsum(d, -1) - d)
    assert torch.allclose(traj.cycle_time, d.sum(-1))
    assert traj.success.tolist() == [1.0, 1.0]


# ---------------------------------------------------------------- optimizer
TINY = """\
# spidp: free movel[1].v bounds=[0.05, 0.8]
# spidp: free movel[1].a bounds=[0.2, 2.5]
movej([0, -1.5708, 1.5708, -1.5708, -1.5708, 0], a=1.4, v=1.05)
movel(p[0.3, -0.3, 0.3, 0, 3.1416, 0], a=0.5, v=0.1)
"""


def run_opt(text: str = TINY, **cfg):
    job = load_job("tiny.script", JobOptions(write_program=False), text=text)
    config = OptimizerConfig(**{"iterations": 25, "lr": 0.05, **cfg})
    return job, optimize(job.world().shadow, job.free, job.world().start_q, job.weights, job.world().objectives, config)


def test_optimizer_shortens_the_cycle_and_stays_in_bounds():
    job, res = run_opt()
    assert {p.name for p in job.free} == {"movel[1].v", "movel[1].a"}
    assert res.cycle_time_after < res.cycle_time_before - 0.1
    assert res.objective_after < res.objective_before
    assert 0.05 <= res.values["movel[1].v"][0] <= 0.8 and 0.2 <= res.values["movel[1].a"][0] <= 2.5
    assert res.values["movel[1].v"][0] > 0.1                 # faster than the program's own speed
    assert res.initial == {"movel[1].v": [0.1], "movel[1].a": [0.5]}
    assert res.history == sorted(res.history, reverse=True)  # best-so-far never gets worse
    assert res.objective_after == pytest.approx(res.history[-1])


def test_optimizer_is_deterministic_for_a_seed():
    _, a = run_opt(starts=2, seed=3, iterations=8)
    _, b = run_opt(starts=2, seed=3, iterations=8)
    assert a.values == b.values and a.history == b.history and a.best_start == b.best_start


def test_multistart_returns_the_best_start():
    _, one = run_opt(starts=1, iterations=6)
    _, three = run_opt(starts=3, iterations=6, seed=1)
    assert 0 <= three.best_start < 3
    # start 0 is the program's own values in both runs and Adam acts per element, so the best of
    # three starts can only be as good or better
    assert three.objective_after <= one.objective_after + 1e-9
    assert three.objective_after == pytest.approx(min(three.history))


def test_initial_value_outside_bounds_is_infeasible():
    # caught where the annotation is applied ...
    text = TINY.replace("bounds=[0.05, 0.8]", "bounds=[0.2, 0.8]")
    with pytest.raises(InfeasibleError, match="exclude its initial value"):
        run_opt(text)
    # ... and by the optimizer itself for bounds set any other way
    job = load_job("tiny.script", JobOptions(write_program=False), text=TINY)
    v = next(p for p in job.free if p.name == "movel[1].v")
    v.bounds = ([0.2], [0.8])
    with pytest.raises(InfeasibleError, match="outside its bounds"):
        optimize(job.world().shadow, job.free, job.world().start_q, job.weights, job.world().objectives,
                 OptimizerConfig(iterations=2))


def test_a_nested_demonstration_literal_reaches_the_skill():
    from spidp.frontends import skillcode
    path = Path(__file__).parent / "fixtures" / "skillcode" / "pick_and_place.spi"
    job = load_job(path, JobOptions(write_program=False))
    transfer = next(b for b in job.world().shadow.statements if b.stmt.name == "Transfer")
    demo = job.world().shadow.arguments(transfer, {})["demonstration"]
    assert len(demo) == 3 and all(len(q) == 6 for q in demo)


def test_a_target_from_where_the_robot_stands_is_timed_as_the_controller_runs_it(tmp_path: Path) -> None:
    """``pose_trans(get_actual_tcp_pose(), ...)`` is the TCP where the statement before ended
    (an insertion from where a search found the hole): the shadow times the move, not zero."""
    prog = tmp_path / "p.script"
    prog.write_bytes(b"def p():\r\n\tmovej([1.5708, -1.5708, 1.5708, -1.5708, -1.5708, 0.0], a=1.4, v=1.05)\r\n"
                     b"\t$ 2 \"MoveL\"\r\n\tmovel(pose_trans(get_actual_tcp_pose(), p[0, 0, 0.05, 0, 0, 0]), a=0.5, v=0.05)\r\n"
                     b"end\r\n")
    job = spidp.load_job(prog, spidp.JobOptions(write_program=False))
    world = job.world()
    with torch.no_grad():
        traj = world.shadow.forward({}, world.start_q[None])
    predicted = {job.labels.get(b.stmt.index): float(traj.durations[0, j]) for j, b in enumerate(traj.statements)}
    program = urscript.parse(prog.read_text(), str(prog))
    ex = execute(program, robot=world.robot, start_q=tuple(float(x) for x in world.start_q))
    executed = {label: seconds for label, _, seconds, _ in ex.statement_times(call_labels(program))}
    assert predicted["movel[1]"] > 1.0                          # 5 cm at 5 cm/s
    assert predicted["movel[1]"] == pytest.approx(executed["movel[1]"], abs=1e-9)
