"""Find a program's parameters: the literal numbers that known calls depend on.

A parameter is what an argument of a known call resolves to: an inline literal, or a variable
bound by exactly one assignment to a literal (PolyScope's ``global Waypoint_1_p=p[...]``). The
same variable used by several calls is one parameter with several uses. Everything that cannot
be changed safely (computed values, reassigned variables, pins, IK seeds) is still reported, as a
fixed parameter with the reason, so a user can see why it is not optimized. ``apply_settings``
marks them free or fixed from the settings of annotations, the config and the command line.
"""
from __future__ import annotations

import difflib
import math
from dataclasses import dataclass, field
from typing import Iterator, Mapping, Union

from spidp.lang import ir
from spidp.lang.diagnostics import ConfigError, InfeasibleError, Problems
from spidp.params.annotations import annotation_settings
from spidp.params.config import Config, ParamSetting
from spidp.params.defaults import IK_FUNCTION
from spidp.params.patterns import examples, matches
from spidp.params.signatures import Signature, SignatureTable, Slot, bind, program_table
from spidp.lang.source import Span

Value = Union[float, int, list, str, bool, None]

_TARGET_KINDS = ("pose", "joints", "pose_or_joints")


@dataclass
class Parameter:
    name: str            # variable name, or "<call>[<k>].<slot>" for an inline literal
    kind: str            # pose, joints, scalar, vector, int, bool, string (pose_or_joints if computed)
    value: Value         # None when the value is computed or ambiguous
    literals: list[ir.Number]
    span: Span           # the literal expression (the whole p[...] for a pose)
    unit: str | None
    free: bool = False
    reason: str = "not marked free"
    bounds: tuple[list[float], list[float]] | None = None
    uses: list[tuple[int, str]] = field(default_factory=list)
    optimizable: bool = True  # False when it may never be free; ``reason`` then says why
    freed_by: "ParamSetting | None" = None  # the pattern that freed it without bounds (slot defaults apply)

    @property
    def size(self) -> int:
        """Number of scalar elements the optimizer sees."""
        return len(self.literals)

    def initial(self) -> list[float]:
        """The initial value as a flat list of floats (one per literal)."""
        return [float(n.value) for n in self.literals]


def find_parameters(program: ir.Program, config: Config | None = None,
                    table: SignatureTable | None = None, extra: list[ParamSetting] = ()) -> list[Parameter]:
    """All parameters of ``program`` in source order, with annotations, then the config (which
    overrides them), then ``extra`` (the command line's ``--free``) applied to decide which are
    free and their bounds."""
    params = scan_parameters(program, table)
    settings = annotation_settings(program)
    if config is not None:
        settings = settings + config.settings()
    apply_settings(params, settings + list(extra), call_labels(program))
    return params


def call_labels(program: ir.Program, generated=None) -> dict[int, str]:
    """Index in ``program.calls()`` -> ``"movej[2]"`` (the 2nd movej call, 1-based, source order),
    the names of inline parameters and planned statements. Calls inside spidp's generated blocks
    get none and are not counted, so a re-run on spidp's own output names everything alike."""
    generated = program.generated if generated is None else generated
    counts: dict[str, int] = {}
    labels = {}
    for i, call in enumerate(program.calls()):
        if generated and generated.contains(call.span.start):
            continue
        counts[call.name] = counts.get(call.name, 0) + 1
        labels[i] = f"{call.name}[{counts[call.name]}]"
    return labels


def scan_parameters(program: ir.Program, table: SignatureTable | None = None) -> list[Parameter]:
    """The parameters of ``program``, all fixed; annotations and config are not read."""
    return _Scanner(program, table if table is not None else program_table(program)).run()


@dataclass
class _Track:
    """What the scanner learned about one parameter across its uses."""

    param: Parameter
    optimizable_uses: int = 0
    blocked: list[str] = field(default_factory=list)
    seed_of: list[str] = field(default_factory=list)
    neutral: list[str] = field(default_factory=list)
    fixed_reason: str | None = None  # computed, reassigned, unbound: fixed whatever the uses
    literal_problem: str | None = None  # a string or boolean literal: fixed unless a slot says why


