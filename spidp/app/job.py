"""The job: one program with everything it needs, built once and checked before any work starts.

``load_job(path, options)`` reads the program and its config, finds the parameters with their
final bounds (annotations, config, then the skills' default bounds), resolves the planned
statements, the objective weights, the optimizer and planner settings, the robot and the output
files, and checks all of it: a mistake is an error at its ``file:line:col`` before anything is
optimized or written. ``--list-params``, the optimization, the report and the writers all read
this one object, so they cannot disagree.

Every problem of the config and the options is collected (``spidp.lang.diagnostics.Problems``)
and reported in one error, each at its line. ``JobOptions.progress`` (a ``Progress``) is told of
every phase and iteration; the CLI prints it.

``Job`` is a plain record: reading it stays light (no torch, no trimesh). The heavy half (scene,
robot with its tool, start state, shadow program) is ``spidp.app.world.build_world(job)``; the
façade that loads, builds the world, optimizes and writes is ``spidp.app.api`` (``spidp.load_job``).
"""
from __future__ import annotations

import difflib
import math
import os
import xml.etree.ElementTree as ElementTree
from contextlib import AbstractContextManager, contextmanager
from dataclasses import dataclass, field
from functools import lru_cache
from importlib import resources
from pathlib import Path
from typing import Any, Iterator, Mapping, Protocol, Sequence

from spidp.lang import ir
from spidp.lang.diagnostics import ConfigError, Problems, SpidpError
from spidp.lang.source import SourceText, Span
from spidp.lang.tomlpos import TomlFile, locate
from spidp.params.annotations import parse_annotations
from spidp.params.config import Config, ParamSetting, load_config
from spidp.params.find import Parameter, call_labels, find_parameters, scan_parameters
from spidp.params.patterns import is_pattern, matches
from spidp.params.schema import nearest
from spidp.params.signatures import SignatureTable, program_table
from spidp.params.task import known_task_keys, unknown_task_keys
from spidp.params.urscript_builtins import BUILTINS, E_SERIES_ONLY
from spidp.plugins import manager as plugins
from spidp.plugins.builtin_objectives import DEFAULT_WEIGHTS
from spidp.shadow.mapping import mapped_skills

DEFAULT_ROBOT = "ur5"
DEFAULT_TOLERANCE = 0.003   # m: executed blended path vs planned path (TCP), per planned motion
GZIP_MAGIC = b"\x1f\x8b"    # a .urp is gzip-compressed XML
OPTIMIZER_DEFAULTS = {"iterations": 50, "lr": 0.05, "patience": 15, "min_improvement": 1e-6, "starts": 1,
                      "seed": 0, "cpu_threads": 1}


@dataclass
class JobOptions:
    """What a caller asks for (the command line's options); everything is optional."""

    config: str | os.PathLike | None = None
    settings: str | os.PathLike | None = None   # [optimizer]/[planner] tables over the config's (spidp-tune writes them)
    frontend: str | None = None
    scene: str | os.PathLike | None = None
    robot: str | None = None
    iterations: int | None = None
    starts: int | None = None
    seed: int | None = None
    lr: float | None = None
    objective: Mapping[str, float] = field(default_factory=dict)
    device: str = "cpu"
    strict: bool = False
    accept: Sequence[str] = ()          # planned or unplanned motions whose collisions are accepted
    require_certified: bool = False     # a motion the check cannot certify (only known at run time) is an error
    output: str | os.PathLike | None = None
    in_place: bool = False
    write_program: bool = True          # False: produce the text only (--diff without -o, --list-params)
    report: str | os.PathLike | None = None
    plot: str | os.PathLike | None = None
    viz: str | os.PathLike | None = None
    free: Sequence[str] = ()            # --free: names or patterns (movel[*].v, *.r) to free, slot default bounds
    progress: "Progress | None" = None  # told of every phase and iteration (the CLI prints it on stderr)


class Progress(Protocol):
    """What a job tells while it works: each phase (``parse``, ``optimize``, ``certify``, ...)
    and the steps of a long one (the iterations). ``JobOptions.progress``; the CLI prints it."""

    def phase(self, name: str) -> AbstractContextManager[None]:
        """A context manager around one phase of the work."""

    def step(self, done: int, total: int, note: str = "") -> None:
        """``done`` of ``total`` steps of the current phase are finished (``note``: figures)."""


class _Silent:
    """The progress of a caller that asked for none."""

    @contextmanager
    def phase(self, name: str) -> Iterator[None]:
        yield

    def step(self, done: int, total: int, note: str = "") -> None:
        pass


SILENT = _Silent()


