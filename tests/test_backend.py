"""The lossless backend: number styles, span splicing, value edits and generated blocks."""
from __future__ import annotations

import re
from types import SimpleNamespace

import pytest
from hypothesis import given, strategies as st

from spidp.lang import ir
from spidp.lang.splice import Edit, EditConflictError, splice
from spidp.lang.generated import begin_marker, end_marker
from spidp.emit.values import emit, value_edits
from spidp.emit.blocks import replace_block
from spidp.lang.diagnostics import ConfigError, SpidpError
from spidp.lang.numfmt import format_like
from spidp.lang.source import SourceText, Span


# ---------------------------------------------------------------- numfmt: examples
@pytest.mark.parametrize("old, value, is_int, expected", [
    (".2085", 0.2101, False, ".2101"),
    ("-.4817", -0.479, False, "-.4790"),
    (".2085", 1.5, False, "1.5000"),
    ("-.4817", 0.25, False, ".2500"),
    (".208562815508", -1.2203514690612, False, "-1.220351469061"),
    ("0.000000", 0.1234567, False, "0.123457"),
    ("0.250", 0.3, False, "0.300"),
    ("1e-6", 2.5e-6, False, "2.5e-6"),
    ("1e-6", 3e-6, False, "3e-6"),
    ("1.0E-10", 2e-10, False, "2.0E-10"),
    ("2.2262468560063465E-5", 2.5e-4, False, "2.5000000000000000E-4"),
    ("1E-05", 1.5e-7, False, "1.5E-07"),
    ("1e+3", 1500.0, False, "1.5e+3"),
    ("1.3962634015954636", 1.5, False, "1.5"),
    ("1.0471975511965976", 0.1 + 0.2, False, "0.30000000000000004"),
    ("1.0", 2.0, False, "2.0"),
    ("0.25", 1e-5, False, "0.00001"),
    ("1", 0.25, False, "0.25"),
    ("1", 2.0, False, "2"),
    ("1.", 3.0, False, "3."),
    ("300", 301.4, True, "301"),
    ("300", 301.6, True, "302"),
    ("300.0", 250.2, True, "250"),
    ("-2", 3, True, "3"),
    ("+0.5", 0.25, False, "+0.25"),
    ("+0.5", -0.25, False, "-0.25"),
    ("-0.3", 0.1, False, "0.1"),
    (".5", -0.00001, False, ".0"),
])
def test_format_like_examples(old: str, value: float, is_int: bool, expected: str) -> None:
    assert format_like(old, value, is_int) == expected


@pytest.mark.parametrize("old", ["abc", "", "1.2.3", "."])
def test_format_like_rejects_non_literals(old: str) -> None:
    with pytest.raises(ValueError, match="not a numeric literal"):
        format_like(old, 1.0, False)


@pytest.mark.parametrize("value", [float("nan"), float("inf"), -float("inf")])
def test_format_like_rejects_non_finite(value: float) -> None:
    with pytest.raises(ValueError, match="cannot write"):
        format_like("0.5", value, False)


# ---------------------------------------------------------------- numfmt: properties
finite = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False, allow_infinity=False)
tiny_or_huge = st.floats(min_value=1e-30, max_value=1e30) | st.floats(min_value=-1e30, max_value=-1e-30)


@given(value=finite, decimals=st.integers(1, 15), negative=st.booleans())
def test_leading_dot_keeps_decimals_and_drops_the_zero(value: float, decimals: int, negative: bool) -> None:
    old = ("-" if negative else "") + "." + "1" * decimals
    text = format_like(old, value, False)
    assert abs(float(text) - value) <= 0.5 * 10 ** -decimals * (1 + 1e-9) + abs(value) * 1e-15
    assert len(text.split(".")[1]) == decimals
    assert text.lstrip("-").startswith(".") == (abs(float(text)) < 1)
    assert not re.fullmatch(r"-[.0]+", text)  # no negative zero


@given(value=finite, decimals=st.integers(2, 12))
def test_fixed_decimals_keep_their_count(value: float, decimals: int) -> None:
    old = "0." + "0" * decimals
    text = format_like(old, value, False)
    assert len(text.split(".")[1]) == decimals
    assert re.fullmatch(r"-?\d+\.\d+", text)
    assert abs(float(text) - value) <= 0.5 * 10 ** -decimals * (1 + 1e-9) + abs(value) * 1e-15


