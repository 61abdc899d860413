"""The signature table, bind() and the parameter finder, on programs parsed by the real frontends."""
import pytest

from spidp.lang import ir
from spidp.lang.diagnostics import SpidpError
from spidp.frontends import skillcode, urscript
from spidp.params.find import find_parameters, scan_parameters
from spidp.params.signatures import CallSignatureError, Signature, Slot, bind, default_table

POLYSCOPE = """def prog():
  global Waypoint_1_p=p[.2085, -.4817, .3, 0, 3.14, 0]
  global Waypoint_1_q=[0, -1.57, 1.57, -1.57, -1.57, 0]
  global Waypoint_2_p=p[.2085, -.4817, .2, 0, 3.14, 0]
  movej(get_inverse_kin(Waypoint_1_p, qnear=Waypoint_1_q), a=1.4, v=1.05)
  movel(Waypoint_2_p, a=1.2, v=0.25)
  movel(Waypoint_1_p, 1.2, 0.5)
  set_digital_out(2, True)
  sleep(0.5)
  x = pose_trans(Waypoint_1_p, p[0, 0, 0.1, 0, 0, 0])
  movel(x)
  n = 1
  n = 2
  sleep(n)
end
"""


def by_name(params):
    return {p.name: p for p in params}


def only_call(text, name):
    return next(c for c in urscript.parse(text, "t.script").calls() if c.name == name)


def test_bind_positional_and_keyword_forms_are_the_same_slots():
    sig = default_table().lookup("movel")
    a = bind(sig, only_call("movel(p[0,0,0,0,0,0], 1.2, 0.25)\n", "movel"))
    b = bind(sig, only_call("movel(p[0,0,0,0,0,0], v=0.25, a=1.2)\n", "movel"))
    assert set(a) == set(b) == {"pose", "a", "v"}
    assert a["v"].value.value == b["v"].value.value == 0.25


@pytest.mark.parametrize("text, message", [
    ("movel(p[0,0,0,0,0,0], speed=1)\n", "movel() has no argument 'speed'"),
    ("movel(p[0,0,0,0,0,0], 1, 2, 3, 4, 5)\n", "takes at most 5 positional"),
    ("movel(p[0,0,0,0,0,0], 1.2, a=1.0)\n", "got argument 'a' twice"),
    ("movel(a=1.0)\n", "missing argument 'pose'"),
])
def test_bind_errors_point_at_the_argument(text, message):
    call = only_call(text, "movel")
    with pytest.raises(CallSignatureError) as info:
        bind(default_table().lookup("movel"), call, urscript.parse(text, "t.script").source)
    rendered = str(info.value)
    assert rendered.startswith("t.script:1:") and ": error: " in rendered and message in rendered
    assert "signature: movel(pose, a=1.2" in rendered


def test_table_is_extensible_and_refuses_silent_replacement():
    table = default_table()
    assert table.lookup("Screw") is None
    table.register(Signature("Screw", (Slot("torque", "scalar", "Nm", 2.0, True),)))
    assert table.lookup("Screw").slot("torque").unit == "Nm"
    with pytest.raises(ValueError):
        table.register(Signature("movel", ()))
    assert default_table().lookup("Screw") is None


def test_waypoint_global_shared_by_two_moves_is_one_parameter():
    prog = urscript.parse(POLYSCOPE, "t.script")
    params = by_name(find_parameters(prog))
    wp = params["Waypoint_1_p"]
    calls = list(prog.calls())
    assert wp.kind == "pose" and wp.value == [0.2085, -0.4817, 0.3, 0, 3.14, 0]
    assert [calls[i].name for i, _ in wp.uses] == ["movej", "movel", "pose_trans"]
    assert [s for _, s in wp.uses] == ["q", "pose", "p_from"]
    assert len(wp.literals) == 6 and prog.source.snippet(wp.span).startswith("p[.2085")
    assert [prog.source.snippet(n.span) for n in wp.literals][:2] == [".2085", "-.4817"]
    assert wp.optimizable and not wp.free and wp.reason == "not marked free"


def test_inline_literals_are_named_by_call_order_and_slot():
    params = by_name(find_parameters(urscript.parse(POLYSCOPE, "t.script")))
    assert params["movel[2].v"].value == 0.5 and params["movel[2].v"].unit == "m/s"
    assert params["movel[1].v"].value == 0.25
    assert params["movej[1].a"].unit == "rad/s^2"
    assert params["sleep[1].t"].value == 0.5 and params["sleep[1].t"].optimizable