@dataclass
class Outputs:
    """The files a successful job writes (None: not asked for)."""

    program: Path | None = None
    report: Path | None = None
    plot: Path | None = None            # a folder
    viz: Path | None = None


@dataclass(frozen=True)
class SceneFile:
    """The job's scene file, read and parsed once: the job takes the arm and the tool from its
    ``[robot]`` table, the world builds the scene and locates its errors from the same document
    (``spidp.app.world``), so no part of a job reads the file again. A file that cannot be read
    or is not TOML keeps its error, raised when the world is built (the record needs no scene)."""

    path: Path
    toml: TomlFile | None
    error: ConfigError | None = None

    @classmethod
    def read(cls, path: Path) -> "SceneFile":
        try:
            return cls(path, TomlFile.read(path, "scene file"))
        except ConfigError as err:
            return cls(path, None, err)

    def document(self) -> TomlFile:
        """The parsed file, or its reading error raised."""
        if self.toml is None:
            raise self.error
        return self.toml

    @property
    def robot(self) -> dict:
        """The scene's ``[robot]`` table (model, tool); empty when there is none or the file is bad."""
        robot = self.toml.data.get("robot", {}) if self.toml is not None else {}
        return robot if isinstance(robot, dict) else {}


@dataclass
class Job:
    """One program with everything it needs (see the module docstring)."""

    path: Path
    source: SourceText
    program: ir.Program
    config: Config | None
    options: JobOptions
    params: list[Parameter]
    table: SignatureTable
    skills: dict[str, Any]
    mapped: frozenset[str]
    labels: dict[int, str]              # call index -> "movej[2]"
    planned: dict[int, dict]            # call index -> planning options of a planned statement (demo, waypoints, tolerance)
    weights: dict[str, float]
    optimizer: dict[str, Any]           # OptimizerConfig keys
    planner_settings: dict[str, Any]    # [planner] overrides of PlannerConfig (and "waypoints")
    robot_model: str
    robot_named: bool                   # the user named the arm (config, scene or --robot)
    start: tuple[float, ...] | None     # None: the home configuration
    tcp: list[float] | None             # [x, y, z, rx, ry, rz] flange -> TCP, or None
    tool_table: dict | None             # [robot.tool] of the config (or the scene)
    tool_base: Path | None              # folder that relative tool mesh paths start from
    scene_file: SceneFile | None        # the scene TOML, read once for the whole job
    accept: frozenset[str]
    tolerance: float
    outputs: Outputs
    notes: list[str] = field(default_factory=list)

    @property
    def free(self) -> list[Parameter]:
        return [p for p in self.params if p.free]

    @property
    def scene_path(self) -> Path | None:
        return self.scene_file.path if self.scene_file is not None else None

    @property
    def iterations(self) -> int:
        return int(self.optimizer["iterations"])

    @property
    def will_optimize(self) -> bool:
        """Whether ``optimize`` runs the shadow program (and so needs the world): there are free
        parameters, planned statements or a scene to check against, and iterations are not 0;
        or the job only checks the program as written (``check_only``)."""
        return self.check_only or (self.iterations != 0 and bool(self.free or self.planned or self.scene_path))

    @property
    def check_only(self) -> bool:
        """``--iterations 0`` with a scene and a report, plots or a 3D page: the program as written
        is evaluated once and every motion checked against the scene (nothing is planned and
        nothing changed, so a motion that collides is reported, not refused)."""
        return (self.iterations == 0 and self.scene_path is not None
                and any(o is not None for o in (self.outputs.report, self.outputs.plot, self.outputs.viz)))

    @property
    def progress(self) -> Progress:
        return self.options.progress or SILENT


# ---------------------------------------------------------------- loading
def read_job(path: str | os.PathLike, options: JobOptions | None = None, *, text: str | None = None) -> Job:
    """Read, build and check the job record for the program at ``path`` (see the module docstring).
    With ``text`` the program is that text instead of the file's (``path`` still names it in
    messages, picks the frontend and places relative files and default outputs). Every problem
    of the config and the options is reported in one error, each at its line."""
    options = options or JobOptions()
    with (options.progress or SILENT).phase("parse"):
        return _load(Path(path), options, text)


