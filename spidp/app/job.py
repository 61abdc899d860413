"""From a parsed program and its config to a ready shadow program (the CLI's main job).

Where things come from:
- free parameters and bounds: annotations and the ``[params.*]`` config tables;
- planned motions: ``# spidp: plan movej[2] demo=path.csv`` annotations, the ``[plan]`` config
  table (``"movej[2]" = { demo = "path.csv" }``), or a skill's own ``planned`` argument;
- the scene (``[scene] file``), task data (the scene's ``[task]`` table, overridden key by key
  by the config's ``[task]``), the start configuration (``[robot] start``, default the UR5 home
  pose), objective weights (``[objective]``, overridden by ``--objective``) and optimizer
  settings (``[optimizer]``).
"""
from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from spidp.lang import ir
from spidp.plugins import manager as plugins
from spidp.params.annotations import parse_annotations
from spidp.params.config import Config
from spidp.lang.diagnostics import ConfigError, InfeasibleError
from spidp.shadow.objectives import DEFAULT_WEIGHTS
from spidp.optimize.optimizer import OptimizerConfig
from spidp.params.find import Parameter, call_labels, find_parameters
from spidp.planner.robot import Robot
from spidp.shadow.program import ShadowProgram
from spidp.shadow.skill import SkillContext

UR5_HOME = (0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0)


@dataclass
class Job:
    program: ir.Program
    params: list[Parameter]
    free: list[Parameter]
    shadow: ShadowProgram
    start_q: torch.Tensor
    weights: dict[str, float]
    objectives: dict[str, Any]
    optimizer: OptimizerConfig
    scene: Any = None
    notes: list[str] = field(default_factory=list)


def statement_refs(program: ir.Program) -> dict[str, int]:
    """``"movej[2]"`` -> index in ``program.calls()`` (see ``params.call_labels``)."""
    return {ref: i for i, ref in call_labels(program).items()}


def statement_options(program: ir.Program, config: Config | None, base: Path) -> dict[int, dict]:
    """Per call index, the planning options given by annotations and the ``[plan]`` table."""
    refs = statement_refs(program)
    options: dict[int, dict] = {}

    def add(ref: str, opts: dict, where: str, src_dir: Path) -> None:
        if ref not in refs:
            near = ", ".join(sorted(refs)[:12])
            raise ConfigError(f"{where}: no statement {ref!r} to plan", notes=[f"statements: {near}"])
        entry = {"planned": True}
        if "demo" in opts:
            entry["demo"] = str((src_dir / str(opts["demo"])).resolve())
        if "waypoints" in opts:
            entry["waypoints"] = int(opts["waypoints"])
        options.setdefault(refs[ref], {}).update(entry)

    src_dir = Path(program.source.name).resolve().parent
    for note in parse_annotations(program):
        if note.verb == "plan":
            add(note.target, note.options, f"{program.source.name}:{note.line}", src_dir)
    if config is not None:
        cfg_dir = Path(config.path).resolve().parent if config.path else base
        for ref, opts in config.section("plan").items():
            if not isinstance(opts, dict):
                raise ConfigError(f"[plan] {ref!r} must be a table like {{ demo = \"demo.csv\" }}", path=config.path)
            add(ref, opts, config.path or "config", cfg_dir)
    return options


def default_bounds(program: ir.Program, free: list[Parameter], skills: dict) -> None:
    """Give a free parameter without bounds the default bounds its skill declares for the slot
    (``ShadowSkill.bounds``: ``(lo, hi)`` absolute, or ``("rel", delta)`` around the value)."""
    calls = list(program.calls())
    for p in free:
        if p.bounds is not None:
            continue
        for index, slot in p.uses:
            skill = skills.get(calls[index].name)
            spec = getattr(skill, "bounds", {}).get(slot) if skill is not None else None
            if spec is None:
                continue
            init = p.initial()
            if spec[0] == "rel":
                if spec[1] <= 0:
                    continue
                p.bounds = ([v - spec[1] for v in init], [v + spec[1] for v in init])
            else:
                p.bounds = ([float(spec[0])] * len(init), [float(spec[1])] * len(init))
            p.reason += f"; bounds from the {calls[index].name} skill"
            break


def _scene(config: Config | None, scene_path: str | None):
    from spidp.planner.scene import load_scene
    from spidp.planner.sdf import SDF

    path = scene_path
    if path is None and config is not None and config.section("scene").get("file"):
        path = str(Path(config.path).resolve().parent / config.section("scene")["file"])
    if path is None:
        return None, None
    scene = load_scene(path)
    return scene, SDF.build(scene)


