"""Jobs as Ray tasks: a local Ray that spidp starts and stops itself, or an existing cluster.

Each program is one task that declares its resources (CPU threads, a GPU with ``--device
cuda``), sets torch's thread count to them and runs the job (``spidp.app.batch.transpile_one``);
the task returns the outcome with the bytes of every output, and this process commits them, so
a worker that dies (Ray retries the task, ``max_retries``) never leaves a file behind. Seeds
belong to each job, so results do not depend on which worker ran what. Before the tasks start,
every scene's SDF is built here once: tasks on this machine read it from the shared on-disk cache
(``$SPIDP_CACHE_DIR``, memory-mapped) instead of building it again. Ctrl-C cancels the
outstanding tasks and keeps what finished.

Ray is the optional extra ``spidp[ray]``; without it ``--jobs 1`` works and ``--jobs N`` says
how to install it. Pitfalls handled here (measured with ray 2.61): the local instance gets its
own short temp folder (Unix socket paths are limited) and a private auth token (Ray would write
``~/.ray`` otherwise), it never attaches to another cluster by accident (``address="local"``),
and a resource request no node can meet is refused up front instead of waiting forever.
"""
from __future__ import annotations

import logging
import os
import secrets
import shutil
import signal
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from typing import Any, Callable

from spidp.app.batch import Outcome, commit_outcome, heavy, transpile_one
from spidp.app.job import JobOptions, scene_path_of
from spidp.lang.diagnostics import EXIT_INTERRUPTED, SpidpError

EXIT_WORKER_DIED = 1
MAX_RETRIES = 2
Runner = Callable[[Path, JobOptions, bool], Outcome]


def import_ray(jobs: int):
    try:
        import ray   # ray: an optional extra (spidp[ray]); only --jobs N or --ray-address load it
    except ImportError:
        raise SpidpError(f"--jobs {jobs} runs the programs as Ray tasks, and Ray is not installed",
                         notes=["pip install 'spidp[ray]'  (or run with --jobs 1)"]) from None
    return ray


class RaySession:
    """A connection to Ray for one command: a private local instance (started and stopped here)
    or an existing cluster at ``address`` (left running)."""

    def __init__(self, workers: int, address: str | None = None, gpus: int = 0) -> None:
        self.ray = import_ray(workers)
        self.workers, self.address, self.gpus = workers, address, gpus
        self.temp_dir: str | None = None

    def __enter__(self) -> "RaySession":
        ray = self.ray
        os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
        quiet = dict(include_dashboard=False, logging_level=logging.WARNING, log_to_driver=False)
        if self.address:
            try:
                ray.init(address=self.address, logging_level=logging.WARNING, log_to_driver=False)
            except Exception as exc:  # ConnectionError, AuthenticationError, ...
                raise SpidpError(f"cannot connect to the Ray cluster at {self.address}: {exc}",
                                 notes=["start one with: ray start --head"]) from None
        else:
            os.environ.setdefault("RAY_AUTH_TOKEN", secrets.token_hex(32))
            self.temp_dir = tempfile.mkdtemp(prefix="spidp-ray-", dir="/tmp")
            ray.init(address="local", num_cpus=self.workers, num_gpus=self.gpus,
                     object_store_memory=256 * 2**20, _temp_dir=self.temp_dir, **quiet)
        return self

    def __exit__(self, *exc: Any) -> None:
        self.ray.shutdown()
        if self.temp_dir is not None:
            shutil.rmtree(self.temp_dir, ignore_errors=True)

    def require(self, cpus: float, gpus: float) -> None:
        have = self.ray.cluster_resources()
        if have.get("CPU", 0) < cpus or have.get("GPU", 0) < gpus:
            want = f"{cpus:g} CPU" + (f" and {gpus:g} GPU" if gpus else "")
            raise SpidpError(f"no Ray node can run a task that needs {want}: the cluster has "
                             f"{have.get('CPU', 0):g} CPU and {have.get('GPU', 0):g} GPU",
                             notes=["--device cuda needs a node with a GPU"] if gpus else [])