def _load(prog: Path, options: JobOptions, text: str | None) -> Job:
    _check_options(options)
    source = _read_program(prog) if text is None else SourceText(text, str(prog))
    frontend = plugins.frontend_for(prog, options.frontend)
    program = frontend.parse(source.text, str(prog))
    _ = program.generated            # a damaged generated block is an error here, before any work
    if not program.body and not source.text.strip():
        raise SpidpError("the program is empty", path=str(prog))
    problems = Problems()            # independent checks: every problem is reported in one run
    problems.attempt(_check_literals, program)
    config = problems.attempt(load_config, options.config, problems) if options.config else None
    settings = problems.attempt(_settings, options) or {}
    tables = problems.attempt(skill_tables, program, config)
    if tables is None:
        problems.raise_any()
    table, skills, mapped = tables
    unknown = problems.attempt(_unknown_calls, program, table, skills, mapped, options.strict) or {}
    labels = call_labels(program)
    params = problems.attempt(_parameters, program, config, table, options, unknown)
    if params is None:               # its settings were wrong: the other checks still run on fixed ones
        params = scan_parameters(program, table)
    notes = [text for text in unknown.values()]
    tcp_note = problems.attempt(tcp_disagreement, program, config)
    if tcp_note is not None:
        notes.append(tcp_note)
    plan = problems.attempt(statement_options, program, config, table, labels) or {}
    outputs = problems.attempt(_outputs, prog, options) or Outputs()
    robot_cfg = config.section("robot") if config is not None else {}
    scene_path = problems.attempt(_scene_path, config, options.scene)
    scene_file = SceneFile.read(scene_path) if scene_path is not None else None
    scene_robot = scene_file.robot if scene_file is not None else {}
    named = bool(options.robot or robot_cfg.get("model") or scene_robot.get("model"))
    model = problems.attempt(_check_model, options.robot or robot_cfg.get("model") or scene_robot.get("model")
                             or DEFAULT_ROBOT, config, options) or DEFAULT_ROBOT
    if not named:
        calls = sorted({c.name for c in program.calls() if c.name in E_SERIES_ONLY})
        if calls and program.language == "urscript":
            notes.append(f"{prog}: note: the program calls e-Series functions ({', '.join(calls)}), but no arm "
                         f"was named: the default arm is a CB3 UR5; give [robot] model or --robot")
    tool_table = robot_cfg.get("tool") if "tool" in robot_cfg else scene_robot.get("tool")
    tool_base = (config.folder() if "tool" in robot_cfg and config is not None
                 else scene_path.parent if tool_table is not None and scene_path is not None else None)
    if config is not None:
        problems.attempt(_check_task_keys, config.section("task"), skills, config)
        problems.attempt(_check_config_files, config)
    weights = problems.attempt(_weights, config, options)
    accept = problems.attempt(_accepted, options, config, labels)
    problems.attempt(_default_bounds, program, [p for p in params if p.free], skills, model)
    problems.raise_any()
    optimizer = _optimizer(config, options, settings)
    return Job(path=prog, source=source, program=program, config=config, options=options, params=params,
               table=table, skills=skills, mapped=mapped, labels=labels,
               planned=plan if optimizer["iterations"] else {},      # --iterations 0: the program as written
               weights=weights, optimizer=optimizer,
               planner_settings={**(config.section("planner") if config is not None else {}), **settings.get("planner", {})},
               robot_model=model, robot_named=named,
               start=tuple(float(v) for v in robot_cfg["start"]) if "start" in robot_cfg else None,
               tcp=tool_offset_vector(program, config), tool_table=tool_table, tool_base=tool_base,
               scene_file=scene_file, accept=accept,
               tolerance=float(config.section("check").get("tolerance", DEFAULT_TOLERANCE)) if config else DEFAULT_TOLERANCE,
               outputs=outputs, notes=notes)


def _parameters(program: ir.Program, config: Config | None, table: SignatureTable, options: JobOptions,
                unknown: Mapping[str, str]) -> list[Parameter]:
    """``find_parameters`` with the command line's ``--free`` after the config's settings."""
    extra = [ParamSetting(name, True, f"--free {name}", "command line") for name in options.free]
    try:
        return find_parameters(program, config, table, extra)
    except ConfigError as err:
        if unknown and any("no parameter named" in e.message for e in err.errors):
            names = ", ".join(unknown)
            err.notes.append(f"{names} {'is not a known function' if len(unknown) == 1 else 'are not known functions'}: "
                             f"unknown calls run as opaque steps and have no parameters")
        raise


