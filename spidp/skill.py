"""The plugin API for shadow skills (stable path): ``ShadowSkill``, ``hold`` and the types a
skill's ``forward`` sees. The implementation lives in ``spidp.shadow.skill``."""
from spidp.shadow.skill import (  # noqa: F401
    Args, RobotState, ShadowSkill, SkillContext, SkillOutput, Statement, hold)

__all__ = ["Args", "RobotState", "ShadowSkill", "SkillContext", "SkillOutput", "Statement", "hold"]
