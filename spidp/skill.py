"""The plugin API for shadow skills (stable path): ``ShadowSkill`` (and ``LazySkill``, a skill
imported on first use), ``hold`` and the types a skill's ``forward`` sees, the ``register``
callback of ``spidp_register_skills``, and the ``[task]`` table's shared keys (``object_name``,
``SKILL_TASK_DEFAULTS``). Torch-free: a plugin module that only registers skills stays fast to
import. The arm and IK are in ``spidp.robot``, time laws and planning in ``spidp.motion``. The
implementation lives in ``spidp.shadow.skill``."""
from spidp.params.task import SKILL_TASK_DEFAULTS, object_name  # noqa: F401
from spidp.plugins.hookspecs import RegisterSkill  # noqa: F401
from spidp.shadow.skill import (  # noqa: F401
    Args, LazySkill, RobotState, ShadowSkill, SkillContext, SkillOutput, Statement, hold)

__all__ = ["Args", "LazySkill", "RegisterSkill", "RobotState", "SKILL_TASK_DEFAULTS", "ShadowSkill", "SkillContext",
           "SkillOutput", "Statement", "hold", "object_name"]