def _read_program(prog: Path) -> SourceText:
    if not prog.exists():
        hint = _nearest_file(prog)
        raise SpidpError("no such file", path=str(prog), notes=[hint] if hint else [])
    if not prog.is_file():
        raise SpidpError("not a file", path=str(prog))
    try:
        data = prog.read_bytes()
    except OSError as exc:
        raise SpidpError(f"cannot read: {exc.strerror or exc}", path=str(prog)) from exc
    if prog.suffix.lower() == ".urp" or data[:2] == GZIP_MAGIC:
        raise SpidpError("this is a PolyScope program file (.urp: gzip-compressed XML), not the program's text",
                         path=str(prog),
                         notes=[f"PolyScope writes the URScript next to it, {prog.stem}.script in the same programs "
                                f"folder on the robot, each time the program is saved (File > Save): copy that file",
                                f"then: spidp-transpile {prog.with_suffix('.script')}"])
    try:
        data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise SpidpError(f"not UTF-8 text (byte {exc.start} is 0x{data[exc.start]:02x})", path=str(prog),
                         notes=["robot programs are text files; save it as UTF-8"]) from None
    return SourceText.read(prog)


def _check_options(o: JobOptions) -> None:
    def bad(message: str) -> ConfigError:
        return ConfigError(message)
    if o.iterations is not None and o.iterations < 0:
        raise bad(f"--iterations must be 0 or more, got {o.iterations}")
    if o.starts is not None and o.starts < 1:
        raise bad(f"--starts must be 1 or more, got {o.starts}")
    if o.lr is not None and not (math.isfinite(o.lr) and o.lr > 0):
        raise bad(f"--lr must be a positive number, got {o.lr}")
    for name, w in o.objective.items():
        if not math.isfinite(w):
            raise bad(f"--objective {name}={w}: the weight must be finite")
    if o.device not in ("cpu", "cuda") and not str(o.device).startswith("cuda:"):
        raise bad(f"--device must be cpu or cuda, got {o.device!r}")


def _check_literals(program: ir.Program) -> None:
    """No literal may be infinite or NaN (``sleep(1e999)``): the controller cannot take it and
    the optimizer would carry it into every result."""
    for node in program.walk():
        if isinstance(node, ir.Number) and not math.isfinite(node.value):
            raise ConfigError(f"the number {node.text} is not finite", source=program.source, span=node.span,
                              notes=["write a finite value"])


# ---------------------------------------------------------------- skills and statements
def skill_tables(program: ir.Program, config: Config | None) -> tuple[SignatureTable, dict[str, Any], frozenset[str]]:
    """The signature table, the skills by statement name and the names of mapped functions: the
    plugins' skills plus the ``[skills.map]`` wrappers of the config (spidp.shadow.mapping). The
    table leaves out the names that are the program's own (``spidp.params.signatures.program_table``): a call of one is
    the program's function, or an unknown one, never that skill."""
    table = plugins.signature_table()
    skills = {name: reg.skill for name, reg in plugins.skills().items()}
    signatures, wrappers = mapped_skills(program, config, skills)
    table = program_table(program, table, wrappers)   # a program's names are its own, unless mapped
    for sig in signatures:
        table.register(sig, replace=True)
    skills.update(wrappers)
    return table, skills, frozenset(wrappers)


def _unknown_calls(program: ir.Program, table: SignatureTable, skills: Mapping[str, Any],
                   mapped: frozenset[str], strict: bool) -> dict[str, str]:
    """Notes (by function name) for the calls that no skill, built-in or ``def`` knows
    (``movejj``): they run as opaque steps, which a typo should not do silently. ``strict``
    makes the first an error."""
    defs = {n.name for n in program.walk() if isinstance(n, ir.FuncDef)}
    known = set(defs) | set(mapped) | set(table.names())   # a skill the table leaves out is not the program's
    if program.language == "urscript":
        known |= BUILTINS
    notes: dict[str, str] = {}
    for call in program.calls():
        name = call.name
        if not name or name in known or name in notes or "." in name or program.generated.contains(call.span.start):
            continue
        message = f"{name} is not a known function: it runs as an opaque step"
        hint = nearest(name, known)
        hint = hint if hint.startswith("did you mean") else ""
        if strict:
            raise ConfigError(message, source=program.source, span=call.func.span,
                              notes=[h for h in (hint, "--strict makes unknown functions errors") if h])
        line, col = program.source.line_col(call.span.start)
        notes[name] = f"{program.source.name}:{line}:{col}: note: {message}" + (f" ({hint})" if hint else "")
    return notes


def statement_refs(program: ir.Program) -> dict[str, int]:
    """``"movej[2]"`` -> index in ``program.calls()`` (see ``spidp.params.find.call_labels``)."""
    return {ref: i for i, ref in call_labels(program).items()}


