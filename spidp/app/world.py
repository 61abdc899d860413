"""The heavy half of a job: scene, robot with its tool, start state and shadow program.

Built once per job (``build_world(job)``, by the façade ``spidp.app.api`` before the first
iteration), so that a bad scene, an unloadable tool mesh, an unknown arm or a start in collision
is reported before any work.
"""
from __future__ import annotations

import copy
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import torch

from spidp.app.job import Job
from spidp.lang.diagnostics import ConfigError, InfeasibleError, Problems
from spidp.params.defaults import HOME_Q
from spidp.params.schema import nearest
from spidp.params.task import held_at_start, known_task_keys, object_name, unknown_task_keys
from spidp.planner.lie import vec_to_pose
from spidp.planner.problem import PlannerConfig
from spidp.planner.robot import ELBOW_LIMIT, Robot
from spidp.planner.scene import load_scene
from spidp.planner.sdf import SDF
from spidp.planner.tool import Tool, tool_key_path
from spidp.plugins import manager as plugins
from spidp.shadow.program import ShadowProgram
from spidp.shadow.residual import load_residuals
from spidp.shadow.skill import SkillContext
from spidp.skills.gripper import OBJECTS
from spidp.skills.opaque import Opaque


@dataclass
class World:
    robot: Any                      # spidp.planner.robot.Robot with TCP and tool
    scene: Any                      # spidp.planner.scene.Scene or None
    sdf: Any
    start_q: torch.Tensor
    shadow: ShadowProgram
    objectives: dict[str, Any]
    task: dict[str, Any]
    skills: dict[str, Any]          # the job's skills, with this job's residual models
    tool: Any = None                # spidp.planner.tool.Tool or None
    notes: list[str] = field(default_factory=list)