@given(value=finite | tiny_or_huge, old=st.sampled_from(["1.3962634015954636", "0.25", "1.0", "9.82"]))
def test_plain_floats_round_trip_exactly(value: float, old: str) -> None:
    text = format_like(old, value, False)
    assert float(text) == value
    assert re.fullmatch(r"-?\d+\.\d+", text)  # positional, never exponent form, never an int


@given(value=finite | tiny_or_huge,
       old=st.sampled_from(["1e-6", "1.0E-10", "2.2262468560063465E-5", "-3.5e+2", "1E-05"]))
def test_exponent_form_round_trips_and_keeps_its_style(value: float, old: str) -> None:
    text = format_like(old, value, False)
    assert float(text) == value
    letter = "E" if "E" in old else "e"
    mantissa, exponent = text.split(letter)
    old_frac = old.split(letter)[0].partition(".")[2]
    assert len(mantissa.partition(".")[2]) >= len(old_frac)
    assert value == 0 or 1 <= abs(float(mantissa)) < 10


@given(value=finite, old=st.sampled_from(["300", "0", "-2", "+7"]))
def test_integer_slots_stay_integers(value: float, old: str) -> None:
    text = format_like(old, value, True)
    assert re.fullmatch(r"[-+]?\d+", text)
    assert int(text) == round(value)


# ---------------------------------------------------------------- splice
def test_splice_without_edits_returns_the_text() -> None:
    text = "movel(p, a=1.2)\r\n\tsleep(.5)"
    assert splice(text, []) is text


def test_splice_applies_edits_in_any_order() -> None:
    text = "a=1 b=22 c=333"
    edits = [Edit(Span(11, 14), "3"), Edit(Span(2, 3), "10"), Edit(Span(6, 8), "")]
    assert splice(text, edits) == "a=10 b= c=3"
    assert splice(text, list(reversed(edits))) == "a=10 b= c=3"


def test_splice_inserts_with_empty_spans() -> None:
    assert splice("ab", [Edit(Span(1, 1), "X"), Edit(Span(1, 2), "Y")]) == "aXY"


@pytest.mark.parametrize("a, b", [((0, 3), (2, 4)), ((1, 1), (1, 1)), ((0, 4), (1, 2))])
def test_splice_refuses_overlapping_edits(a: tuple[int, int], b: tuple[int, int]) -> None:
    with pytest.raises(EditConflictError, match="edits overlap: 1:"):
        splice("abcdef", [Edit(Span(*a), "x"), Edit(Span(*b), "y")])


def test_splice_refuses_edits_past_the_end() -> None:
    with pytest.raises(EditConflictError, match="beyond the end"):
        splice("abc", [Edit(Span(2, 9), "x")])


# ---------------------------------------------------------------- emit
def _numbers(text: str) -> list[ir.Number]:
    """Number nodes for every literal in ``text`` (a stand-in for a frontend in unit tests)."""
    out = []
    for m in re.finditer(r"-?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?", text):
        lit = m.group(0)
        is_int = re.fullmatch(r"-?\d+", lit) is not None
        out.append(ir.Number(Span(m.start(), m.end()), int(lit) if is_int else float(lit), lit, is_int))
    return out


def _program(text: str) -> ir.Program:
    return ir.Program(SourceText(text, "t.script"), "urscript", [])


def _param(name: str, literals: list[ir.Number], kind: str = "scalar", free: bool = True):
    value = [n.value for n in literals] if len(literals) > 1 else literals[0].value
    return SimpleNamespace(name=name, kind=kind, value=value, literals=literals,
                           span=literals[0].span, unit=None, free=free, reason="test",
                           bounds=None, uses=[])


TEXT = "global W_p=p[.2085, -.4817, .3312, 0, 3.1416, 0]\r\nservoj(q, 0, 0, 0.002, 0.2, 300)\r\n"


def test_emit_without_new_values_is_byte_identical() -> None:
    nums = _numbers(TEXT)
    params = [_param("W_p", nums[:6], "pose"), _param("gain", [nums[-1]], "int")]
    assert emit(_program(TEXT), {}, params) == TEXT
    assert emit(_program(TEXT), {"W_p": [n.value for n in nums[:6]], "gain": 300}, params) == TEXT


