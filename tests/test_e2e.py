"""End to end: the CLI optimizes a program with a planned motion, writes the via-point block,
and a re-run on its own output sees the same parameters and replaces the block.

Each case is ``tests/golden/e2e_*/`` with ``input.<ext>``, ``config.toml``, ``e2e-args.txt``
(CLI arguments: few iterations, a fixed seed) and the golden output ``expected.<ext>``
(``pytest --update-golden`` rewrites it). ``test_golden.py`` does not run these cases (they have
no ``args.txt``): the checks here go beyond byte equality.
"""
from __future__ import annotations

import difflib
import json
import shlex
from pathlib import Path

import pytest

from spidp.plugins import manager as plugins
from spidp.lang.generated import generated_spans
from spidp.params.config import load_config
from spidp.params.find import find_parameters
from spidp.lang.source import SourceText
from spidp.testing import run_cli

GOLDEN = Path(__file__).parent / "golden"
CASES = sorted(p.parent for p in GOLDEN.glob("e2e_*/e2e-args.txt"))
PLANNED = {"e2e_peg_in_hole_spi": ["plan:MoveArm[2]"], "e2e_over_the_block_script": ["plan:movej[3]"]}


pytestmark = pytest.mark.usefixtures("no_third_party_plugins")


def test_the_cases_exist() -> None:
    assert sorted(c.name for c in CASES) == sorted(PLANNED)


def _strip_blocks(text: str) -> str:
    out, pos = [], 0
    for start, end in generated_spans(text):
        out.append(text[pos:start])
        pos = end
        if text.startswith("\r\n", pos):
            pos += 2
        elif text.startswith("\n", pos):
            pos += 1
    return "".join(out) + text[pos:]


def _params(path: Path, config: Path) -> list[dict]:
    result = run_cli([str(path), "--list-params", "--json", "--config", str(config)])
    assert result.exit_code == 0, result.stderr
    # bounds given as ±delta move with the value, so they are not compared
    return [{k: r[k] for k in ("name", "kind", "free", "unit")} for r in json.loads(result.stdout)]


@pytest.mark.parametrize("case", CASES, ids=lambda p: p.name)
def test_e2e_case(case: Path, tmp_path: Path, golden) -> None:
    (source,) = case.glob("input.*")
    config = case / "config.toml"
    out, report = tmp_path / f"out{source.suffix}", tmp_path / "report.json"
    args = shlex.split((case / "e2e-args.txt").read_text(), comments=True)
    result = run_cli([str(source), "-o", str(out), "--config", str(config), "--report", str(report), *args])
    assert result.exit_code == 0, result.stderr
    golden(case, out.read_bytes())

    text_in = SourceText.read(source).text
    text_out = SourceText.read(out).text
    # exactly one block per planned motion, just before the planned statement's line
    spans = generated_spans(text_out)
    markers = [text_out[s:e].split("spidp:", 1)[1].split(" ", 1)[0] for s, e in spans]
    assert markers == PLANNED[case.name]
    # outside the block, only literals of free parameters changed
    program = plugins.frontend_for(source).parse(text_in, str(source))
    params = find_parameters(program, load_config(config))
    free_spans = [lit.span for p in params if p.free for lit in p.literals]
    changes = [op for op in difflib.SequenceMatcher(None, text_in, _strip_blocks(text_out), autojunk=False)
               .get_opcodes() if op[0] != "equal"]
    assert changes, "nothing was optimized"
    for _, i1, i2, _, _ in changes:
        assert any(s.start <= i1 and i2 <= s.end for s in free_spans), \
            f"bytes {i1}..{i2} ({text_in[i1:i2]!r}) changed outside the free literals"
    rep = json.loads(report.read_text())
    assert rep["status"] == "ok"
    assert rep["objective"]["after"] < rep["objective"]["before"]
    (motion,) = rep["planned_motions"]
    assert motion["collision_free"] and motion["via_points"]["blended_collision_free"]
    assert motion["via_points"]["block"] == PLANNED[case.name][0]

    # a re-run on the output: the same parameters (names, kinds, units, free) and one block
    assert _params(out, config) == _params(source, config)
    out2 = tmp_path / f"out2{source.suffix}"
    again = run_cli([str(out), "-o", str(out2), "--config", str(config), "--iterations", "1", "--seed", "0",
                     "--no-progress"])
    assert again.exit_code == 0, again.stderr
    text2 = SourceText.read(out2).text
    assert [text2[s:e].split("spidp:", 1)[1].split(" ", 1)[0] for s, e in generated_spans(text2)] == markers
    assert text2.count(">>> spidp:") == 1 and text2.count("<<< spidp:") == 1
    assert len(_strip_blocks(text2).splitlines()) == len(text_in.splitlines())
