"""The façade of the public API: ``spidp.load_job(path, options)`` returns a ``LoadedJob``.

A ``LoadedJob`` holds the checked ``Job`` record (``spidp.app.job``: its fields read through,
``job.free``, ``job.params``) and, built once on demand, its ``World`` (``spidp.app.world``);
``optimize()`` runs SPI-DP (``spidp.app.run``) and returns a ``JobResult`` whose ``write()``
commits every output together. It sits above everything it drives, so the record, the world and
the run never import it back.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Mapping

import torch

from spidp.app.job import Job, JobOptions, read_job
from spidp.app.result import JobResult, unchanged
from spidp.app.run import run_job
from spidp.app.world import World, build_world
from spidp.lang.diagnostics import SpidpError
from spidp.planner.scene import load_scene
from spidp.planner.sdf import SDF
from spidp.planner.threads import cpu_threads
from spidp.shadow.objectives import evaluate


class LoadedJob:
    """One job with its world (see the module docstring)."""

    def __init__(self, job: Job, world: World | None = None) -> None:
        self.job = job
        self._world = world

    def __getattr__(self, name: str) -> Any:
        return getattr(self.job, name)        # the record's fields and properties

    def world(self) -> World:
        """The scene, robot, tool, start state and shadow program (built once, on demand)."""
        if self._world is None:
            with self.job.progress.phase("build the scene, SDF, robot and shadow program"):
                self._world = build_world(self.job)
        return self._world

    def optimize(self) -> JobResult:
        """Run SPI-DP (or write the program back unchanged when there is nothing to do)."""
        if not self.job.will_optimize:
            return unchanged(self.job)
        return run_job(self.job, self.world())

    def objective(self, values: Mapping[str, Any]):
        """The job's weighted objective (K,) and its terms for K candidate values of the free
        parameters (name -> (K, size) values), without gradients and with one torch thread, as
        the optimizer evaluates it: what another search method (CMA-ES, random search) compares."""
        world = self.world()
        vals = {name: torch.as_tensor(v, dtype=torch.float64, device=world.start_q.device) for name, v in values.items()}
        k = next(iter(vals.values())).shape[0] if vals else 1
        with torch.no_grad(), cpu_threads(1 if world.start_q.device.type == "cpu" else None):
            traj = world.shadow.forward(vals, world.start_q.expand(k, -1))
            return evaluate(traj, world.shadow.ctx, self.job.weights, world.objectives)


def build_scene_caches(scenes: list[Path]) -> None:
    """Build and cache the SDF of every scene (``spidp.planner.sdf``, cached on disk by content),
    so that many jobs, in turn or as Ray tasks, read one cache; a scene that cannot be loaded is
    left to the job that uses it to report."""
    for scene in scenes:
        try:
            SDF.build(load_scene(scene))
        except SpidpError:
            continue


def load_job(path: str | os.PathLike, options: JobOptions | None = None, *, text: str | None = None) -> LoadedJob:
    """Read, build and check the whole job for the program at ``path`` (``spidp.app.job.read_job``)
    and, when it will optimize, its world, so a bad scene or a start in collision is found before
    the first iteration. With ``text`` the program is that text instead of the file's."""
    loaded = LoadedJob(read_job(path, options, text=text))
    if loaded.job.will_optimize:
        loaded.world()
    return loaded
