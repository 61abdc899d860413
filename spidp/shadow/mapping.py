"""User functions mapped to shadow skills by the config's ``[skills.map]`` table.

An exported program often wraps a skill in a function of its own (``def spiral_search(...)``
in URScript, a vendor URCap function such as ``rq_spiral_search_new``, or gripper IO through
``set_standard_digital_out``). A mapping tells spidp which shadow skill models such a function
and how its parameters fill the skill's slots, so the literal arguments of its calls become
parameters (of the skill slots' kinds, units and optimizability) and the shadow program runs
the skill for each call::

    [skills.map.spiral_search]            # a def in the program, or an external function
    skill = "SpiralSearch"                # (then give params = ["max_radius", ...] in order)
    args = { max_radius = "spiral_extents", pitch = "pitch", step = "", depth_gain = "" }
    fixed = { contact_force = 15.0, speed = 0.01 }   # skill slots the function does not take

``args`` maps a function parameter to a skill slot (``""``: not used by the skill). A function
parameter left out of ``args`` fills the skill slot of the same name if there is one, else it is
unused. ``fixed`` gives skill slots the function does not take. Every required slot of the
skill must be mapped or fixed.

Dispatch on literal arguments: an array of tables, each case with a ``when`` table of function
parameters and the literal values that select it (the first matching case runs; a call no case
matches is an opaque step: no motion, no time)::

    [[skills.map.set_standard_digital_out]]
    skill = "Grasp"
    when = { n = 0, b = true }
    fixed = { width = 0.02 }
    [[skills.map.set_standard_digital_out]]
    skill = "Release"
    when = { n = 0, b = false }

The parameters of a mapped function come from its ``def`` in the program (in order), else from
``params = [...]``, else from the built-in signature of that name (URScript built-ins such as
``set_standard_digital_out``). Parameters named in a ``when`` table are never optimizable.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping

from spidp.lang import ir
from spidp.params.config import Config
from spidp.lang.diagnostics import ConfigError
from spidp.params.signatures import REQUIRED, Signature, Slot, default_table
from spidp.shadow.skill import Args, RobotState, ShadowSkill, SkillContext, SkillOutput, Statement, hold

CASE_KEYS = ("skill", "args", "fixed", "params", "when")
_POSE_KINDS = ("pose", "pose_or_joints")


@dataclass
class MapCase:
    """One target of a mapped function: the skill, the renaming and the fixed slot values."""

    skill_name: str
    skill: ShadowSkill
    signature: Signature                 # the target skill's signature
    rename: dict[str, str]               # function parameter -> skill slot
    fixed: dict[str, Any]                # skill slot -> config value
    when: dict[str, Any] = field(default_factory=dict)  # function parameter -> literal that selects this case


class MappedSkill(ShadowSkill):
    """The shadow skill of a mapped function: renames the arguments to the target skill's slots,
    adds the fixed values and calls the target skill (the first case whose ``when`` matches)."""

    def __init__(self, name: str, signature: Signature, cases: list[MapCase],
                 defaults: Mapping[str, Any]) -> None:
        self.names = (name,)
        self.signatures = (signature,)
        self.cases = cases
        self.defaults = dict(defaults)   # function parameter -> literal default of the def
        bounds: dict[str, tuple] = {}
        for case in cases:
            for param, slot in case.rename.items():
                spec = case.skill.default_bounds(slot)
                if spec is not None and param not in bounds:
                    bounds[param] = spec
        self.bounds = bounds
        targets = ", ".join(dict.fromkeys(c.skill_name for c in cases))
        self.doc = f"{name} mapped to {targets} by the config"

    def case_for(self, args: Args) -> MapCase | None:
        for case in self.cases:
            if all(_matches(self._value(args, p), want) for p, want in case.when.items()):
                return case
        return None

    def _value(self, args: Args, param: str) -> Any:
        return args[param] if param in args else self.defaults.get(param)

    def skill_args(self, case: MapCase, args: Args, ctx: SkillContext) -> Args:
        out: Args = {}
        for param, slot in case.rename.items():
            value = self._value(args, param)
            if param in args or value is not None:
                out[slot] = value
        for slot, value in case.fixed.items():
            out[slot] = _fixed_value(value, case.signature.slot(slot), ctx)
        return out

    def forward(self, stmt: Statement, args: Args, state: RobotState, ctx: SkillContext) -> SkillOutput:
        case = self.case_for(args)
        if case is None:
            return hold(state, ctx, 0.0)     # no case selected: an opaque step
        inner = Statement(stmt.index, case.skill_name, stmt.line, dict(stmt.options))
        return case.skill(inner, self.skill_args(case, args, ctx), state, ctx)


def mapped_skills(program: ir.Program, config: Config | None, skills: Mapping[str, ShadowSkill]
                  ) -> tuple[list[Signature], dict[str, ShadowSkill]]:
    """The signatures and wrapper skills of the functions that ``[skills.map]`` maps to skills.

    Returns one ``Signature`` per mapped function, named after it, with one slot per function
    parameter in the def's order (``ir.FuncDef.params``; else the ``params`` list; else the
    built-in signature's slots). A mapped parameter's slot takes kind, unit and optimizability
    from the target skill's slot; an unmapped one is a non-optimizable ``"scalar"`` slot (or the
    built-in slot it had); parameters named in a ``when`` table are never optimizable. A def's
    literal default becomes the slot default. Also one ``MappedSkill`` per function
    (``names=(fn,)``, ``signatures=(that signature,)``) whose forward renames the arguments to the
    target's slots, adds ``fixed`` and calls the target skill; its ``bounds`` are the target's,
    renamed.

    ``skills`` maps skill names to the registered skills (``plugins.skills()``). The caller adds
    the signatures to its table with ``table.register(sig, replace=True)`` (a mapped built-in
    replaces the built-in signature) and the wrappers to its skill dict; the shadow program must
    then treat a call of a mapped function as one statement instead of inlining its def.

    Raises ``ConfigError`` for: a malformed table or unknown key; an unknown target skill (with
    the list of skills); an unknown function parameter (in ``args`` or ``when``); an unknown
    skill slot (in ``args`` or ``fixed``); a slot both mapped and fixed; a required slot of the
    skill neither mapped nor fixed; a function that is not defined in the program, not a
    built-in, and has no ``params``; ``params`` that disagree with the def.
    """
    if config is None:
        return [], {}
    section = config.section("skills")
    table = section.get("map", {})
    if not isinstance(table, dict):
        raise ConfigError("[skills.map] must be a table of [skills.map.FUNCTION] tables", path=config.path)
    funcs: dict[str, ir.FuncDef] = {}
    for node in program.walk():
        if isinstance(node, ir.FuncDef) and node.kind in ("def", "sub"):
            funcs.setdefault(node.name, node)
    signatures, wrappers = [], {}
    for fn, entry in table.items():
        err = _Errors(fn, config)
        raw_cases = entry if isinstance(entry, list) else [entry]
        if not raw_cases or not all(isinstance(c, dict) for c in raw_cases):
            raise err("must be a table with keys " + ", ".join(CASE_KEYS) + " (or an array of such tables)")
        for case in raw_cases:
            for key in case:
                if key not in CASE_KEYS:
                    raise err(f"unknown key {key!r}", [f"expected one of: {', '.join(CASE_KEYS)}"])
        formals = _formals(fn, funcs.get(fn), raw_cases, err)
        cases = [_case(fn, c, formals, skills, err) for c in raw_cases]
        sig = _signature(fn, formals, cases, funcs.get(fn))
        defaults = {name: default for name, default, _ in formals if default is not REQUIRED}
        signatures.append(sig)
        wrappers[fn] = MappedSkill(fn, sig, cases, defaults)
    return signatures, wrappers


# ---------------------------------------------------------------- pieces
class _Errors:
    def __init__(self, fn: str, config: Config) -> None:
        self.fn, self.config = fn, config

    def __call__(self, message: str, notes: list[str] | None = None) -> ConfigError:
        return self.config.error(f"[skills.map.{self.fn}]: {message}", "skills", "map", self.fn, notes=notes)


def _formals(fn: str, func: ir.FuncDef | None, cases: list[dict], err: _Errors
             ) -> list[tuple[str, Any, Slot | None]]:
    """(name, literal default or REQUIRED, built-in slot or None) per function parameter, in order."""
    given = [c["params"] for c in cases if "params" in c]
    for names in given:
        if not isinstance(names, list) or not all(isinstance(n, str) and n for n in names):
            raise err(f"'params' must be a list of parameter names, got {names!r}")
        if names != given[0]:
            raise err("the cases give different 'params' lists")
    if func is not None:
        def_names = [p.name for p in func.params]
        if given and given[0] != def_names:
            raise err(f"'params' {given[0]} disagrees with the def {fn}({', '.join(def_names)})")
        out = []
        for p in func.params:
            default: Any = REQUIRED
            if p.default is not None:
                try:
                    default = ir.literal_value(p.default)
                except ValueError:
                    default = None   # computed default: unknown before run time
            out.append((p.name, default, None))
        return out
    if given:
        return [(n, REQUIRED, None) for n in given[0]]
    builtin = default_table().lookup(fn)
    if builtin is not None:
        return [(s.name, s.default, s) for s in builtin.slots]
    raise err(f"the program defines no function {fn!r}: for an external function give its parameters in "
              f"order with params = [...]")


def _case(fn: str, raw: dict, formals: list, skills: Mapping[str, ShadowSkill], err: _Errors) -> MapCase:
    name = raw.get("skill")
    if not isinstance(name, str) or not name:
        raise err("needs skill = \"SKILL\", the shadow skill that models the function",
                  [f"skills: {', '.join(sorted(skills))}"])
    skill = skills.get(name)
    if skill is None or isinstance(skill, MappedSkill):
        raise err(f"unknown skill {name!r}", [f"skills: {', '.join(sorted(s for s in skills if not isinstance(skills[s], MappedSkill)))}"])
    sig = next((s for s in skill.signatures if s.name == name), skill.signatures[0] if skill.signatures else None)
    if sig is None:
        raise err(f"skill {name!r} has no signature to map onto")
    params = [f[0] for f in formals]
    slot_names = [s.name for s in sig.slots]
    slots_note = f"slots of {name}: {', '.join(slot_names)}"
    params_note = f"parameters of {fn}: {', '.join(params) or '(none)'}"

    def table(key: str) -> dict:
        value = raw.get(key, {})
        if not isinstance(value, dict):
            raise err(f"'{key}' must be a table, got {value!r}")
        return value

    rename: dict[str, str] = {}
    args = table("args")
    for param, slot in args.items():
        if param not in params:
            raise err(f"unknown function parameter {param!r} in 'args'", [params_note])
        if not isinstance(slot, str):
            raise err(f"args.{param} must be a slot name of {name} or \"\", got {slot!r}", [slots_note])
        if slot == "":
            continue
        found = sig.slot(slot)
        if found is None:
            raise err(f"unknown skill slot {slot!r} of {name} in args.{param}", [slots_note])
        rename[param] = found.name
    for param in params:   # a parameter not listed fills the slot of its own name
        if param not in args and sig.slot(param) is not None:
            rename[param] = sig.slot(param).name
    doubled = [s for s in set(rename.values()) if list(rename.values()).count(s) > 1]
    if doubled:
        raise err(f"skill slot {doubled[0]!r} of {name} is filled by several parameters")
    fixed: dict[str, Any] = {}
    for slot, value in table("fixed").items():
        found = sig.slot(slot)
        if found is None:
            raise err(f"unknown skill slot {slot!r} of {name} in 'fixed'", [slots_note])
        if found.name in rename.values():
            raise err(f"skill slot {found.name!r} is both mapped from a parameter and fixed")
        if not _plain(value):
            raise err(f"fixed.{slot} must be a number, boolean, string or list of numbers, got {value!r}")
        fixed[found.name] = value
    missing = [s.name for s in sig.slots if s.required and s.name not in rename.values() and s.name not in fixed]
    if missing:
        raise err(f"required slot{'s' if len(missing) > 1 else ''} of {name} neither mapped nor fixed: "
                  + ", ".join(missing), [params_note, slots_note])
    when = table("when")
    for param, value in when.items():
        if param not in params:
            raise err(f"unknown function parameter {param!r} in 'when'", [params_note])
        if not isinstance(value, (bool, int, float, str)):
            raise err(f"when.{param} must be a number, boolean or string, got {value!r}")
    return MapCase(name, skill, sig, rename, fixed, dict(when))


def _signature(fn: str, formals: list, cases: list[MapCase], func: ir.FuncDef | None) -> Signature:
    dispatch = {p for c in cases for p in c.when}
    slots = []
    for name, default, builtin in formals:
        target = next(((c, c.rename[name]) for c in cases if name in c.rename), None)
        if target is not None:
            case, slot_name = target
            s = case.signature.slot(slot_name)
            slot = Slot(name, s.kind, s.unit, default, s.optimizable and name not in dispatch,
                        f"{case.skill_name}.{s.name}: {s.doc}" if s.doc else f"{case.skill_name}.{s.name}")
        elif builtin is not None:
            slot = Slot(name, builtin.kind, builtin.unit, default, False, builtin.doc or name)
        else:
            slot = Slot(name, "scalar", None, default, False, f"not used by the {cases[0].skill_name} skill")
        slots.append(slot)
    targets = ", ".join(dict.fromkeys(c.skill_name for c in cases))
    return Signature(fn, tuple(slots), f"{'def' if func else 'function'} {fn} mapped to {targets}")


def _plain(value: Any) -> bool:
    if isinstance(value, (bool, int, float, str)):
        return True
    return isinstance(value, list) and bool(value) and all(
        isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)


def _fixed_value(value: Any, slot: Slot | None, ctx: SkillContext) -> Any:
    """A config value as skills take it: numbers as Python numbers, number lists as (1, n)
    tensors (a 6-list in a pose slot as a (1, 4, 4) pose), anything else unchanged."""
    if isinstance(value, list):
        t = ctx.tensor([float(v) for v in value]).unsqueeze(0)
        if len(value) == 6 and slot is not None and slot.kind in _POSE_KINDS and slot.name != "q":
            from spidp.planner.lie import vec_to_pose   # torch: the job reads [skills.map] without it
            return vec_to_pose(t)
        return t
    return value


def _matches(value: Any, want: Any) -> bool:
    if value is None:
        return False
    if hasattr(value, "numel"):  # a tensor argument
        if value.numel() == 0:
            return False
        value = value.detach().flatten()[0].item()
    if isinstance(want, bool) or isinstance(value, bool):
        return isinstance(value, (bool, int, float)) and not isinstance(value, str) and bool(value) == want \
            and not isinstance(want, str)
    if isinstance(want, str) or isinstance(value, str):
        return value == want
    return float(value) == float(want)