def statement_options(program: ir.Program, config: Config | None, table: SignatureTable | None = None,
                      labels: Mapping[int, str] | None = None) -> dict[int, dict]:
    """Per call index, the planning options given by annotations and the ``[plan]`` table; every
    reference must name a statement of the program that is a motion, and a demonstration file
    must exist. Every wrong reference is reported (raised together)."""
    labels = call_labels(program) if labels is None else labels
    refs = {ref: i for i, ref in labels.items()}
    calls = list(program.calls())
    options: dict[int, dict] = {}
    problems = Problems()

    def add(ref: str, opts: dict, error, src_dir: Path) -> None:
        if ref not in refs:
            raise error(f"no statement {ref!r} to plan", [nearest(ref, refs)])
        sig = table.lookup(calls[refs[ref]].name) if table is not None else None
        if table is not None and (sig is None or not sig.motion):
            raise error(f"{ref} is not a motion: only motions can be planned",
                        ["motions: " + ", ".join(r for r, i in refs.items()
                                                 if (s := table.lookup(calls[i].name)) is not None and s.motion)])
        entry: dict[str, Any] = {"planned": True}
        if "demo" in opts:
            demo = (src_dir / str(opts["demo"])).resolve()
            if not demo.is_file():
                raise error(f"{ref}: the demonstration file {demo} does not exist", None, "demo")
            entry["demo"] = str(demo)
        if "waypoints" in opts:
            entry["waypoints"] = _option_int(opts["waypoints"], 2, "waypoints", error)
        if "tolerance" in opts:
            entry["tolerance"] = _option_float(opts["tolerance"], "tolerance", error)
        options.setdefault(refs[ref], {}).update(entry)

    src_dir = Path(program.source.name).resolve().parent
    for note in parse_annotations(program):
        if note.verb == "plan":
            def error(m, n=None, key=None, _note=note):
                return _note.error(m, _note.option_spans.get(key, _note.target_span), n)
            problems.attempt(add, note.target, note.options, error, src_dir)
    if config is not None:
        for ref, opts in config.section("plan").items():
            def error(m, n=None, key=None, _ref=ref):
                return config.error(f"[plan] {m}", "plan", _ref, *((key,) if key else ()), notes=n)
            problems.attempt(add, ref, opts, error, config.folder())
    problems.raise_any()
    return options


def _option_int(value: Any, lo: int, what: str, error) -> int:
    if isinstance(value, float) and value.is_integer():
        value = int(value)
    if isinstance(value, bool) or not isinstance(value, int) or value < lo:
        raise error(f"{what} must be an integer of at least {lo}, got {value!r}")
    return value


def _option_float(value: Any, what: str, error) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
        raise error(f"{what} must be a positive number, got {value!r}")
    return float(value)


def _default_bounds(program: ir.Program, free: list[Parameter], skills: Mapping[str, Any], model: str) -> None:
    """Give a free parameter without bounds the default bounds its skill declares for the slot
    (``ShadowSkill.default_bounds``: ``(lo, hi)`` absolute, or ``("rel", delta)`` around the value),
    within the arm's limits (a joint speed no faster than the arm's fastest joint, a joint target
    inside the joint ranges). A parameter bounded on one side only keeps its other bound infinite
    unless the skill's default closes it. One that a pattern freed and that gets no finite
    bounds stays fixed, and a pattern that so frees nothing is an error."""
    calls = list(program.calls())
    limits = arm_limits(model)
    for p in free:
        if p.bounds is None or not all(math.isfinite(x) for x in p.bounds[0] + p.bounds[1]):
            _slot_bounds(p, calls, skills, limits)
        if p.kind == "joints" and p.bounds is not None and len(p.bounds[0]) == len(limits.lower):
            p.bounds = ([max(a, lo) for a, lo in zip(p.bounds[0], limits.lower)],
                        [min(b, hi) for b, hi in zip(p.bounds[1], limits.upper)])
    patterns: dict[int, tuple[ParamSetting, int]] = {}
    for p in free:
        if p.freed_by is None:
            continue
        setting, freed = patterns.get(id(p.freed_by), (p.freed_by, 0))
        if p.bounds is not None and all(math.isfinite(x) for x in p.bounds[0] + p.bounds[1]):
            patterns[id(setting)] = (setting, freed + 1)
            continue
        patterns[id(setting)] = (setting, freed)
        p.free, p.bounds = False, None
        p.reason = (f"matched by {setting.name} ({setting.origin}), but its slot has no default bounds: "
                    f"give them, [params.\"{p.name}\"] delta = ... or lower/upper")
    problems = Problems()
    for setting, freed in patterns.values():
        if freed == 0:
            problems.add(setting.error(ConfigError, f"the pattern {setting.name!r} frees nothing: the parameters "
                                                    f"it matches have no default bounds",
                                       ["give bounds with it in the config: [params.\"" + setting.name
                                        + "\"] delta = [...] (or lower/upper)"]))
    problems.raise_any()