def tool_offset(program: ir.Program, config: Config | None) -> torch.Tensor | None:
    """The TCP offset: ``[robot] tcp = [x, y, z, rx, ry, rz]`` of the config, else the first
    ``set_tcp(p[...])`` with a literal pose in the program (PolyScope writes it in the preamble)."""
    from spidp.planner.lie import vec_to_pose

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
    if len(value) != 6 or not all(isinstance(v, (int, float)) for v in value):
        raise ConfigError("[robot] tcp must be a pose [x, y, z, rx, ry, rz]", path=config.path if config else None)
    return vec_to_pose(torch.tensor([float(v) for v in value], dtype=torch.float64))


def skill_tables(program: ir.Program, config: Config | None):
    """The signature table, the skills by statement name and the names of mapped functions:
    the plugins' skills (copies carrying the config's ``[skills.residual]`` models, spidp.residual)
    plus the ``[skills.map]`` wrappers of the config (spidp.mapping)."""
    from spidp.shadow.mapping import mapped_skills
    from spidp.shadow.residual import load_residuals

    table = plugins.signature_table()
    skills = {name: reg.skill for name, reg in plugins.skills().items()}
    residuals = config.section("skills").get("residual", {}) if config is not None else {}
    for name in residuals if isinstance(residuals, dict) else ():
        if name in skills:  # a copy: the model belongs to this job, not to the shared skill object
            skills[name] = copy.copy(skills[name])
    load_residuals(config, skills)
    signatures, wrappers = mapped_skills(program, config, skills)
    for sig in signatures:
        table.register(sig, replace=True)
    skills.update(wrappers)
    return table, skills, frozenset(wrappers)


def prepare(program: ir.Program, config: Config | None = None, scene_path: str | None = None,
            weights: dict[str, float] | None = None, device: str = "cpu",
            optimizer_overrides: dict[str, Any] | None = None) -> Job:
    """Find the parameters, bind the skills and build the context for ``optimize``."""
    dev = torch.device(device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError("--device cuda was given, but torch sees no CUDA device")
    table, skills, mapped = skill_tables(program, config)
    params = find_parameters(program, config, table)
    free = [p for p in params if p.free]
    default_bounds(program, free, skills)
    scene, sdf = _scene(config, scene_path)
    task = dict(scene.meta.get("task", {})) if scene is not None else {}
    if config is not None:
        task.update(config.section("task"))
    # The elbow is limited to +-pi, as UR recommends: IK then stays on the usual elbow branches.
    robot = Robot.ur5(elbow_limit=math.pi)
    tcp = tool_offset(program, config)
    if tcp is not None:
        robot = robot.with_tcp(tcp)
    robot = robot.to(device=dev)
    start = config.section("robot").get("start", UR5_HOME) if config is not None else UR5_HOME
    start_q = torch.as_tensor(start, dtype=torch.float64, device=dev)
    if start_q.shape != (robot.dof,):
        raise ConfigError(f"[robot] start must list {robot.dof} joint values", path=config.path if config else None)
    if sdf is not None:
        sdf = sdf.to(device=dev)
        centers, radii = robot.spheres(start_q)
        clearance = sdf.query(centers)[0] - radii
        worst = int(clearance.argmin())
        if float(clearance[worst]) < 0:
            raise InfeasibleError(f"the start configuration is in collision: a sphere on "
                                  f"{robot.sphere_link_names[worst]} is {-float(clearance[worst]) * 1000:.1f} mm "
                                  f"inside an obstacle of {scene.name}")
    ctx = SkillContext(robot=robot, scene=scene, sdf=sdf, task=task, device=dev,
                       generator=torch.Generator().manual_seed(0))
    from spidp.skills.opaque import Opaque
    shadow = ShadowProgram.build(program, params, skills, table, ctx, Opaque(),
                                 statement_options(program, config, Path.cwd()), mapped=mapped)
    objs = plugins.objectives()
    w = dict(DEFAULT_WEIGHTS)
    if config is not None:
        w.update({k: float(v) for k, v in config.section("objective").items()})
    w.update(weights or {})
    unknown = sorted(set(w) - set(objs))
    if unknown:
        raise ConfigError(f"unknown objective {unknown[0]!r}", notes=[f"available objectives: {', '.join(sorted(objs))}"])
    opt = dict(config.section("optimizer")) if config is not None else {}
    opt.update(optimizer_overrides or {})
    try:
        optimizer = OptimizerConfig(**opt)
    except TypeError as exc:
        raise ConfigError(f"[optimizer]: {exc}", notes=["keys: iterations, lr, patience, starts, seed"]) from None
    return Job(program, params, free, shadow, start_q, w, {n: o.function for n, o in objs.items()}, optimizer, scene)