class _Scanner:
    def __init__(self, program: ir.Program, table: SignatureTable) -> None:
        self.program = program
        self.source = program.source
        self.table = table
        self.tracks: dict[str, _Track] = {}
        self.assigns: dict[str, list[ir.Assign]] = {}
        self.call_index: dict[int, int] = {}
        self.call_label: dict[int, str] = {}
        self.consumed: set[int] = set()

    def run(self) -> list[Parameter]:
        generated = self.program.generated
        scoped = [(call, scope) for call, scope in _calls_with_scope(self.program, self.assigns, generated)]
        labels = call_labels(self.program, generated)
        for i, call in enumerate(self.program.calls()):
            self.call_index[id(call)] = i
            if i in labels:  # calls in spidp's own via-point blocks have none: not the program's parameters
                self.call_label[id(call)] = labels[i]
        deferred = []
        for call, scope in scoped:
            sig = self.table.lookup(call.name)
            if sig is None:
                continue
            if call.name == IK_FUNCTION:
                deferred.append((call, scope, sig))  # may be consumed by a motion's target
            else:
                self._add_call(call, scope, sig)
        for call, scope, sig in deferred:
            if id(call) not in self.consumed:
                self._add_call(call, scope, sig)
        return sorted((self._finish(t) for t in self.tracks.values()), key=lambda p: p.span.start)

    # ------------------------------------------------------------ resolution
    def _add_call(self, call: ir.Call, scope: frozenset[str], sig: Signature) -> None:
        index = self.call_index[id(call)]
        label = self.call_label[id(call)]
        for slot_name, arg in bind(sig, call, self.source).items():
            self._add_use(arg.value, sig.slot(slot_name), (index, slot_name), f"{label}.{slot_name}", scope)

    def _add_use(self, expr: ir.Expr, slot: Slot, use: tuple[int, str], inline_name: str,
                 scope: frozenset[str], seed_of: str | None = None) -> Parameter | None:
        if isinstance(expr, ir.NoneLit):
            return None
        if isinstance(expr, ir.Call) and expr.name == IK_FUNCTION and slot.kind in _TARGET_KINDS:
            return self._add_ik(expr, use, scope)
        if isinstance(expr, ir.Name):
            return self._add_name_use(expr, slot, use, scope, seed_of)
        if _is_literal(expr):
            track = self._literal_track(inline_name, expr, slot)
        else:
            track = self._fixed_track(inline_name, expr.span, slot, f"computed by an expression: {self._snippet(expr)}")
        self._record(track, slot, use, seed_of)
        return track.param

    def _add_name_use(self, name: ir.Name, slot: Slot, use: tuple[int, str], scope: frozenset[str],
                      seed_of: str | None, seen: frozenset[str] = frozenset()) -> Parameter | None:
        var = name.id
        bindings = self.assigns.get(var, [])
        if var in scope:
            return None  # a function parameter: its values come from the function's callers
        if not bindings:
            track = self._fixed_track(var, name.span, slot, "not assigned in the program")
        elif len(bindings) > 1:
            lines = ", ".join(str(self.source.line_col(a.span.start)[0]) for a in bindings)
            track = self._fixed_track(var, bindings[0].value.span, slot,
                                      f"assigned {len(bindings)} times (lines {lines})")
        else:
            value = bindings[0].value
            if isinstance(value, ir.Name) and value.id not in seen | {var}:
                return self._add_name_use(value, slot, use, frozenset(), seed_of, seen | {var})
            if isinstance(value, ir.Call) and value.name == IK_FUNCTION and slot.kind in _TARGET_KINDS:
                return self._add_ik(value, use, frozenset())
            if _is_literal(value):
                track = self._literal_track(var, value, slot)
            else:
                track = self._fixed_track(var, value.span, slot,
                                          f"computed by an expression: {self._snippet(value)}")
        self._record(track, slot, use, seed_of)
        return track.param

    def _add_ik(self, call: ir.Call, use: tuple[int, str], scope: frozenset[str]) -> Parameter | None:
        """A target given as ``get_inverse_kin(X, qnear=Q)`` is the pose X; Q only seeds the IK."""
        sig = self.table.lookup(IK_FUNCTION)
        self.consumed.add(id(call))
        label = self.call_label[id(call)]
        index = self.call_index[id(call)]
        bound = bind(sig, call, self.source)
        target = self._add_use(bound["x"].value, sig.slot("x"), use, f"{label}.x", scope)
        for slot_name, arg in bound.items():
            if slot_name == "x":
                continue
            seed_of = target.name if slot_name == "qnear" and target is not None else None
            self._add_use(arg.value, sig.slot(slot_name), (index, slot_name), f"{label}.{slot_name}",
                          scope, seed_of)
        return target

    # ------------------------------------------------------------ bookkeeping
    def _literal_track(self, name: str, expr: ir.Expr, slot: Slot) -> _Track:
        if name in self.tracks:
            return self.tracks[name]
        value, literals, kind, problem = _literal_parts(expr, slot)
        unit = "rad" if kind == "joints" else None if kind == "pose" else slot.unit
        track = _Track(Parameter(name, kind, value, literals, expr.span, unit))
        track.literal_problem = problem
        self.tracks[name] = track
        return track

    def _fixed_track(self, name: str, span: Span, slot: Slot, reason: str) -> _Track:
        if name not in self.tracks:
            param = Parameter(name, _slot_param_kind(slot), None, [], span, slot.unit)
            self.tracks[name] = _Track(param, fixed_reason=reason)
        return self.tracks[name]

    def _record(self, track: _Track, slot: Slot, use: tuple[int, str], seed_of: str | None) -> None:
        track.param.uses.append(use)
        if seed_of is not None:
            track.seed_of.append(seed_of)
        elif slot.optimizable:
            track.optimizable_uses += 1
        elif slot.neutral:
            track.neutral.append(slot.doc)
        else:
            track.blocked.append(slot.doc or slot.name)

    def _finish(self, track: _Track) -> Parameter:
        param = track.param
        reason = track.fixed_reason
        if reason is None and track.blocked:
            reason = f"slot is not optimizable ({track.blocked[0]})"
            if track.optimizable_uses:
                reason = f"also used where it cannot change: {reason}"
        if reason is None and track.literal_problem and track.optimizable_uses:
            reason = track.literal_problem
        if reason is None and not track.optimizable_uses:
            reason = f"IK seed of {track.seed_of[0]}" if track.seed_of else f"only used as an {track.neutral[0]}"
        param.optimizable = reason is None
        param.reason = reason or "not marked free"
        return param

    def _snippet(self, expr: ir.Expr, limit: int = 48) -> str:
        text = " ".join(self.source.snippet(expr.span).split())
        return text if len(text) <= limit else text[: limit - 3] + "..."


