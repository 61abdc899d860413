"""What each known call's arguments mean: the signature table of URScript built-ins and skills.

The parameter finder needs to know, for every argument of a call, which slot it fills, what
kind of value that slot takes, its unit, and whether the optimizer may change it. That knowledge
lives here, in one registry that plugins can extend with their own skills.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Collection

from spidp.lang import ir
from spidp.lang.diagnostics import SpidpError
from spidp.lang.source import SourceText
from spidp.params.defaults import MOVEJ_A, MOVEJ_V

SLOT_KINDS = frozenset({"pose", "joints", "pose_or_joints", "scalar", "vector6", "vector3",
                        "vector", "int", "bool", "string", "selection"})


class _Required:
    """Marker for a slot that has no default: the call must give it."""

    def __repr__(self) -> str:
        return "REQUIRED"


REQUIRED = _Required()


class CallSignatureError(SpidpError):
    """A call to a known function does not match its signature (unknown keyword, too many
    positional arguments, a slot given twice, a required slot missing)."""


@dataclass(frozen=True)
class Slot:
    """One formal argument of a known call."""

    name: str
    kind: str
    unit: str | None = None
    default: object = REQUIRED
    optimizable: bool = False
    doc: str = ""
    neutral: bool = False  # an operand of a computed value: using a parameter here does not fix it
    aliases: tuple[str, ...] = ()  # other keywords accepted for this slot
    bounds: tuple | None = None  # default bounds of a free parameter here: (lo, hi) or ("rel", delta)

    def __post_init__(self) -> None:
        if self.kind not in SLOT_KINDS:
            raise ValueError(f"slot {self.name}: unknown kind {self.kind!r}")

    @property
    def required(self) -> bool:
        return self.default is REQUIRED


@dataclass(frozen=True)
class Signature:
    """A known callable: its name and ordered slots."""

    name: str
    slots: tuple[Slot, ...]
    doc: str = ""
    motion: bool = False  # the call moves the robot through free space (it can be planned and is checked)

    def slot(self, name: str) -> Slot | None:
        for s in self.slots:
            if s.name == name or name in s.aliases:
                return s
        return None


class SignatureTable:
    """A registry of signatures by call name; plugins add theirs with ``register``."""

    def __init__(self, signatures: tuple[Signature, ...] | list[Signature] = ()) -> None:
        self._by_name: dict[str, Signature] = {}
        for sig in signatures:
            self.register(sig)

    def register(self, signature: Signature, *, replace: bool = False) -> None:
        """Add a signature; registering a name twice is refused unless ``replace`` is set,
        so two plugins cannot silently fight over one skill."""
        if signature.name in self._by_name and not replace:
            raise ValueError(f"signature {signature.name!r} is already registered")
        self._by_name[signature.name] = signature

    def lookup(self, name: str) -> Signature | None:
        return self._by_name.get(name)

    def names(self) -> list[str]:
        return sorted(self._by_name)

    def copy(self) -> "SignatureTable":
        return SignatureTable(list(self._by_name.values()))


# ---------------------------------------------------------------- slot helpers
ACCEL_BOUNDS = (0.05, 3.0)           # rad/s^2 or m/s^2
JOINT_SPEED_BOUNDS = (0.01, 3.14)    # rad/s of the leading joint
TOOL_SPEED_BOUNDS = (0.005, 1.0)     # m/s
BLEND_BOUNDS = (0.0, 0.05)           # m


def _accel(default: object, unit: str = "m/s^2", bounds: tuple | None = None) -> Slot:
    return Slot("a", "scalar", unit, default, True, "acceleration", bounds=bounds)


def _speed(default: object, unit: str = "m/s", bounds: tuple | None = None) -> Slot:
    return Slot("v", "scalar", unit, default, True, "speed", bounds=bounds)


def _time(default: object = 0, bounds: tuple | None = None) -> Slot:
    return Slot("t", "scalar", "s", default, True, "duration", bounds=bounds)


def _blend(default: object = 0, bounds: tuple | None = None) -> Slot:
    return Slot("r", "scalar", "m", default, True, "blend radius", bounds=bounds)


def _pin(name: str = "n") -> Slot:
    return Slot(name, "int", None, REQUIRED, False, "pin number")


def _operand(name: str) -> Slot:
    return Slot(name, "pose", None, REQUIRED, False, "operand of a computed pose", neutral=True)


def _sig(name: str, *slots: Slot, doc: str = "", motion: bool = False) -> Signature:
    return Signature(name, tuple(slots), doc, motion)


# ---------------------------------------------------------------- URScript built-ins
URSCRIPT_SIGNATURES: tuple[Signature, ...] = (
    # motion
    _sig("movej", Slot("q", "pose_or_joints", None, REQUIRED, True, "joint target (a pose is solved by IK)"),
         _accel(MOVEJ_A, "rad/s^2", ACCEL_BOUNDS), _speed(MOVEJ_V, "rad/s", JOINT_SPEED_BOUNDS), _time(0, (0.0, 10.0)),
         _blend(0, BLEND_BOUNDS), doc="move in joint space", motion=True),
    _sig("movel", Slot("pose", "pose_or_joints", None, REQUIRED, True, "tool target"),
         _accel(1.2, bounds=ACCEL_BOUNDS), _speed(0.25, bounds=TOOL_SPEED_BOUNDS), _time(0, (0.0, 10.0)),
         _blend(0, BLEND_BOUNDS), doc="move linearly in tool space", motion=True),
    _sig("movep", Slot("pose", "pose", None, REQUIRED, True, "tool target"),
         _accel(1.2, bounds=ACCEL_BOUNDS), _speed(0.25, bounds=TOOL_SPEED_BOUNDS), _blend(0, BLEND_BOUNDS),
         doc="process move: constant tool speed with blends", motion=True),
    _sig("movec", Slot("pose_via", "pose_or_joints", None, REQUIRED, True, "via point of the arc"),
         Slot("pose_to", "pose_or_joints", None, REQUIRED, True, "end point of the arc"),
         _accel(1.2), _speed(0.25), _blend(),
         Slot("mode", "int", None, 0, False, "orientation mode"), doc="circular move", motion=True),
    _sig("servoj", Slot("q", "joints", None, REQUIRED, True, "joint target"),
         Slot("a", "scalar", "rad/s^2", 0, False, "unused by the controller"),
         Slot("v", "scalar", "rad/s", 0, False, "unused by the controller"),
         _time(0.002), Slot("lookahead_time", "scalar", "s", 0.1, True, "lookahead time"),
         Slot("gain", "scalar", None, 300, True, "proportional gain"), doc="online joint servoing"),
    _sig("servoc", Slot("pose", "pose", None, REQUIRED, True, "tool target"),
         _accel(1.2), _speed(0.25), _blend(), doc="online Cartesian servoing"),
    _sig("speedl", Slot("xd", "vector6", "m/s", REQUIRED, True, "tool speed"),
         Slot("a", "scalar", "m/s^2", REQUIRED, True, "tool acceleration"),
         Slot("t", "scalar", "s", None, True, "time before returning"),
         Slot("aRot", "scalar", "rad/s^2", None, True, "rotational acceleration (default: a)"),
         doc="accelerate to a tool speed"),
    _sig("speedj", Slot("qd", "vector6", "rad/s", REQUIRED, True, "joint speeds"),
         Slot("a", "scalar", "rad/s^2", REQUIRED, True, "joint acceleration"),
         Slot("t", "scalar", "s", None, True, "time before returning"), doc="accelerate to joint speeds"),
    _sig("stopl", Slot("a", "scalar", "m/s^2", REQUIRED, True, "tool deceleration"),
         Slot("aRot", "scalar", "rad/s^2", None, True, "rotational deceleration (default: a)"),
         doc="decelerate tool speed to zero"),
    _sig("stopj", Slot("a", "scalar", "rad/s^2", REQUIRED, True, "joint deceleration"),
         doc="decelerate joint speeds to zero"),
    # force
    _sig("force_mode", Slot("task_frame", "pose", None, REQUIRED, False, "force frame"),
         Slot("selection_vector", "selection", None, REQUIRED, False, "compliant axes"),
         Slot("wrench", "vector6", "N", REQUIRED, True, "target wrench (N, Nm)"),
         Slot("type", "int", None, REQUIRED, False, "force mode type"),
         Slot("limits", "vector6", None, REQUIRED, True, "speed or deviation limits (m/s, rad/s or m)"),
         doc="enter force mode"),
    _sig("force_mode_set_damping", Slot("damping", "scalar", None, REQUIRED, True, "damping 0..1"),
         doc="force mode damping"),
    _sig("force_mode_set_gain_scaling", Slot("scaling", "scalar", None, REQUIRED, True, "gain scaling 0..2"),
         doc="force mode gain scaling"),
    _sig("tool_contact", Slot("direction", "vector6", None, REQUIRED, False, "contact direction"),
         doc="detect tool contact"),
    _sig("zero_ftsensor", doc="zero the force/torque sensor"),
    # IO
    _sig("set_digital_out", _pin(), Slot("b", "bool", None, REQUIRED, False, "IO value")),
    _sig("set_standard_digital_out", _pin(), Slot("b", "bool", None, REQUIRED, False, "IO value")),
    _sig("set_tool_digital_out", _pin(), Slot("b", "bool", None, REQUIRED, False, "IO value")),
    _sig("set_configurable_digital_out", _pin(), Slot("b", "bool", None, REQUIRED, False, "IO value")),
    _sig("set_analog_out", _pin(), Slot("f", "scalar", None, REQUIRED, False, "IO value")),
    _sig("set_standard_analog_out", _pin(), Slot("f", "scalar", None, REQUIRED, False, "IO value")),
    # flow and setup
    _sig("sleep", Slot("t", "scalar", "s", REQUIRED, True, "waiting time", bounds=("rel", 0.0)), doc="wait"),
    _sig("textmsg", Slot("s1", "string", None, REQUIRED, False, "message"),
         Slot("s2", "string", None, "", False, "message suffix")),
    _sig("popup", Slot("s", "string", None, REQUIRED, False, "message"),
         Slot("title", "string", None, "Popup", False, "title"),
         Slot("warning", "bool", None, False, False, "popup style"),
         Slot("error", "bool", None, False, False, "popup style"),
         Slot("blocking", "bool", None, False, False, "popup behaviour")),
    _sig("set_tcp", Slot("pose", "pose", None, REQUIRED, False, "tool centre point (setup)")),
    _sig("set_payload", Slot("m", "scalar", "kg", REQUIRED, False, "payload mass (setup)"),
         Slot("cog", "vector3", "m", None, False, "centre of gravity (setup)")),
    _sig("set_gravity", Slot("d", "vector3", "m/s^2", REQUIRED, False, "gravity direction (setup)")),
    # kinematics
    _sig("get_inverse_kin", Slot("x", "pose", None, REQUIRED, True, "pose to solve for"),
         Slot("qnear", "joints", "rad", None, False, "IK seed"),
         Slot("maxPositionError", "scalar", "m", 1e-10, False, "IK tolerance"),
         Slot("maxOrientationError", "scalar", "rad", 1e-10, False, "IK tolerance"),
         Slot("tcp", "pose", None, None, False, "tool centre point (default: active TCP)"),
         doc="inverse kinematics"),
    _sig("pose_trans", _operand("p_from"), _operand("p_from_to")),
    _sig("pose_add", _operand("p_1"), _operand("p_2")),
)


# ---------------------------------------------------------------- skill pseudocode
def _motion_skill(name: str, doc: str, target: object = REQUIRED, joint_space: bool = False) -> Signature:
    """The MoveArm family. MoveArm moves in joint space: its ``v``/``a`` are the leading joint's
    speed and acceleration (rad/s, rad/s^2, movej's defaults); the others move the tool (m/s)."""
    v, a = ((MOVEJ_V, "rad/s"), (MOVEJ_A, "rad/s^2")) if joint_space else ((0.25, "m/s"), (1.2, "m/s^2"))
    v_bounds = JOINT_SPEED_BOUNDS if joint_space else TOOL_SPEED_BOUNDS
    return _sig(name, Slot("target", "pose_or_joints", None, target, True, "target"),
                Slot("v", "scalar", v[1], v[0], True, "speed", aliases=("speed",), bounds=v_bounds),
                Slot("a", "scalar", a[1], a[0], True, "acceleration", bounds=ACCEL_BOUNDS),
                Slot("planned", "bool", None, False, False, "plan a collision-free motion"),
                Slot("offset", "scalar", "m", 0.0, True,
                     "stop this far back from the target along the tool z axis", bounds=("rel", 0.0)),
                Slot("blend", "scalar", "m", 0.0, True, "blend radius (as URScript r)", bounds=BLEND_BOUNDS),
                Slot("demonstration", "vector", None, None, False,
                     "demonstration for the planner: a CSV file of TCP poses, or joint configurations"),
                Slot("waypoints", "int", None, None, False, "number of planner waypoints"), doc=doc, motion=True)


SKILL_SIGNATURES: tuple[Signature, ...] = (
    _motion_skill("MoveArm", "move to a target in joint space", joint_space=True),
    _motion_skill("Approach", "move towards an object"),
    _motion_skill("Transfer", "carry an object"),
    _motion_skill("Depart", "move away: to the target, or without one back by offset along the tool z axis", target=None),
    _sig("SpiralSearch",
         Slot("spiral_extents", "vector", "m", REQUIRED, True, "extent of the search spiral", bounds=(0.001, 0.02)),
         Slot("contact_force", "scalar", "N", REQUIRED, True, "pressing force", bounds=(1.0, 60.0)),
         Slot("pitch", "scalar", "m", 0.001, True, "distance between spiral turns", bounds=(0.0002, 0.005)),
         Slot("speed", "scalar", "m/s", 0.01, True, "search speed", bounds=(0.001, 0.05)),
         doc="force-controlled hole search"),
    _sig("Insert", Slot("depth", "scalar", "m", REQUIRED, True, "insertion depth", bounds=("rel", 0.0)),
         Slot("pushing_force", "scalar", "N", REQUIRED, True, "pushing force", bounds=(1.0, 80.0)),
         Slot("speed", "scalar", "m/s", 0.01, True, "insertion speed", bounds=(0.001, 0.05)),
         doc="force-controlled insertion"),
    _sig("Grasp", Slot("width", "scalar", "m", REQUIRED, True, "gripper opening", bounds=("rel", 0.0)),
         Slot("force", "scalar", "N", 20.0, True, "gripping force", bounds=(5.0, 100.0)), doc="close the gripper"),
    _sig("Release", Slot("width", "scalar", "m", None, True, "opening width (default: fully open)"),
         doc="open the gripper"),
    _sig("Place", Slot("target", "pose", None, REQUIRED, True, "placing pose"),
         Slot("force", "scalar", "N", 10.0, True, "contact force", bounds=(0.5, 40.0)),
         Slot("speed", "scalar", "m/s", 0.05, True, "placing speed", bounds=(0.005, 0.1)), doc="put an object down"),
)


def default_table() -> SignatureTable:
    """A fresh table with every built-in signature; each caller may extend its own copy."""
    return SignatureTable(URSCRIPT_SIGNATURES + SKILL_SIGNATURES)


#: the skill pseudocode's own skills (Place, Grasp, MoveArm, ...)
SKILL_NAMES: frozenset[str] = frozenset(s.name for s in SKILL_SIGNATURES)


def foreign_skills(program: ir.Program) -> frozenset[str]:
    """The skill pseudocode's skills that ``program``'s language does not know: in URScript all
    of them (only ``[skills.map]`` makes a URScript function a skill), none in the others. The
    one home of that rule: the signature table (``program_names``) and the executor ask it."""
    return SKILL_NAMES if program.language == "urscript" else frozenset()


def program_names(program: ir.Program) -> set[str]:
    """Names no skill of that name may take in ``program``: the functions it defines (they
    shadow a skill, as in any language) and the skills its language does not know
    (``foreign_skills``)."""
    return {n.name for n in program.walk() if isinstance(n, ir.FuncDef)} | foreign_skills(program)


def program_table(program: ir.Program, table: SignatureTable | None = None,
                  mapped: Collection[str] = ()) -> SignatureTable:
    """``table`` (default: the built-in one) as ``program`` sees it: without the names that are
    the program's own (``program_names``), unless ``[skills.map]`` maps them (``mapped``). A call
    of a hidden name is the program's function, or an unknown one, never that skill."""
    table = table if table is not None else default_table()
    hidden = program_names(program) - set(mapped)
    return SignatureTable([table.lookup(n) for n in table.names() if n not in hidden])


def bind(signature: Signature, call: ir.Call, source: SourceText | None = None) -> dict[str, ir.Argument]:
    """Map each argument of ``call`` to its slot, so ``movel(p, 1.2, 0.25)`` and
    ``movel(p, v=0.25, a=1.2)`` give the same dict. Slots left at their default are absent."""
    bound: dict[str, ir.Argument] = {}
    positional = 0
    for arg in call.args:
        if arg.keyword is None:
            if positional >= len(signature.slots):
                raise CallSignatureError(
                    f"{signature.name}() takes at most {len(signature.slots)} positional "
                    f"argument{'s' if len(signature.slots) != 1 else ''}, got more",
                    source=source, span=arg.span, notes=[_signature_note(signature)])
            slot = signature.slots[positional]
            positional += 1
        else:
            found = signature.slot(arg.keyword)
            if found is None:
                raise CallSignatureError(
                    f"{signature.name}() has no argument {arg.keyword!r}",
                    source=source, span=arg.keyword_span or arg.span, notes=[_signature_note(signature)])
            slot = found
        if slot.name in bound:
            raise CallSignatureError(
                f"{signature.name}() got argument {slot.name!r} twice",
                source=source, span=arg.span, notes=[_signature_note(signature)])
        bound[slot.name] = arg
    missing = [s.name for s in signature.slots if s.required and s.name not in bound]
    if missing:
        raise CallSignatureError(
            f"{signature.name}() is missing argument{'s' if len(missing) > 1 else ''} "
            + ", ".join(repr(m) for m in missing),
            source=source, span=call.span, notes=[_signature_note(signature)])
    return bound


def _signature_note(signature: Signature) -> str:
    parts = [s.name if s.required else f"{s.name}={s.default!r}" for s in signature.slots]
    return f"signature: {signature.name}({', '.join(parts)})"