def _slot_bounds(p: Parameter, calls: list[ir.Call], skills: Mapping[str, Any], limits: "ArmLimits") -> None:
    for index, slot in p.uses:
        skill = skills.get(calls[index].name)
        spec = skill.default_bounds(slot) if skill is not None else None
        if spec is None:
            continue
        init = p.initial()
        if spec[0] == "rel":
            if spec[1] <= 0:
                continue
            lo, hi = [v - spec[1] for v in init], [v + spec[1] for v in init]
        else:
            lo, hi = [float(spec[0])] * len(init), [float(spec[1])] * len(init)
        if p.unit == "rad/s":              # a joint speed: not beyond what the arm's fastest joint does
            hi = [min(h, max(limits.velocity)) for h in hi]
        if p.bounds is not None:  # one-sided: the user's side wins, the skill's closes the other
            lo = [a if math.isfinite(a) else b for a, b in zip(p.bounds[0], lo)]
            hi = [a if math.isfinite(a) else b for a, b in zip(p.bounds[1], hi)]
        lo = [min(a, v) for a, v in zip(lo, init)]
        hi = [max(a, v) for a, v in zip(hi, init)]
        p.bounds = (lo, hi)
        p.reason += f"; bounds from the {calls[index].name} skill"
        return


@dataclass(frozen=True)
class ArmLimits:
    """The joint ranges (rad) and speed limits (rad/s) of an arm, from its URDF."""

    lower: tuple[float, ...]
    upper: tuple[float, ...]
    velocity: tuple[float, ...]


@lru_cache(maxsize=None)
def arm_limits(model: str) -> ArmLimits:
    """``<limit>`` of every revolute joint of the shipped arm ``model`` (read without torch)."""
    urdf = resources.files("spidp.data") / "robots" / model / f"{model}.urdf"
    root = ElementTree.fromstring(urdf.read_text(encoding="utf-8"))
    found = [j.find("limit") for j in root.iter("joint") if j.get("type") == "revolute"]
    limits = [lim for lim in found if lim is not None]
    return ArmLimits(tuple(float(lim.get("lower")) for lim in limits), tuple(float(lim.get("upper")) for lim in limits),
                     tuple(float(lim.get("velocity")) for lim in limits))


# ---------------------------------------------------------------- settings
def _weights(config: Config | None, options: JobOptions) -> dict[str, float]:
    objs = plugins.objectives()
    w = dict(DEFAULT_WEIGHTS)
    problems = Problems()
    if config is not None:
        for name, value in config.section("objective").items():
            if name not in objs:
                problems.add(config.error(f"unknown objective {name!r}", "objective", name,
                                          notes=[nearest(name, objs)]))
            else:
                w[name] = float(value)
    for name, value in options.objective.items():
        if name not in objs:
            problems.add(ConfigError(f"--objective: unknown objective {name!r}", notes=[nearest(name, objs)]))
        else:
            w[name] = float(value)
    problems.raise_any()
    return w


def _settings(options: JobOptions) -> dict[str, dict]:
    """The ``[optimizer]`` and ``[planner]`` tables of ``--settings`` (checked like a config)."""
    if options.settings is None:
        return {}
    settings = load_config(options.settings)
    other = [t for t in settings.extra if t not in ("optimizer", "planner")] + (["params"] if settings.params else [])
    if other:
        raise settings.error(f"a settings file holds only [optimizer] and [planner], not [{other[0]}]", other[0])
    return {t: dict(settings.section(t)) for t in ("optimizer", "planner")}


def _optimizer(config: Config | None, options: JobOptions, settings: Mapping[str, dict]) -> dict[str, Any]:
    opt = dict(OPTIMIZER_DEFAULTS)
    if config is not None:
        opt.update(config.section("optimizer"))
    opt.update(settings.get("optimizer", {}))
    for key in ("iterations", "starts", "seed", "lr"):
        if getattr(options, key) is not None:
            opt[key] = getattr(options, key)
    return opt


def _accepted(options: JobOptions, config: Config | None, labels: Mapping[int, str]) -> frozenset[str]:
    refs = set(labels.values())
    problems = Problems()
    for ref in options.accept:
        if ref not in refs:
            problems.add(ConfigError(f"--accept-collision {ref}: no such statement", notes=[nearest(ref, refs)]))
    listed = list(config.section("check").get("accept", [])) if config else []
    for i, ref in enumerate(listed):
        if ref not in refs:
            problems.add(config.error(f"[check] accept: no statement {ref!r}", "check", "accept", i,
                                      notes=[nearest(ref, refs)], value=True))
    problems.raise_any()
    return frozenset(list(options.accept) + listed)