def test_get_inverse_kin_resolves_to_its_pose_and_reports_the_seed():
    prog = urscript.parse(POLYSCOPE, "t.script")
    params = by_name(find_parameters(prog))
    seed = params["Waypoint_1_q"]
    assert seed.kind == "joints" and not seed.optimizable and seed.reason == "IK seed of Waypoint_1_p"
    assert params["Waypoint_1_p"].uses[0] == (0, "q")
    assert "get_inverse_kin[1].x" not in params


def test_ik_through_a_variable_and_a_seed_that_is_also_a_target():
    text = ("q1 = [0, -1.57, 1.57, -1.57, -1.57, 0]\nX = p[.1, .2, .3, 0, 3.14, 0]\n"
            "target = get_inverse_kin(X, qnear=q1)\nmovej(target)\nmovej(q1)\n")
    params = by_name(find_parameters(urscript.parse(text, "t.script")))
    assert params["X"].uses == [(1, "q")]
    assert params["q1"].optimizable and params["q1"].reason == "not marked free"


def test_computed_multiply_assigned_and_pin_values_are_fixed_with_reasons():
    params = by_name(find_parameters(urscript.parse(POLYSCOPE, "t.script")))
    assert params["x"].reason == "computed by an expression: pose_trans(Waypoint_1_p, p[0, 0, 0.1, 0, 0, 0])"
    assert params["x"].value is None and params["x"].literals == []
    assert params["n"].reason == "assigned 2 times (lines 12, 13)"
    assert params["set_digital_out[1].n"].reason == "slot is not optimizable (pin number)"
    assert params["set_digital_out[1].b"].kind == "bool"
    assert params["pose_trans[1].p_from_to"].reason == "only used as an operand of a computed pose"
    assert not any(p.optimizable for p in params.values() if p.reason != "not marked free")


def test_unknown_calls_and_function_parameters_are_not_sources():
    text = "def go(t):\n  movel(t, v=0.1)\nend\nmy_skill(p[0,0,0,0,0,0], 3)\ngo(p[.1,.2,.3,0,0,0])\n"
    params = by_name(find_parameters(urscript.parse(text, "t.script")))
    assert set(params) == {"movel[1].v"}


def test_a_bad_call_of_a_known_function_is_a_spidp_error():
    with pytest.raises(SpidpError) as info:
        find_parameters(urscript.parse("sleep(1, 2)\n", "t.script"))
    assert str(info.value).startswith("t.script:1:10: error: sleep() takes at most 1 positional argument")


def test_pseudocode_skills():
    text = ("approach_pose = pose(0.40, -0.20, 0.10, 0.0, 3.1416, 0.0)\nspiral_extents = [0.006, 0.006]\n"
            "contact_force = 12.5\nMoveArm(approach_pose)\n"
            "SpiralSearch(spiral_extents, contact_force, pitch=0.001, speed=0.01)\n")
    params = by_name(find_parameters(skillcode.parse(text, "t.spi")))
    assert params["approach_pose"].kind == "pose" and params["approach_pose"].uses == [(0, "target")]
    assert params["spiral_extents"].kind == "vector" and params["spiral_extents"].value == [0.006, 0.006]
    assert params["contact_force"].unit == "N"
    assert params["SpiralSearch[1].pitch"].value == 0.001


def test_parameters_are_in_source_order_and_spans_hold_the_literal_text():
    prog = urscript.parse(POLYSCOPE, "t.script")
    params = scan_parameters(prog)
    starts = [p.span.start for p in params]
    assert starts == sorted(starts)
    for p in params:
        for n in p.literals:
            assert isinstance(n, ir.Number) and prog.source.snippet(n.span) == n.text


def test_a_long_program_is_scanned_in_one_pass():
    lines = [f"global W{i}_p=p[.{i:04d}, -.4817, .3, 0, 3.14, 0]\nmovel(W{i}_p, a=1.2, v=0.25)\n"
             for i in range(1500)]
    params = find_parameters(urscript.parse("".join(lines), "long.script"))
    assert len(params) == 4500 and params[-1].name == "movel[1500].v"