def _task(runner: Runner, path: Path, options: JobOptions, want_diff: bool, threads: int) -> Outcome:
    """The body of one Ray task: torch's threads set to what the task declared, then the job."""
    import torch   # torch: the command itself does not need it, a task that runs a job does
    torch.set_num_threads(threads)
    outcome = runner(path, options, want_diff)
    ctx = __import__("ray").get_runtime_context()
    return replace(outcome, worker=f"ray node {ctx.get_node_id()[:8]} pid {os.getpid()}")


def prebuild_scenes(paths: list[Path], options: Callable[[Path], JobOptions]) -> list[Path]:
    """Build the SDF of every scene the jobs use, once, into the on-disk cache they all read.
    A job whose scene cannot be found or loaded is left to report it itself."""

    scenes: list[Path] = []
    for path in paths:
        try:
            scene = scene_path_of(path, options(path))
        except SpidpError:
            continue
        if scene is not None and scene not in scenes:
            scenes.append(scene)
    heavy().build_scene_caches(scenes)
    return scenes


def run_on_ray(paths: list[Path], options: Callable[[Path], JobOptions], want_diff: bool,
               done: Callable[[Outcome], None], jobs: int, address: str | None = None,
               device: str = "cpu", threads: int = 1, runner: Runner = transpile_one) -> list[Outcome]:
    """Run every program as a Ray task, at most ``jobs`` at a time; ``done`` sees each outcome
    when it is committed. Returns the outcomes in the order of ``paths``."""
    gpus = 1 if str(device).startswith("cuda") else 0
    local_gpus = _local_gpus() if gpus and not address else 0
    prebuild_scenes(paths, options)
    outcomes: dict[int, Outcome] = {}
    with RaySession(jobs * threads, address, local_gpus) as session:
        session.require(threads, gpus)
        ray = session.ray
        remote = ray.remote(_task).options(num_cpus=threads, num_gpus=gpus, max_retries=MAX_RETRIES)
        queue = list(enumerate(paths))
        running: dict[Any, int] = {}
        previous = signal.signal(signal.SIGINT, signal.default_int_handler)
        started: dict[int, float] = {}
        try:
            while queue or running:
                while queue and len(running) < jobs:
                    i, path = queue.pop(0)
                    running[remote.remote(runner, path, options(path), want_diff, threads)] = i
                    started[i] = time.perf_counter()
                ready, _ = ray.wait(list(running), num_returns=1, timeout=1.0)
                for ref in ready:
                    i = running.pop(ref)
                    outcomes[i] = commit_outcome(_collect(ray, ref, paths[i], time.perf_counter() - started[i]))
                    done(outcomes[i])
        except KeyboardInterrupt:
            for ref in running:
                ray.cancel(ref, force=True)
            for i in list(running.values()) + [i for i, _ in queue]:
                outcomes[i] = Outcome(paths[i], EXIT_INTERRUPTED, error=f"{paths[i]}: interrupted; nothing was written",
                                      result_line="interrupted")
        finally:
            signal.signal(signal.SIGINT, previous)
    return [outcomes[i] for i in range(len(paths))]


def _collect(ray, ref, path: Path, seconds: float) -> Outcome:
    from ray import exceptions as rex   # ray: loaded by import_ray already, an optional extra
    try:
        return ray.get(ref)
    except rex.RayTaskError as exc:   # a bug inside the job: its traceback is the message
        return Outcome(path, EXIT_WORKER_DIED, error=f"{path}: error: the job failed: {exc.cause!r}",
                       seconds=seconds, result_line=f"failed: {exc.cause!r}")
    except rex.RayError as exc:       # the worker died on every attempt
        return Outcome(path, EXIT_WORKER_DIED,
                       error=f"{path}: error: its Ray worker died {MAX_RETRIES + 1} times: {type(exc).__name__}",
                       seconds=seconds, result_line="worker died")


def _local_gpus() -> int:
    import torch   # torch: only a command that asks for GPUs counts them
    return torch.cuda.device_count()
