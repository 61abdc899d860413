"""Run a program on the MuJoCo world with the shared statement semantics."""
from __future__ import annotations

from spidp.lang import ir
from spidp.params.defaults import HOME_Q
from ..core import Execution, ExecutorConfig, default_robot, run_program, task_of
from .config import MujocoConfig
from .world import MujocoWorld


def execute_mujoco(program: ir.Program, scene=None, task: dict | None = None, seed: int = 0, robot=None,
                   start_q=HOME_Q, dt: float = 0.008, config: ExecutorConfig | None = None,
                   mujoco: MujocoConfig | None = None, mapping=None) -> Execution:
    """Run one cycle of ``program`` in MuJoCo, the task's noise drawn from ``seed`` (as
    ``spidp.executor.execute`` draws it); sampled every ``dt`` (UR: 125 Hz). ``config`` holds the
    interpreter's settings (IK, ``stop_on_failure``, ``max_time``; its collision-check fields are
    the kinematic world's and unused here), ``mujoco`` the simulator's. ``Execution.world`` is the
    run's ``Realisation`` (the draws, and where the task object went)."""
    config = config or ExecutorConfig()
    task = task_of(scene, task)
    robot = robot or default_robot()
    backend = MujocoWorld(robot, start_q, scene, task, seed, dt, mujoco)
    return run_program(program, backend, robot, start_q, task, scene, config, mapping, seed)[0]
