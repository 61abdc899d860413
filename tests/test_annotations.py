"""``# spidp:`` annotations: syntax, free/fixed, bounds and their errors."""
import pytest

from spidp.params.annotations import KNOWN_VERBS, Delta, parse_annotations
from spidp.lang.diagnostics import EXIT_INFEASIBLE, ConfigError, InfeasibleError
from spidp.frontends import skillcode, urscript
from spidp.params.find import find_parameters

PROGRAM = """global Waypoint_1_p=p[.2085, -.4817, .3, 0, 3.14, 0]
global Waypoint_3_p=p[.3, -.4, .3, 0, 3.14, 0]
{notes}
movel(Waypoint_1_p, a=1.2, v=0.25)
movel(Waypoint_1_p, a=1.2, v=0.5)
movel(Waypoint_3_p)
"""


def params_with(notes: str, newline: str = "\n"):
    text = PROGRAM.format(notes=notes).replace("\n", newline)
    return {p.name: p for p in find_parameters(urscript.parse(text, "prog.script"))}


def test_free_with_symmetric_delta_and_absolute_scalar_bounds():
    params = params_with("# spidp: free Waypoint_1_p bounds=±[0.02, 0.02, 0.01, 0, 0, 0]\n"
                         "# spidp: free movel[2].v bounds=[0.05, 1.0]")
    wp = params["Waypoint_1_p"]
    assert wp.free and wp.reason == "annotation at line 3"
    assert wp.bounds[0] == pytest.approx([0.1885, -0.5017, 0.29, 0, 3.14, 0])
    assert wp.bounds[1] == pytest.approx([0.2285, -0.4617, 0.31, 0, 3.14, 0])
    assert params["movel[2].v"].bounds == ([0.05], [1.0])
    assert not params["movel[1].v"].free


def test_spaces_crlf_plus_minus_and_trailing_comments():
    params = params_with("#spidp :  free   Waypoint_1_p   bounds = +- [ 0.02 ,0.02, .01, 0, 0, 0 ]  # why\n"
                         "# spidp: free movel[1].v bounds=[[0.1], [0.4]]", newline="\r\n")
    assert params["Waypoint_1_p"].bounds[1][2] == pytest.approx(0.31)
    assert params["movel[1].v"].bounds == ([0.1], [0.4])


def test_vector_bounds_scalar_delta_broadcast_and_fixed():
    params = params_with("# spidp: free Waypoint_1_p bounds=[[0, -1, 0, 0, 3, 0], [1, 0, 1, 0, 4, 0]]\n"
                         "# spidp: free movel[1].a bounds=±0.2\n# spidp: fixed Waypoint_3_p")
    assert params["Waypoint_1_p"].bounds == ([0, -1, 0, 0, 3, 0], [1, 0, 1, 0, 4, 0])
    assert params["movel[1].a"].bounds == (pytest.approx([1.0]), pytest.approx([1.4]))
    assert params["Waypoint_3_p"].reason == "fixed by annotation at line 5" and not params["Waypoint_3_p"].free


def test_free_without_bounds_is_unbounded():
    params = params_with("# spidp: free movel[1].v")
    assert params["movel[1].v"].free and params["movel[1].v"].bounds is None


def test_parse_annotations_keeps_verb_target_options_and_spans():
    prog = urscript.parse("# spidp: plan movej[3] planner=dgpmp2 steps=[1, 2]\nmovej([0,0,0,0,0,0])\n", "p.script")
    verbs = dict(KNOWN_VERBS, plan=frozenset({"planner", "steps"}))
    (note,) = parse_annotations(prog, verbs)
    assert (note.verb, note.target, note.options) == ("plan", "movej[3]", {"planner": "dgpmp2", "steps": [1.0, 2.0]})
    assert prog.source.snippet(note.target_span) == "movej[3]"
    assert prog.source.snippet(note.option_spans["steps"]) == "[1, 2]"
    assert parse_annotations(urscript.parse("# spidp: free a bounds=±1\n", "p"))[0].options["bounds"] == Delta(1.0)


def test_unknown_name_points_at_the_comment_and_suggests():
    with pytest.raises(ConfigError) as info:
        params_with("# spidp: free Waypoint_l_p bounds=±[0.02, 0.02, 0.01, 0, 0, 0]")
    text = str(info.value)
    assert text.startswith("prog.script:3:15: error: no parameter named 'Waypoint_l_p'")
    assert "note: did you mean: " in text and "Waypoint_1_p" in text.splitlines()[-1]


@pytest.mark.parametrize("note, message, expected", [
    ("# spidp: frees Waypoint_1_p", "unknown spidp annotation verb 'frees'", "one of: fixed, free"),
    ("# spidp: free", "got end of comment", "a parameter name"),
    ("# spidp: free Waypoint_1_p bounds", "got end of comment", "'=' after bounds"),
    ("# spidp: free Waypoint_1_p bounds=[0.1, 0.2", "got end of comment", "',' or ']'"),
    ("# spidp: free Waypoint_1_p width=3", "'free' has no option 'width'", "bounds"),
    ("# spidp: free movel[1].v bounds=0.3", "malformed bounds", "±DELTA"),
    ("# spidp: free movel[1].v bounds=±x", "± must be followed by numbers", "±NUMBER"),
    ("# spidp: free movel[1].v bounds=[0.1; 0.2]", "unexpected character ';'", "`# spidp: <verb>"),
])
def test_malformed_annotations(note, message, expected):
    with pytest.raises(ConfigError) as info:
        params_with(note)
    text = str(info.value)
    assert text.startswith("prog.script:3:") and message in text and f"note: expected {expected}" in text


def test_bounds_excluding_the_initial_value_are_infeasible():
    with pytest.raises(InfeasibleError) as info:
        params_with("# spidp: free movel[1].v bounds=[0.3, 1.0]")
    assert info.value.exit_code == EXIT_INFEASIBLE
    assert "bounds of movel[1].v exclude its initial value: 0.25 is outside [0.3, 1]" in str(info.value)


def test_errors_for_fixed_only_values_lengths_and_duplicates():
    with pytest.raises(ConfigError, match=r"cannot be free: IK seed of get_inverse_kin\[1\]\.x"):
        find_parameters(urscript.parse(
            "# spidp: free Q\nQ = [0,0,0,0,0,0]\nmovej(get_inverse_kin(p[0,0,0,0,0,0], qnear=Q))\n", "p"))
    with pytest.raises(ConfigError, match="has 3 values; pose Waypoint_1_p has 6"):
        params_with("# spidp: free Waypoint_1_p bounds=±[0.02, 0.02, 0.01]")
    with pytest.raises(ConfigError, match="set twice"):
        params_with("# spidp: free movel[1].v\n# spidp: fixed movel[1].v")


def test_pseudocode_annotations():
    text = "contact_force = 12.5  # spidp: free contact_force bounds=[5, 25]\nInsert(0.02, contact_force)\n"
    (param,) = [p for p in find_parameters(skillcode.parse(text, "p.spi")) if p.free]
    assert param.name == "contact_force" and param.bounds == ([5.0], [25.0])