def test_emit_edits_only_the_changed_literals() -> None:
    nums = _numbers(TEXT)
    params = [_param("W_p", nums[:6], "pose"), _param("gain", [nums[-1]], "int")]
    new = {"W_p": [0.2101, -0.479, 0.3312, 0.0, 3.1416, 0.05], "gain": 251.7}
    out = emit(_program(TEXT), new, params)
    assert out == ("global W_p=p[.2101, -.4790, .3312, 0, 3.1416, 0.05]\r\n"
                   "servoj(q, 0, 0, 0.002, 0.2, 252)\r\n")
    edited = [e.span for e in value_edits(params, new)]
    assert edited == [nums[0].span, nums[1].span, nums[5].span, nums[-1].span]


def test_emit_rejects_bad_new_values() -> None:
    nums = _numbers(TEXT)
    params = [_param("W_p", nums[:6], "pose"), _param("t", [nums[9]], free=False)]
    with pytest.raises(ConfigError, match="unknown parameter 'X'") as err:
        emit(_program(TEXT), {"X": 1.0}, params)
    assert "known parameters: W_p, t" in err.value.render()
    with pytest.raises(ConfigError, match="has 6 number"):
        emit(_program(TEXT), {"W_p": [1.0, 2.0]}, params)
    with pytest.raises(ConfigError, match="is fixed"):
        emit(_program(TEXT), {"t": 0.5}, params)
    with pytest.raises(ConfigError, match="not finite"):
        emit(_program(TEXT), {"W_p": [float("nan")] * 6}, params)
    with pytest.raises(ConfigError, match="not a number"):
        emit(_program(TEXT), {"W_p": ["x"] * 6}, params)


# ---------------------------------------------------------------- generated blocks
def test_replace_block_appends_then_replaces() -> None:
    text = "def main():\n  movej(q)\nend"
    once = replace_block(text, "via", "movej(q1)\nmovej(q2)")
    assert once == (text + "\n" + begin_marker("via") + "\nmovej(q1)\nmovej(q2)\n"
                    + end_marker("via") + "\n")
    twice = replace_block(once, "via", "movej(q3)")
    assert twice.count(begin_marker("via")) == 1
    assert "movej(q3)" in twice and "movej(q1)" not in twice
    assert replace_block(twice, "via", "movej(q3)") == twice


def test_replace_block_keeps_crlf_and_indentation() -> None:
    text = "def main():\r\n\tmovej(q)\r\n\tmovel(x)\r\nend\r\n"
    at = text.index("movel")
    once = replace_block(text, "via:1", "movej(a)\n\nmovej(b)", before=at)
    assert once == ("def main():\r\n\tmovej(q)\r\n"
                    f"\t{begin_marker('via:1')}\r\n\tmovej(a)\r\n\r\n\tmovej(b)\r\n\t{end_marker('via:1')}\r\n"
                    "\tmovel(x)\r\nend\r\n")
    again = replace_block(once, "via:1", "movej(c)", before=at)
    assert again == ("def main():\r\n\tmovej(q)\r\n"
                     f"\t{begin_marker('via:1')}\r\n\tmovej(c)\r\n\t{end_marker('via:1')}\r\n"
                     "\tmovel(x)\r\nend\r\n")
    assert "\n" not in again.replace("\r\n", "")


def test_replace_block_leaves_other_blocks_alone() -> None:
    text = replace_block(replace_block("x\n", "a", "A"), "b", "B")
    changed = replace_block(text, "a", "AA")
    assert changed == text.replace("\nA\n", "\nAA\n")


def test_replace_block_reports_broken_markers() -> None:
    unclosed = "x\n" + begin_marker("via") + "\nmovej(q)\n"
    with pytest.raises(SpidpError, match="not closed") as err:
        replace_block(unclosed, "via", "y")
    assert err.value.render().startswith("<string>:2:1: error:")
    with pytest.raises(SpidpError, match="without its begin"):
        replace_block("x\n" + end_marker("via") + "\n", "via", "y")
    doubled = replace_block("x\n", "via", "y") + replace_block("", "via", "z")
    with pytest.raises(SpidpError, match="more than once"):
        replace_block(doubled, "via", "y")
    with pytest.raises(ValueError, match="bad block marker"):
        replace_block("x", "two words", "y")


def test_committed_outputs_get_the_umask_mode(tmp_path) -> None:
    import os
    from spidp.app.outputs import commit

    umask = os.umask(0o022)
    try:
        commit({tmp_path / "new.script": b"sleep(1)\n"})
    finally:
        os.umask(umask)
    assert (tmp_path / "new.script").stat().st_mode & 0o777 == 0o644
