"""Golden-file tests: every case under tests/golden/ and every fixture program, byte for byte.

A case directory holds ``input.<ext>`` and either ``args.txt`` (CLI arguments; the output
must equal ``expected.<ext>`` and ``--list-params --json`` must equal ``expected-params.json``)
or ``options.toml`` (``[set]`` new parameter values written by ``spidp.backend.emit``; the
output must equal ``expected.<ext>``). An optional ``config.toml`` is passed as ``--config``.
Run ``pytest --update-golden`` to rewrite the expected files after an intended change.
"""
from __future__ import annotations

import difflib
import shlex
import tomllib
from pathlib import Path

import pytest

from spidp.plugins import manager as plugins
from spidp.params.config import load_config
from spidp.params.find import find_parameters
from spidp.lang.source import SourceText
from spidp.testing import emit_with_values, expected_name, run_cli

TESTS = Path(__file__).parent
GOLDEN = TESTS / "golden"
CLI_CASES = sorted(p.parent for p in GOLDEN.glob("*/args.txt"))
EDIT_CASES = sorted(p.parent for p in GOLDEN.glob("*/options.toml"))
FIXTURES = sorted(p for p in (TESTS / "fixtures").rglob("*") if p.is_file()
                  and any(p.name.endswith(e) for f in plugins.frontends().values() for e in f.extensions))


pytestmark = pytest.mark.usefixtures("no_third_party_plugins")


def case_input(case: Path) -> Path:
    (path,) = case.glob("input.*")
    return path


def config_args(case: Path) -> list[str]:
    config = case / "config.toml"
    return ["--config", str(config)] if config.exists() else []


def test_the_required_cases_exist() -> None:
    assert len(CLI_CASES) >= 5 and len(EDIT_CASES) >= 1


@pytest.mark.parametrize("case", CLI_CASES, ids=lambda p: p.name)
def test_cli_case(case: Path, tmp_path: Path, golden) -> None:
    source = case_input(case)
    out = tmp_path / f"output{source.suffix}"
    args = shlex.split((case / "args.txt").read_text(), comments=True)
    result = run_cli([str(source), "-o", str(out), *config_args(case), *args])
    assert result.exit_code == 0, result.stderr
    golden(case, out.read_bytes())
    listing = run_cli([str(source), "--list-params", "--json", *config_args(case)])
    assert listing.exit_code == 0, listing.stderr
    golden(case, listing.stdout.replace(str(case), "<case>").encode(), "expected-params.json")


def new_values(case: Path) -> dict:
    return tomllib.loads((case / "options.toml").read_text())["set"]


def edited_output(case: Path) -> bytes:
    config = case / "config.toml"
    text = emit_with_values(case_input(case), new_values(case), config if config.exists() else None)
    return SourceText(text).encode()


@pytest.mark.parametrize("case", EDIT_CASES, ids=lambda p: p.name)
def test_edit_case(case: Path, golden) -> None:
    golden(case, edited_output(case))


@pytest.mark.parametrize("case", EDIT_CASES, ids=lambda p: p.name)
def test_edits_touch_only_the_literals_of_the_set_parameters(case: Path) -> None:
    source = SourceText.read(case_input(case))
    program = plugins.frontend_for(case_input(case)).parse(source.text, str(case_input(case)))
    config = case / "config.toml"
    params = find_parameters(program, load_config(config) if config.exists() else None)
    spans = [lit.span for p in params if p.name in new_values(case) for lit in p.literals]
    expected = (case / expected_name(case)).read_bytes().decode("utf-8", "surrogateescape")
    changes = [op for op in difflib.SequenceMatcher(None, source.text, expected, autojunk=False)
               .get_opcodes() if op[0] != "equal"]
    assert changes, "the edit case changes nothing"
    for _, i1, i2, _, _ in changes:
        assert any(s.start <= i1 and i2 <= s.end for s in spans), \
            f"bytes {i1}..{i2} ({source.text[i1:i2]!r}) changed outside the edited literals"


@pytest.mark.parametrize("program", FIXTURES, ids=lambda p: str(p.relative_to(TESTS / "fixtures")))
def test_every_fixture_round_trips_through_the_cli(program: Path, tmp_path: Path) -> None:
    out = tmp_path / f"out{program.suffix}"
    result = run_cli([str(program), "-o", str(out)])
    assert result.exit_code == 0, result.stderr
    assert out.read_bytes() == program.read_bytes()
