"""Programs per minute with one worker and with two: a batch of programs, serial and on Ray.

The batch: every shipped example (examples/*.spi, examples/*.script), the engine-block program
(bench/experiments/data/engine_block.spi) and the variants of bench/tuning.py (the engine-block
program with three other initial-value seeds, the examples with moved targets), each with the
config next to it, with the SPI-DP iterations of that config (20-30: what ``spidp-transpile``
would run; ``--iterations N`` for all), nothing written. ``--jobs 1`` runs them in
this process (``spidp.app.batch.run_serial``), ``--jobs 2`` as Ray tasks on a local Ray that
spidp starts and stops (``spidp.app.scale.run_on_ray``; its start and stop are part of the wall
time, and measured alone too). Before either, every scene's SDF is built into the on-disk cache
(``spidp.app.scale.prebuild_scenes``), so both read it the same way. ``--repeats R`` alternates
the two R times and reports medians. The results of the two runs are compared (same objective
for every program). It takes minutes. ``--smoke`` is the test suite's run (seconds, Ray's start
included): the same steps on the two one-move programs of bench/data/scale/ (no scene) at two
iterations (tests/test_scale.py checks the Ray machinery itself on tiny programs).

Peak memory: the serial run's is this process's peak resident set (``ru_maxrss``) after it; a
Ray worker's is its own peak, from each outcome. This process's CPU seconds per wall second are
printed for each run: above 1, the serial run already kept both cores busy part of the time. The load average is printed before and after
each run: on a shared machine, other work takes cores from both.

After each Ray run the same batch runs in ``--workers`` plain Python processes at once, no Ray
(``plain_processes``): the speed-up this machine gives two busy processes at all, so the Ray
figure can be read against it.

    .venv/bin/python bench/scale.py [--iterations N] [--repeats R] [--workers N] [--smoke]
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "bench" / "data" / "scale"   # the smoke batch: two one-move programs, no scene


def batch_programs(smoke: bool = False) -> list[Path]:
    if smoke:
        return sorted(SMOKE.glob("*.script"))
    sys.path.insert(0, str(ROOT / "bench"))
    import tuning   # bench/tuning.py: the shipped programs and the held-out variants

    return tuning.shipped_programs() + [p for p, _ in tuning.variants()]


def run(paths: list[Path], jobs: int, iterations: int | None) -> dict:
    from spidp.app import batch
    from spidp.app.programs import options_for
    from spidp.app.job import JobOptions

    base = JobOptions(iterations=iterations, write_program=False)

    def options(path: Path) -> JobOptions:
        return options_for(path, base, several=True)

    def done(o) -> None:
        print(f"  --jobs {jobs}: {o.path.name}: exit {o.exit_code}, {o.seconds:.1f} s, {o.worker}", file=sys.stderr)

    import resource

    load = os.getloadavg()[0]
    cpu0 = resource.getrusage(resource.RUSAGE_SELF)
    t0 = time.perf_counter()
    if jobs == 1:
        outcomes = batch.run_serial(paths, options, False, done)
    else:
        from spidp.app.scale import run_on_ray
        outcomes = run_on_ray(paths, options, False, done, jobs=jobs)
    wall = time.perf_counter() - t0
    cpu1 = resource.getrusage(resource.RUSAGE_SELF)
    if jobs == 1:
        peaks = {"in-process": cpu1.ru_maxrss / 1024.0}
    else:
        peaks = {}
        for o in outcomes:
            peaks[o.worker] = max(peaks.get(o.worker, 0.0), o.peak_rss_mb)
    return {"jobs": jobs, "wall_s": wall, "programs_per_minute": 60.0 * len(paths) / wall,
            "failed": [str(o.path) for o in outcomes if not o.ok],
            "objectives": [o.metrics.get("objective_after") for o in outcomes],
            "peak_rss_mb_per_worker": max(peaks.values(), default=0.0), "workers_seen": len(peaks),
            # CPU seconds of this process per wall second: above 1, the serial run already used both cores
            "driver_cpu_per_wall": (cpu1.ru_utime + cpu1.ru_stime - cpu0.ru_utime - cpu0.ru_stime) / wall,
            "load_before": load, "load_after": os.getloadavg()[0]}


def plain_processes(paths: list[Path], workers: int, iterations: int | None, smoke: bool = False) -> float:
    """Wall time of ``workers`` independent Python processes (no Ray), process i running every
    workers-th program serially: what this machine gives two busy processes, the ceiling for
    any scheduler (their start, imports included, is in the time as Ray's is)."""
    import subprocess

    extra = ([] if iterations is None else ["--iterations", str(iterations)]) + (["--smoke"] if smoke else [])
    t0 = time.perf_counter()
    procs = [subprocess.Popen([sys.executable, __file__, "--part", f"{i}/{workers}", *extra]) for i in range(workers)]
    if any(p.wait() for p in procs):
        raise SystemExit("a plain process failed")
    return time.perf_counter() - t0


def run_part(part: str, iterations: int | None, smoke: bool = False) -> None:
    """``--part I/N``: programs I, I+N, ... in this process (``plain_processes``)."""
    from spidp.app import batch
    from spidp.app.programs import options_for
    from spidp.app.job import JobOptions

    i, n = (int(x) for x in part.split("/"))
    base = JobOptions(iterations=iterations, write_program=False)
    batch.run_serial(batch_programs(smoke)[i::n], lambda p: options_for(p, base, several=True), False,
                     lambda o: None)


def ray_start_stop(jobs: int) -> float:
    """Wall time of starting and stopping the local Ray with no task (what ``--jobs N`` adds)."""
    from spidp.app.scale import run_on_ray

    t0 = time.perf_counter()
    run_on_ray([], lambda p: None, False, lambda o: None, jobs=jobs)
    return time.perf_counter() - t0


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--iterations", type=int, default=None, help="SPI-DP iterations per program (default: each program's config)")
    ap.add_argument("--repeats", type=int, default=1, help="alternate serial and Ray runs R times (medians)")
    ap.add_argument("--workers", type=int, default=2, help="Ray workers of the parallel run (default 2)")
    ap.add_argument("--smoke", action="store_true", help="two one-move programs at two iterations (seconds)")
    ap.add_argument("--part", default=None, help=argparse.SUPPRESS)   # one plain process's share
    args = ap.parse_args(argv)
    iterations = args.iterations if args.iterations is not None or not args.smoke else 2
    if args.part:
        run_part(args.part, iterations, args.smoke)
        return {}

    import torch  # noqa: F401  (imported before timing, as both runs need it)

    from spidp.app.job import JobOptions
    from spidp.app.programs import options_for
    from spidp.app.scale import prebuild_scenes

    paths = batch_programs(args.smoke)
    prebuild_scenes(paths, lambda p: options_for(p, JobOptions(), several=True))
    overhead = ray_start_stop(args.workers)
    runs: dict[int, list[dict]] = {1: [], args.workers: []}
    plain: list[float] = []
    for _ in range(args.repeats):
        for jobs in (1, args.workers):
            r = run(paths, jobs, iterations)
            runs[jobs].append(r)
            if jobs == args.workers:
                plain.append(plain_processes(paths, args.workers, iterations, args.smoke))
                print(f"{args.workers} plain processes (no Ray): {plain[-1]:.1f} s")
            print(f"--jobs {jobs}: {len(paths)} programs in {r['wall_s']:.1f} s = "
                  f"{r['programs_per_minute']:.2f} programs/min, peak {r['peak_rss_mb_per_worker']:.0f} MB "
                  f"per worker, this process {r['driver_cpu_per_wall']:.2f} CPU s per s, "
                  f"load {r['load_before']:.1f} -> {r['load_after']:.1f}")
    serial = statistics.median(r["wall_s"] for r in runs[1])
    parallel = statistics.median(r["wall_s"] for r in runs[args.workers])
    ceiling = serial / statistics.median(plain)
    same = all(r["objectives"] == runs[1][0]["objectives"] for rs in runs.values() for r in rs)
    summary = {"bench": "scale", "programs": [str(p.relative_to(ROOT)) for p in paths],
               "iterations": iterations, "repeats": args.repeats, "cpu_count": os.cpu_count(),
               "workers": args.workers, "ray_start_stop_s": overhead,
               "serial_wall_s": serial, "parallel_wall_s": parallel, "speedup": serial / parallel,
               "plain_processes_wall_s": statistics.median(plain), "plain_processes_speedup": ceiling,
               "programs_per_minute": {"1": 60.0 * len(paths) / serial,
                                       str(args.workers): 60.0 * len(paths) / parallel},
               "peak_rss_mb_per_worker": {"1": max(r["peak_rss_mb_per_worker"] for r in runs[1]),
                                          str(args.workers): max(r["peak_rss_mb_per_worker"]
                                                                 for r in runs[args.workers])},
               "same_results": same, "runs": runs}
    print(f"speed-up with {args.workers} workers: {summary['speedup']:.2f}x (Ray start and stop alone: "
          f"{overhead:.1f} s); {args.workers} plain processes without Ray: {ceiling:.2f}x; same results: {same}")
    print(json.dumps(summary))
    return summary


if __name__ == "__main__":
    main()
