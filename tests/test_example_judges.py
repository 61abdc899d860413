"""Every shipped example on both judges (the kinematic one and MuJoCo), from the state the output
check starts from (``spidp.executor.judges.judge``): optimized (a few iterations), each succeeds
on both with seed 0; as written (each collides: the examples show what planning fixes) both
stop in the same motion, the one the output check refuses.

The examples' runs are marked ``slow`` (about 1.5 min on a quiet 2-core machine, 5 min at load 6:
``pytest -m slow tests/test_example_judges.py``); a CI that splits its steps runs them apart."""
from __future__ import annotations

from pathlib import Path

import pytest

from spidp.app.api import load_job

from spidp.app.job import JobOptions
from spidp.executor.judges import JUDGES, job_mapping, judge
from spidp.executor.motions import check_motions

pytestmark = pytest.mark.slow     # every shipped example optimized and run on both judges

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
CASES = [("peg_in_hole.spi", "peg_in_hole.toml"), ("peg_in_hole.script", "peg_in_hole.script.toml"),
         ("pick_and_place.spi", "pick_and_place.toml"), ("ur5e_pick_place.script", "ur5e_pick_place.script.toml"),
         ("ur5e_pick_place.script", "cell/pick_place.toml")]
ITERATIONS = 2


def _job(program: str, config: str, text: str | None = None, iterations: int = 0):
    return load_job(EXAMPLES / program, JobOptions(config=EXAMPLES / config, iterations=iterations,
                                                   write_program=False), text=text)


def _stop(ex, labels: dict[int, str]) -> str | None:
    """The label of the statement a run's protective stop ended it in (None: no stop)."""
    if ex.first_contact is None:
        return None
    rec = next(s for s in ex.statements if any("protective stop" in e for e in s.events))
    return labels.get(rec.index, rec.name)


@pytest.mark.parametrize("program, config", CASES, ids=[f"{p}+{Path(c).stem}" for p, c in CASES])
def test_example_runs_on_both_judges(program: str, config: str) -> None:
    job = _job(program, config)
    written = [judge(job, executor=e, seed=0) for e in JUDGES]
    stops = {_stop(ex, job.labels) for ex in written}
    assert len(stops) == 1 and {ex.success for ex in written} == {next(iter(stops)) is None}, \
        [ex.events() for ex in written]
    optimized = _job(program, config, _job(program, config, iterations=ITERATIONS).optimize().text)
    for executor in JUDGES:
        ex = judge(optimized, executor=executor, seed=0)
        assert ex.success, (executor, ex.events())


def test_as_written_both_judges_stop_in_the_motion_the_check_refuses() -> None:
    job = _job("pick_and_place.spi", "pick_and_place.toml")
    world = job.world()
    checks = check_motions(job.program, world.robot, world.scene, world.task, start_q=world.start_q,
                           mapping=job_mapping(job))
    refused = [m.label for m in checks if m.first_run and m.checked and not m.ok]
    assert refused == ["MoveArm[2]"]                 # the straight move home past the cupboard
    for executor in JUDGES:
        ex = judge(job, executor=executor, seed=0)
        assert not ex.success and _stop(ex, job.labels) == "MoveArm[2]", (executor, ex.events())
