"""Functions of a program that stand for a skill when it is executed: a user def mapped to
``SpiralSearch``, gripper IO mapped to ``Grasp`` / ``Release``.

Two sources, merged by ``CallMap.build``:

- the task (``[task]`` of the scene), as spidp.executor always read it:
  ``spiral_search = "NAME"`` or ``{ function = "NAME", radius = 0, pitch = 1, step = 2 }``
  (argument positions of max radius, pitch and the angle step per servo cycle; the default
  fits ``spiral_search(max_radius, pitch, step, depth_gain)``): that def is run as a spiral
  search with its own angle step and the force of the active ``force_mode``; and
  ``gripper_output`` (default 0) / ``gripper_close_value`` (default true): the digital outputs
  (``set_standard_digital_out`` and its siblings) on that pin close and open the gripper;
- the transpiler config's ``[skills.map]`` (``spidp.shadow.mapping``): a function mapped to a
  skill, with the ``when`` conditions on its literal arguments that select a case, ``args``
  (function parameter -> skill slot) and ``fixed`` slot values. Pass the job's wrappers
  (``CallMap.from_skills``: the ``MappedSkill`` objects of ``mapped_skills``) or the config
  (``CallMap.from_config``).

A config case wins over the task's IO pin for the function it names; the task's spiral def keeps
its servo semantics (angle step, force from ``force_mode``), which describe what the def does on
the controller.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping

from spidp.lang import ir
from spidp.plugins.manager import skills as registered
from spidp.shadow.mapping import _matches, mapped_skills

IO_CALLS = ("set_standard_digital_out", "set_digital_out", "set_tool_digital_out", "set_configurable_digital_out")
DEFAULT_SPIRAL_ARGS = {"radius": 0, "pitch": 1, "step": 2}   # spiral_search(max_radius, pitch, step, depth_gain)


@dataclass(frozen=True)
class MappedCase:
    skill: str                                          # the skill the call runs as
    when: dict[str, Any] = field(default_factory=dict)  # function parameter -> literal selecting this case
    rename: dict[str, str] = field(default_factory=dict)  # function parameter -> skill slot
    fixed: dict[str, Any] = field(default_factory=dict)   # skill slot -> value

    def matches(self, values: Mapping[str, Any]) -> bool:
        return all(name in values and _matches(values[name], want) for name, want in self.when.items())


@dataclass(frozen=True)
class MappedFunction:
    name: str
    params: tuple[str, ...]                             # formal parameters in order
    cases: tuple[MappedCase, ...]
    defaults: dict[str, Any] = field(default_factory=dict)
    servo_spiral: dict[str, int] | None = None          # the task's spiral def: argument positions

    def case_for(self, values: Mapping[str, Any]) -> MappedCase | None:
        merged = {**self.defaults, **values}
        return next((c for c in self.cases if c.matches(merged)), None)


class CallMap(dict):
    """Function name -> ``MappedFunction``."""

    @property
    def inlined_never(self) -> frozenset[str]:
        """Names that run as one statement even where the program defines them (not inlined)."""
        return frozenset(self)

    @classmethod
    def from_task(cls, task: Mapping[str, Any]) -> "CallMap":
        out = cls()
        spiral = task.get("spiral_search")
        if isinstance(spiral, str):
            spiral = {"function": spiral}
        if isinstance(spiral, dict):
            spec = dict(DEFAULT_SPIRAL_ARGS)
            spec.update({k: int(v) for k, v in spiral.items() if k in DEFAULT_SPIRAL_ARGS})
            name = str(spiral.get("function", "spiral_search"))
            out[name] = MappedFunction(name, (), (MappedCase("SpiralSearch"),), servo_spiral=spec)
        pin = int(task.get("gripper_output", 0))
        close = bool(task.get("gripper_close_value", True))
        for name in IO_CALLS:
            out[name] = MappedFunction(name, ("n", "b"), (MappedCase("Grasp", {"n": pin, "b": close}),
                                                          MappedCase("Release", {"n": pin, "b": not close})))
        return out

    @classmethod
    def from_skills(cls, wrappers: Mapping[str, Any]) -> "CallMap":
        """From ``spidp.shadow.mapping.MappedSkill`` wrappers (function name -> wrapper)."""
        out = cls()
        for name, w in wrappers.items():
            params = tuple(s.name for s in w.signatures[0].slots)
            cases = tuple(MappedCase(c.skill_name, dict(c.when), dict(c.rename), dict(c.fixed)) for c in w.cases)
            out[name] = MappedFunction(name, params, cases, dict(getattr(w, "defaults", {})))
        return out

    @classmethod
    def from_config(cls, program: ir.Program, config) -> "CallMap":
        """From the config's ``[skills.map]`` (ConfigError for a bad table, as the transpiler gives)."""
        _, wrappers = mapped_skills(program, config, {n: reg.skill for n, reg in registered().items()})
        return cls.from_skills(wrappers)

    @classmethod
    def build(cls, task: Mapping[str, Any], mapping: "Mapping[str, Any] | None" = None) -> "CallMap":
        """The task's mappings with ``mapping`` (a CallMap, or ``MappedSkill`` wrappers) on top;
        the task's spiral def keeps its servo semantics."""
        out = cls.from_task(task)
        extra = mapping if isinstance(mapping, CallMap) else cls.from_skills(mapping or {})
        for name, fn in extra.items():
            old = out.get(name)
            out[name] = fn if old is None or old.servo_spiral is None else old
        return out

