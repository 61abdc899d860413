"""spidp-tune (issue 12): a settings file that spidp-transpile reads, the same file for a seed on
one worker or two, clean errors for bad arguments, nothing written on failure or Ctrl-C."""
from __future__ import annotations

from pathlib import Path

import pytest

from spidp.app import tune
from spidp.testing import run_cli

pytestmark = [pytest.mark.usefixtures("no_third_party_plugins"), pytest.mark.slow]   # tuning runs, on Ray too


@pytest.fixture
def programs(tmp_path: Path, tiny_script) -> list[Path]:
    paths = []
    for i, x in enumerate((".30", ".34")):
        path = tmp_path / f"p{i}.script"
        path.write_text(tiny_script(x))
        paths.append(path)
    return paths


def run_tune(args: list[str]) -> tuple[int, str, str]:
    import contextlib
    import io

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = tune.main(args)
        except SystemExit as exc:
            code = exc.code
    return code, out.getvalue(), err.getvalue()


def test_the_file_is_read_by_transpile_and_the_same_for_a_seed(programs, tmp_path):
    a, b = tmp_path / "a.toml", tmp_path / "b.toml"
    args = [str(p) for p in programs] + ["--trials", "3", "--iterations", "2", "--seed", "7"]
    code, out, err = run_tune(args + ["--out", str(a)])
    assert code == 0, err
    assert run_tune(args + ["--out", str(b)])[0] == 0
    assert a.read_bytes() == b.read_bytes()
    text = a.read_text()
    assert "[optimizer]" in text and "[planner]" in text and f"wrote {a}" in out
    import tomllib
    tables = tomllib.loads(text)
    assert set(tables) == {"optimizer", "planner"}
    # the file holds the winner of the final rung, which the table printed first
    best = out.splitlines()[2].split()[:2]
    assert f"# {' '.join(best)}:" in text or (best[0] == "defaults" and "change nothing" in text)
    result = run_cli([str(programs[0]), "--settings", str(a), "--iterations", "1", "-o", str(tmp_path / "o.script"),
                      "--no-progress"])
    assert result.exit_code == 0, result.stderr
    other = run_tune(args[:-1] + ["8", "--out", str(b)])
    assert other[0] == 0 and b.read_bytes() != a.read_bytes()   # another seed samples other settings


def test_the_samples_and_the_rungs():
    first = tune.sample_settings(3, seed=1)
    assert [s.label for s in first] == ["defaults", "trial 1", "trial 2", "trial 3"]
    assert tune.sample_settings(5, seed=1)[:4] == first          # trial i does not depend on K
    for s in first[1:]:
        assert {d.key for d in tune.SPACE} == set(s.tables["optimizer"]) | set(s.tables["planner"])
        for d in tune.SPACE:
            v = s.tables[d.table][d.key]
            assert v in d.choices if d.kind == "choice" else d.lo <= v <= d.hi
    assert tune.schedule(9, 30) == [(9, 3), (3, 10), (1, 30)]
    assert tune.schedule(8, 30) == [(8, 10), (2, 30)]
    assert tune.schedule(8, 30, "random") == [(8, 30)]
    assert tune.schedule(3, 3) == [(3, 3)]                         # the first rung keeps >= 2 iterations


def test_scores_are_relative_to_the_defaults_and_failures_are_penalized(programs):
    from spidp.app.batch import Outcome

    def ok(f: float) -> Outcome:
        return Outcome(programs[0], 0, metrics={"objective_after": f, "collision_free": True})

    rows = [[ok(10.0), ok(4.0), Outcome(programs[0], 3)],
            [ok(9.0), Outcome(programs[0], 0, metrics={"objective_after": 1.0, "collision_free": False}),
             Outcome(programs[0], 3)],
            [Outcome(programs[0], 3), ok(2.0), Outcome(programs[0], 3)]]
    scores = tune.program_scores(rows)
    assert scores[0] == [0.0, 0.0, 0.0]
    assert scores[1] == [pytest.approx(-0.1), tune.PENALTY, 0.0]   # not collision-free: penalized
    assert scores[2] == [tune.PENALTY, pytest.approx(-0.5), 0.0]  # all failed on the 3rd: no effect


@pytest.mark.parametrize("extra, message", [
    (["--trials", "0"], "--trials: must be 1 or more"),
    (["--trials", "2", "--iterations", "0"], "--iterations: must be 1 or more"),
    (["--trials", "2", "--jobs", "x"], "--jobs: not an integer"),
    ([], "the following arguments are required: --trials"),
])
def test_bad_options_are_usage_errors(programs, tmp_path, extra, message):
    code, _, err = run_tune([str(programs[0])] + extra + ["--out", str(tmp_path / "t.toml")])
    assert code == 2 and message in err and "Traceback" not in err
    assert not (tmp_path / "t.toml").exists()


def test_bad_inputs_are_located_errors_and_nothing_is_written(programs, tmp_path, tiny_script):
    out = tmp_path / "t.toml"
    broken = tmp_path / "broken.script"
    broken.write_text("def prog():\n  movej([0, -1.57, 1.57, -1.57, -1.57, 0]\nend\n")
    config = programs[0].with_name("p0.script.toml")
    config.write_text("[optimizer]\nlr = 0.05\n")
    cases = [([str(programs[0]), str(broken)], f"{broken}:2:8: error: "),
             ([str(tmp_path / "missing.script")], "missing.script: error: no such file"),
             ([str(programs[0]), "--holdout", str(programs[0])], "is also a program to tune on"),
             ([str(programs[0]), "--out", str(tmp_path)], "is a folder, not a file"),
             ([str(programs[0]), "--out", str(tmp_path / "no" / "t.toml")], "does not exist or is not writable"),
             ([str(programs[0]), "--out", str(programs[1])], "its name ends in .toml"),
             ([str(programs[0]), "--out", str(config)], "is the config of a program")]
    for args, message in cases:
        code, _, err = run_tune(args + ["--trials", "2", "--iterations", "1"]
                                + ([] if "--out" in args else ["--out", str(out)]))
        assert code == 2 and message in err, (args, err)
        assert "Traceback" not in err and not out.exists()
    assert programs[1].read_text() == tiny_script(".34") and config.read_text() == "[optimizer]\nlr = 0.05\n"


def test_all_failing_or_interrupted_runs_write_nothing(programs, tmp_path, monkeypatch, tiny_script):
    out = tmp_path / "t.toml"
    far = tmp_path / "far.script"                   # loads, but the target is out of reach
    far.write_text(tiny_script("5.0"))
    code, _, err = run_tune([str(far), "--trials", "1", "--iterations", "1", "--out", str(out)])
    assert code == 3 and "no setting gave a result on any program" in err and not out.exists()

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt
    monkeypatch.setattr(tune, "transpile_one", interrupted)
    code, _, err = run_tune([str(programs[0]), "--trials", "1", "--iterations", "1", "--out", str(out)])
    assert code == 130 and "interrupted; nothing was written" in err and not out.exists()


def test_ray_workers_give_the_serial_file(programs, tmp_path):
    pytest.importorskip("ray", reason="the ray extra is not installed (pip install 'spidp[ray]')")
    serial, parallel = tmp_path / "serial.toml", tmp_path / "ray.toml"
    args = [str(p) for p in programs] + ["--trials", "2", "--iterations", "2", "--method", "random"]
    assert run_tune(args + ["--out", str(serial)])[0] == 0
    code, _, err = run_tune(args + ["--jobs", "2", "--out", str(parallel)])
    assert code == 0, err
    assert parallel.read_bytes() == serial.read_bytes()

