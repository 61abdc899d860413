"""MuJoCo as a second, independent judge of a program (docs/executor-mujoco.md).

The statement semantics (which call does what, IR evaluation, via-point blocks, blends, time laws)
are spidp.executor's; motion, contact, friction and success come from MuJoCo. Needs the ``sim``
extra (``pip install spidp[sim]``): mujoco is imported only when a world is built.
"""
from .config import MujocoConfig
from .run import execute_mujoco
from .world import MujocoWorld, Realisation

__all__ = ["MujocoConfig", "MujocoWorld", "Realisation", "execute_mujoco"]