def _is_literal(expr: ir.Expr) -> bool:
    try:
        ir.literal_value(expr)
    except ValueError:
        return False
    return True


def _literal_parts(expr: ir.Expr, slot: Slot) -> tuple[Value, list[ir.Number], str, str | None]:
    """Value, number nodes, parameter kind, and why it cannot be optimized (or None)."""
    if isinstance(expr, ir.Number):
        kind = "int" if expr.is_int and slot.kind in ("int", "bool") else "scalar"
        return expr.value, [expr], kind, None
    if isinstance(expr, ir.Bool):
        return expr.value, [], "bool", "a boolean literal"
    if isinstance(expr, ir.String):
        return expr.value, [], "string", "a string literal"
    items = expr.items  # ListExpr or Pose: literal_value accepted it
    if not all(isinstance(item, ir.Number) for item in items):
        return ir.literal_value(expr), [], "vector", "a list that is not all numbers"
    if isinstance(expr, ir.Pose):
        kind = "pose"
    else:
        kind = "joints" if slot.kind in ("joints", "pose_or_joints") else "vector"
    return [n.value for n in items], list(items), kind, None


def _slot_param_kind(slot: Slot) -> str:
    if slot.kind in ("vector6", "vector3", "selection"):
        return "vector"
    return slot.kind


def _calls_with_scope(program: ir.Program, assigns: dict[str, list[ir.Assign]], generated=None
                      ) -> Iterator[tuple[ir.Call, frozenset[str]]]:
    """Every call with the parameter names of its enclosing functions, in the order of
    ``Program.calls()``; fills ``assigns`` with every binding of every variable on the way.
    Statements inside ``generated`` blocks (``Program.generated``) are skipped."""
    stack: list[tuple[ir.Node, frozenset[str]]] = [(s, frozenset()) for s in reversed(program.body)]
    while stack:
        node, scope = stack.pop()
        if generated and generated.contains(node.span.start):
            continue
        if isinstance(node, ir.FuncDef):
            scope = scope | {p.name for p in node.params}
        elif isinstance(node, ir.Assign):
            base = node.target
            while isinstance(base, (ir.Subscript, ir.Member)):
                base = base.value
            if isinstance(base, ir.Name):
                assigns.setdefault(base.id, []).append(node)
        elif isinstance(node, ir.Call):
            yield node, scope
        children = []
        for name in node.__dataclass_fields__:
            value = getattr(node, name)
            if isinstance(value, ir.Node):
                children.append(value)
            elif isinstance(value, list):
                children.extend(v for v in value if isinstance(v, ir.Node))
        stack.extend((c, scope) for c in reversed(children))


# ---------------------------------------------------------------- applying settings
LAYERS = ("annotation", "config", "command line")   # later layers override earlier ones