def _check_task_keys(task: Mapping[str, Any], skills: Mapping[str, Any], config: Config) -> None:
    extra = {k for s in skills.values() for k in getattr(s, "task_keys", {})}
    problems = Problems()
    for key in unknown_task_keys(task, extra):
        problems.add(config.error(f"[task] has no key {key!r}: no skill or executor reads it", "task", key,
                                  notes=[nearest(key, known_task_keys(extra))]))
    problems.raise_any()


def _check_config_files(config: Config) -> None:
    """Every file the config names exists (the tool's mesh, the residual models), each reported
    at the config line that names it; what is in them is checked when the world is built."""
    problems = Problems()
    tool = config.section("robot").get("tool")
    if isinstance(tool, dict) and isinstance(tool.get("mesh"), str):
        mesh = (config.folder() / tool["mesh"]).resolve()
        if not mesh.is_file():
            problems.add(config.error(f"[robot.tool] mesh: the file {mesh} does not exist",
                                      "robot", "tool", "mesh", value=True))
    residual = config.section("skills").get("residual", {})
    for name, file in (residual.items() if isinstance(residual, dict) else ()):
        if isinstance(file, str) and not (config.folder() / file).is_file():
            problems.add(config.error(f"[skills.residual] {name}: the model file {(config.folder() / file).resolve()} "
                                      f"does not exist", "skills", "residual", name, value=True,
                                      notes=["spidp-train writes one (docs/learned-skills.md)"]))
    problems.raise_any()


def known_models() -> list[str]:
    """The arms that ship with spidp (one folder each under spidp/data/robots)."""
    root = resources.files("spidp.data") / "robots"
    return sorted(p.name for p in root.iterdir() if p.is_dir() and not p.name.startswith(("_", ".")))


def _check_model(model: str, config: Config | None, options: JobOptions) -> str:
    name = str(model).lower()
    known = known_models()
    if name not in known:
        message = f"unknown robot model {model!r}"
        notes = [nearest(name, known), "known models: " + ", ".join(known)]
        if options.robot:
            raise ConfigError(f"--robot: {message}", notes=notes)
        if config is not None and "model" in config.section("robot"):
            raise config.error(f"[robot] model: {message}", "robot", "model", notes=notes)
        raise ConfigError(f"the scene's [robot] model: {message}", notes=notes)
    return name


def scene_path_of(path: str | os.PathLike, options: JobOptions) -> Path | None:
    """The scene file a job for ``path`` would load (from the options or its config), found
    without loading the job."""
    config = load_config(options.config) if options.config else None
    return _scene_path(config, options.scene)


def _scene_path(config: Config | None, scene: str | os.PathLike | None) -> Path | None:
    """The scene file (``--scene`` or ``[scene] file``); a missing one is an error at the option
    or at the config line that names it."""
    if scene is not None:
        path = Path(scene)
        if not path.is_file():
            raise ConfigError(f"--scene {scene}: no such file" if not path.exists() else f"--scene {scene}: not a file",
                              notes=[_nearest_file(path)] if _nearest_file(path) else [])
        return path
    if config is None or not config.section("scene").get("file"):
        return None
    path = config.folder() / config.section("scene")["file"]
    if not path.is_file():
        hint = _nearest_file(path)
        raise config.error(f"[scene] file: the scene file {path.resolve()} does not exist", "scene", "file",
                           value=True, notes=[hint] if hint else [])
    return path


def _nearest_file(path: Path) -> str | None:
    """``did you mean`` the file of the same folder whose name is nearest, if one is near."""
    folder = path.parent if str(path.parent) else Path(".")
    try:
        names = [p.name for p in folder.iterdir() if p.is_file()]
    except OSError:
        return None
    close = difflib.get_close_matches(path.name, names, n=1, cutoff=0.6)
    return f"did you mean {path.parent / close[0]}?" if close else None


def tool_offset_vector(program: ir.Program, config: Config | None) -> list[float] | None:
    """The TCP offset ``[x, y, z, rx, ry, rz]``: ``[robot] tcp`` of the config, else the first
    ``set_tcp(p[...])`` with a literal pose in the program (PolyScope writes it in the preamble)."""
    value = config.section("robot").get("tcp") if config is not None else None
    if value is None:
        for call in program.calls():
            if call.name == "set_tcp" and call.args and isinstance(call.args[0].value, ir.Pose):
                try:
                    value = ir.literal_value(call.args[0].value)
                except ValueError:
                    continue
                break
    if value is None:
        return None
    if len(value) != 6 or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
        return None
    return [float(v) for v in value]


