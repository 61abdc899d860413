"""The plugin API for objectives (stable path): an objective is ``objective(traj, ctx) -> (K,)``,
a differentiable loss per start, over the predicted ``ProgramTrajectory`` (``segments``: the
``SkillOutput``s, ``statements``, ``durations``/``starts`` (K, S), ``cycle_time``, ``success``,
``times()``) and the ``SkillContext``; ``RegisterObjective`` is the ``register`` callback of
``spidp_register_objectives``. The implementation lives in ``spidp.shadow.program`` and
``spidp.shadow.objectives``. Importing this module imports torch."""
from spidp.plugins.hookspecs import RegisterObjective  # noqa: F401
from spidp.shadow.objectives import Objective  # noqa: F401
from spidp.shadow.program import ProgramTrajectory  # noqa: F401

__all__ = ["Objective", "ProgramTrajectory", "RegisterObjective"]