def apply_settings(params: list[Parameter], settings: list[ParamSetting],
                   labels: Mapping[int, str] | None = None) -> None:
    """Mark parameters free or fixed: patterns first, then names, each in layer order, so a
    later layer overrides an earlier one and a name overrides a pattern; one layer naming a
    parameter twice is an error. ``labels`` (call index -> ``movel[2]``) lets patterns match
    uses. Every bad setting is reported; they are raised together."""
    labels = labels or {}
    by_name = {p.name: p for p in params}
    seen: dict[tuple[str, str], ParamSetting] = {}
    problems = Problems()
    order = sorted(settings, key=lambda s: (not s.pattern, LAYERS.index(s.layer) if s.layer in LAYERS else 0))
    for setting in order:
        if setting.pattern:
            problems.attempt(_apply_pattern, params, setting, labels)
            continue
        param = by_name.get(setting.name)
        if param is None:
            problems.add(setting.error(ConfigError, f"no parameter named {setting.name!r}",
                                       [_suggestion(setting.name, list(by_name))]))
            continue
        previous = seen.get((setting.layer, setting.name))
        if previous is not None:
            problems.add(setting.error(ConfigError, f"{setting.name} is set twice (also {previous.origin})"))
            continue
        seen[(setting.layer, setting.name)] = setting
        problems.attempt(_apply, param, setting)
    problems.raise_any()


def _apply_pattern(params: list[Parameter], setting: ParamSetting, labels: Mapping[int, str]) -> None:
    """A pattern frees (or fixes) every parameter it matches that can be free; without bounds
    of its own each takes its slot's default bounds (the job gives them, ``freed_by``)."""
    matched = [p for p in params if matches(setting.name, p, labels)]
    if not matched:
        raise setting.error(ConfigError, f"the pattern {setting.name!r} matches no parameter",
                            [examples(params, labels)])
    usable = [p for p in matched if p.optimizable]
    if setting.free and not usable:
        reasons = sorted({p.reason for p in matched})
        raise setting.error(ConfigError, f"the pattern {setting.name!r} matches {len(matched)} "
                                         f"parameter{'s' if len(matched) > 1 else ''}, none of which can be free",
                            [f"{matched[0].name}: {reasons[0]}"])
    problems = Problems()
    origin = f"{setting.origin} (pattern {setting.name})"
    for param in usable:
        if not setting.free:
            param.free, param.bounds, param.reason, param.freed_by = False, None, f"fixed by {origin}", None
        elif setting.has_bounds:
            if problems.attempt(_apply, param, setting):
                param.reason = origin
        else:
            param.free, param.bounds, param.freed_by, param.reason = True, None, setting, origin
    problems.raise_any()


def _apply(param: Parameter, setting: ParamSetting) -> bool:
    """Apply one setting to one parameter; True when it was applied."""
    if not setting.free:
        param.free, param.bounds, param.reason = False, None, f"fixed by {setting.origin}"
        param.freed_by = None
        return True
    if not param.optimizable:
        raise setting.error(ConfigError, f"{param.name} cannot be free: {param.reason}")
    initial = param.initial()
    lower, upper = _bounds(param, setting, initial)
    for i, (lo, hi) in enumerate(zip(lower, upper)):
        if lo > hi:
            where = f" (element {i + 1})" if len(initial) > 1 else ""
            raise setting.error(ConfigError, f"the bounds of {param.name} are reversed{where}: "
                                             f"lower {lo:g} > upper {hi:g}", ["swap lower and upper"])
    for i, (lo, v, hi) in enumerate(zip(lower, initial, upper)):
        if not lo <= v <= hi:
            where = f" element {i + 1}" if len(initial) > 1 else ""
            raise setting.error(
                InfeasibleError,
                f"bounds of {param.name} exclude its initial value:{where} {v:g} is outside [{lo:g}, {hi:g}]",
                [f"initial value: {param.value!r}"])
    param.free, param.reason, param.freed_by = True, setting.origin, None
    bounded = any(math.isfinite(x) for x in lower + upper)
    param.bounds = (lower, upper) if bounded else None
    return True


def _bounds(param: Parameter, setting: ParamSetting, initial: list[float]) -> tuple[list[float], list[float]]:
    n = len(initial)

    def expand(values: list[float] | None, what: str, fill: float) -> list[float]:
        if values is None:
            return [fill] * n
        if len(values) == 1:
            return values * n
        if len(values) != n:
            raise setting.error(ConfigError, f"{what} for {param.name} has {len(values)} values; "
                                             f"{param.kind} {param.name} has {n}")
        return list(values)

    if setting.delta is not None:
        delta = expand(setting.delta, "delta", 0.0)
        if any(d < 0 for d in delta):
            raise setting.error(ConfigError, f"delta for {param.name} must not be negative: {setting.delta}")
        return [v - d for v, d in zip(initial, delta)], [v + d for v, d in zip(initial, delta)]
    return expand(setting.lower, "lower", -math.inf), expand(setting.upper, "upper", math.inf)


def _suggestion(name: str, names: list[str]) -> str:
    close = difflib.get_close_matches(name, names, n=3, cutoff=0.5)
    if close:
        return "did you mean: " + ", ".join(close) + "?"
    if not names:
        return "the program has no parameters"
    shown = ", ".join(names[:8]) + (", ..." if len(names) > 8 else "")
    return f"parameters are: {shown}"
