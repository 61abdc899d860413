"""Run a job's program on a judge from the state the output check starts from.

The output check (``spidp.app.run.check_output``) certifies a program with the job's robot (TCP
and tool), scene, ``[task]``, start configuration (``[robot] start`` or the home pose) and the
config's ``[skills.map]``; a judge run of the same program must start from the same state, or
the two judge different programs (a mapped spiral def that the judge does not know is no search
at all). ``judge`` takes all of it from the job, the task's noise from the seed.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from spidp.lang import ir
from .callmap import CallMap
from .core import Execution, ExecutorConfig, execute
from .mujoco import execute_mujoco

JUDGES = ("kinematic", "mujoco")


def job_mapping(job: Any) -> CallMap:
    """The config's ``[skills.map]`` as the output check gets it."""
    return CallMap.from_skills({n: s for n, s in job.skills.items() if n in job.mapped})


def judge(job: Any, program: ir.Program | None = None, executor: str = "kinematic", seed: int = 0,
          config: ExecutorConfig | None = None) -> Execution:
    """One run of ``program`` (default: the job's own) on the kinematic judge or MuJoCo (``executor``)
    with the job's robot, scene, task, start configuration and mapping; ``config`` defaults to
    going on after a failed statement (``stop_on_failure=False``), as the experiments run."""
    if executor not in JUDGES:
        raise ValueError(f"unknown judge {executor!r} (known: {', '.join(JUDGES)})")
    world = job.world()
    kwargs = dict(seed=seed, robot=world.robot, start_q=np.asarray(world.start_q.detach().cpu(), dtype=float),
                  config=config or ExecutorConfig(stop_on_failure=False), mapping=job_mapping(job))
    program = job.program if program is None else program
    if executor == "mujoco":
        return execute_mujoco(program, world.scene, dict(world.task), **kwargs)
    return execute(program, world.scene, dict(world.task), **kwargs)
