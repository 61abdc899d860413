"""Many programs as Ray tasks (issue 12): the same results as serial runs, failures stay per
program, a killed worker is retried, and nothing half-written is left behind."""
from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

from spidp.app import batch
from spidp.app.job import JobOptions
from spidp.app.programs import options_for
from spidp.testing import run_cli

ray = pytest.importorskip("ray", reason="the ray extra is not installed (pip install 'spidp[ray]')")
pytestmark = [pytest.mark.usefixtures("no_third_party_plugins"), pytest.mark.slow]   # Ray workers started and killed


@pytest.fixture
def programs(tmp_path: Path, tiny_script) -> list[Path]:
    paths = []
    for i, x in enumerate((".30", ".32", ".34")):
        path = tmp_path / f"p{i}.script"
        path.write_text(tiny_script(x))
        paths.append(path)
    (tmp_path / "broken.script").write_text("def prog():\n  movej([0, -1.57, 1.57, -1.57, -1.57, 0]\nend\n")
    return paths


def _options(path: Path) -> JobOptions:
    return options_for(path, JobOptions(iterations=4), several=True)


def test_ray_gives_the_serial_results_and_a_syntax_error_fails_alone(programs, tmp_path):
    from spidp.app.scale import run_on_ray

    paths = programs + [tmp_path / "broken.script"]
    serial = [batch.transpile_one(p, _options(p)) for p in paths]
    seen = []
    parallel = run_on_ray(paths, _options, False, seen.append, jobs=2)
    assert [o.exit_code for o in parallel] == [o.exit_code for o in serial] == [0, 0, 0, 2]
    for s, r in zip(serial, parallel):
        assert s.files == r.files and s.error == r.error
    assert sorted(str(o.path) for o in seen) == sorted(str(p) for p in paths)
    assert parallel[3].error.startswith(f"{tmp_path / 'broken.script'}:2:8: error: ")
    assert all(o.worker.startswith("ray node") for o in parallel)
    written = sorted(p.name for p in tmp_path.iterdir())
    assert written == ["broken.script", "p0.optimized.script", "p0.script", "p1.optimized.script", "p1.script",
                       "p2.optimized.script", "p2.script"]          # committed here, nothing half-written
    for p in programs:
        assert p.with_name(p.stem + ".optimized.script").read_bytes() == serial[programs.index(p)].files[
            p.with_name(p.stem + ".optimized.script")]


def crash_once(path: Path, options: JobOptions, want_diff: bool) -> batch.Outcome:
    """A runner whose worker dies (os._exit) the first time it meets each program."""
    marker = path.with_name(path.name + ".attempted")
    if not marker.exists():
        marker.write_text("1")
        os._exit(1)
    return batch.transpile_one(path, options, want_diff)


def test_a_killed_worker_is_retried(programs, tmp_path):
    from ray import cloudpickle

    from spidp.app.scale import run_on_ray

    cloudpickle.register_pickle_by_value(sys.modules[__name__])
    outcomes = run_on_ray(programs[:2], _options, False, lambda o: None, jobs=2, runner=crash_once)
    assert [o.exit_code for o in outcomes] == [0, 0]
    for p in programs[:2]:
        assert p.with_name(p.name + ".attempted").exists()
        assert p.with_name(p.stem + ".optimized.script").exists()
    assert not list(tmp_path.glob(".*.tmp"))


def test_the_cli_runs_folders_in_parallel_and_reports_each_program(programs, tmp_path):
    result = run_cli([str(tmp_path), "--jobs", "2", "--iterations", "2", "--no-progress"])
    assert result.exit_code == 2            # the broken program's input error; the others succeeded
    assert "3 of 4 programs succeeded" in result.stderr
    assert f"{tmp_path / 'broken.script'}:2:8: error:" in result.stderr
    for p in programs:
        assert p.with_name(p.stem + ".optimized.script").exists()