def tcp_disagreement(program: ir.Program, config: Config | None) -> str | None:
    """A warning when ``[robot] tcp`` and the program's first literal ``set_tcp`` disagree,
    naming both lines and which one each part of spidp uses."""
    value = config.section("robot").get("tcp") if config is not None else None
    if value is None:
        return None
    for call in program.calls():
        if call.name == "set_tcp" and call.args and isinstance(call.args[0].value, ir.Pose):
            try:
                own = [float(v) for v in ir.literal_value(call.args[0].value)]
            except (ValueError, TypeError):
                continue
            if len(own) == 6 and max(abs(a - float(b)) for a, b in zip(own, value)) > 1e-9:
                span = locate(config.source.text, ("robot", "tcp")) if config.source is not None else None
                at = f"{config.path}:{config.source.line_col(span.start)[0]}" if span is not None else str(config.path)
                line, col = program.source.line_col(call.span.start)
                return (f"warning: [robot] tcp = {list(value)} ({at}) disagrees with the program's "
                        f"{program.source.snippet(call.span)} ({program.source.name}:{line}:{col}): the planner and the "
                        f"optimization use [robot] tcp; the output check uses the program's set_tcp from that "
                        f"statement on, as the controller does")
            return None
    return None


# ---------------------------------------------------------------- outputs
def default_output_path(prog: Path) -> Path:
    """``prog.script`` -> ``prog.optimized.script`` (``prog`` -> ``prog.optimized``)."""
    return prog.with_name(f"{prog.stem}.optimized{prog.suffix}")


def _same_file(a: Path, b: Path) -> bool:
    if a.exists() and b.exists():
        return os.path.samefile(a, b)
    return a.resolve() == b.resolve()


def _outputs(prog: Path, o: JobOptions) -> Outputs:
    """Where each output goes; every target folder is checked writable now, not after the work."""
    out = Outputs()
    if o.in_place:
        if o.output is not None and not _same_file(Path(o.output), prog):
            raise ConfigError("--in-place and -o name different files; give only one")
        out.program = prog
    elif o.output is not None:
        target = Path(o.output)
        if _same_file(target, prog):
            raise ConfigError(f"-o {o.output} is the input file; refusing to overwrite it",
                              notes=["pass --in-place to overwrite the input"])
        out.program = target
    elif o.write_program:
        out.program = default_output_path(prog)
    out.report = Path(o.report) if o.report else None
    out.plot = Path(o.plot) if o.plot else None
    out.viz = Path(o.viz) if o.viz else None
    for what, target in (("output", out.program), ("--report", out.report), ("--viz", out.viz)):
        if target is not None:
            _writable_file(target, what)
    if out.plot is not None:
        _writable_folder(out.plot)
    return out


def _writable_file(target: Path, what: str) -> None:
    if target.is_dir():
        raise ConfigError(f"{what} {target} is a folder, not a file")
    folder = target.parent if str(target.parent) else Path(".")
    if not folder.is_dir():
        raise ConfigError(f"{what} {target}: the folder {folder} does not exist")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise ConfigError(f"{what} {target}: the folder {folder} is not writable")


def _writable_folder(target: Path) -> None:
    if target.exists() and not target.is_dir():
        raise ConfigError(f"--plot {target} is a file, not a folder")
    existing = target
    while not existing.exists():
        existing = existing.parent
    if not os.access(existing, os.W_OK | os.X_OK):
        raise ConfigError(f"--plot {target}: {existing} is not writable")


# ---------------------------------------------------------------- listing
def param_record(job: Job, param: Parameter) -> dict[str, Any]:
    line, col = job.source.line_col(param.span.start)
    return {"name": param.name, "kind": param.kind, "value": param.value, "unit": param.unit,
            "line": line, "col": col, "free": bool(param.free), "reason": param.reason,
            "bounds": [list(param.bounds[0]), list(param.bounds[1])] if param.bounds else None}


def pattern_matches(job: Job) -> list[dict[str, Any]]:
    """Per pattern of the config and of ``--free``: what it matched and which of those are free."""
    given = [(name, f"config {job.config.path}") for name in (job.config.params if job.config else {})]
    given += [(name, "--free") for name in job.options.free]
    out = []
    for name, origin in given:
        if is_pattern(name):
            matched = [p for p in job.params if matches(name, p, job.labels)]
            out.append({"pattern": name, "origin": origin, "matched": [p.name for p in matched],
                        "free": [p.name for p in matched if p.free]})
    return out


def where(job: Job, span: Span) -> str:
    line, col = job.source.line_col(span.start)
    return f"{job.path}:{line}:{col}"