def build_world(job: Job) -> World:
    dev = torch.device(job.options.device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError("--device cuda was given, but torch sees no CUDA device")
    skills = _with_residuals(job)
    scene, sdf = _scene(job)
    task = dict(scene.meta.get("task", {})) if scene is not None else {}
    if job.config is not None:
        task.update(job.config.section("task"))
    robot, tool, notes = _robot(job)
    robot = robot.to(device=dev)
    start = job.start if job.start is not None else HOME_Q
    if len(start) != robot.dof:
        raise job.config.error(f"[robot] start must list {robot.dof} joint values, got {len(start)}", "robot", "start")
    start_q = torch.as_tensor(start, dtype=torch.float64, device=dev)
    lo, hi = robot.lower.to(start_q), robot.upper.to(start_q)
    if bool(((start_q < lo) | (start_q > hi)).any()):
        j = int(((start_q < lo) | (start_q > hi)).nonzero()[0])
        raise _start_error(job, f"the start configuration is outside the joint limits of {robot.name}: joint {j + 1} "
                                f"is {float(start_q[j]):.4f} rad, limits [{float(lo[j]):.4f}, {float(hi[j]):.4f}]")
    held = _held_at_start(task, dev)
    if sdf is not None:
        sdf = sdf.to(device=dev)
        centers, radii = robot.spheres(start_q, held[1] if held else None)
        clearance = sdf.query(centers)[0] - radii
        worst = int(clearance.argmin())
        if float(clearance[worst]) < 0:
            raise _start_error(job, f"the start configuration is in collision: a sphere on "
                                    f"{robot.sphere_link_names[worst]} is {-float(clearance[worst]) * 1000:.1f} mm "
                                    f"inside an obstacle of {scene.name}")
    ctx = SkillContext(robot=robot, scene=scene, sdf=sdf, task=task, device=dev,
                       planner_config=_planner_config(job), waypoints=job.planner_settings.get("waypoints"), tolerance=job.tolerance,
                       generator=torch.Generator().manual_seed(0))
    shadow = ShadowProgram.build(job.program, job.params, skills, job.table, ctx, Opaque(), job.planned,
                                 mapped=job.mapped)
    if held:
        shadow.start_holding, shadow.start_attachment = held
    objectives = {n: o.function for n, o in plugins.objectives().items()}
    return World(robot, scene, sdf, start_q, shadow, objectives, task, skills, tool, notes)


def _start_error(job: Job, message: str) -> InfeasibleError:
    """An error about the start: at the config's ``[robot] start``, else at the program with a
    note that the default home pose was used."""
    if job.start is not None and job.config is not None:
        return job.config.error(message, "robot", "start", cls=InfeasibleError, value=True)
    home = ", ".join(f"{v:g}" for v in HOME_Q)
    return InfeasibleError(message, path=str(job.path),
                           notes=[f"no [robot] start was given, so the arm starts at spidp's home pose [{home}]; "
                                  f"give the joint values the program starts from as [robot] start in the config"])


def _held_at_start(task: dict, device) -> tuple[str, Any] | None:
    """The task object in the gripper before the program runs (name, attachment), or None."""
    if not held_at_start(task):
        return None
    name = object_name(task)
    if name not in OBJECTS:
        raise ConfigError(f"[task] object {name!r} is held at the start, but no such object is known",
                          notes=[f"known objects: {', '.join(sorted(OBJECTS))}"])
    return name, OBJECTS[name]().to(device=device, dtype=torch.float64)


def _with_residuals(job: Job) -> dict[str, Any]:
    """The job's skills, with copies carrying the config's ``[skills.residual]`` models (a model
    belongs to this job, not to the shared skill object)."""
    skills = dict(job.skills)
    residuals = job.config.section("skills").get("residual", {}) if job.config is not None else {}
    for name in residuals:
        if name in skills:
            skills[name] = copy.copy(skills[name])
    load_residuals(job.config, skills)
    return skills


def _scene(job: Job):
    if job.scene_file is None:
        return None, None
    doc = job.scene_file.document()
    scene = load_scene(job.scene_file.path, doc)
    extra = {k for s in job.skills.values() for k in getattr(s, "task_keys", {})}
    problems = Problems()
    for key in unknown_task_keys(scene.meta.get("task", {}), extra):
        problems.add(doc.error(f"[task] of the scene has no key {key!r}: no skill or executor reads it",
                               ("task", key), [nearest(key, known_task_keys(extra))]))
    problems.raise_any()
    return scene, SDF.build(scene)


def _robot(job: Job):
    """The arm (``Robot.ur(model)``, elbow limited to +-pi as UR recommends, so IK stays on the
    usual elbow branches) with the program's TCP and the tool on its flange."""
    robot = Robot.ur(job.robot_model, elbow_limit=ELBOW_LIMIT)
    tcp = None
    if job.tcp is not None:
        tcp = vec_to_pose(torch.tensor(job.tcp, dtype=torch.float64))
        robot = robot.with_tcp(tcp)
    tool, notes = _tool(job, tcp)
    if tool is not None:
        robot = robot.with_tool(tool)
    return robot, tool, notes


def _tool(job: Job, tcp: torch.Tensor | None):
    """The tool fixed to the flange: ``[robot.tool]`` of the config (or the scene); without one,
    a TCP offset stands for a tool of unknown shape, modelled as a capsule (and said so)."""
    if job.tool_table is not None:
        in_config = job.config is not None and "tool" in job.config.section("robot")
        scene = None if in_config else job.scene_file.document()

        def error(message: str, key: str | None = None) -> ConfigError:
            path = ("robot", "tool") + tool_key_path(key)
            if scene is not None:
                return scene.error(f"[robot.tool] {message}", path)
            return job.config.error(f"[robot.tool] {message}", *path)
        return Tool.from_table(job.tool_table, job.tool_base or Path.cwd(), error), []
    if tcp is not None and float(tcp[:3, 3].norm()) > 1e-6:
        tool = Tool.assumed_capsule(tcp)
        return tool, [tool.describe()]
    return None, []


def _planner_config(job: Job):
    known = {f.name for f in fields(PlannerConfig)}
    return PlannerConfig(**{k: v for k, v in job.planner_settings.items() if k in known})
