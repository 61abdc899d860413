"""Wall and CPU time of the commands that have nothing to optimize, each as a fresh subprocess.

``--version``, ``--help``, ``--list-plugins``, ``--list-params`` and ``--iterations 0`` must not
import torch or trimesh (issue 9, target <= 0.3 s each). Each command runs ``--repeats`` times
in a new process (after one warm-up run that fills the Lark parser cache and the bytecode
cache); the median and the minimum of the wall time and of the CPU time (user + system, which a
busy machine inflates less) are printed with the load average, and a final JSON line holds them
plus whether torch or trimesh was imported (checked in a separate process that runs the same
command in-process).

The commands run with compiled bytecode, as an installed spidp has it (pip compiles it at
install; an editable install writes it on the first run): a bytecode cache of their own in a
temporary folder (``PYTHONPYCACHEPREFIX``), whatever ``PYTHONDONTWRITEBYTECODE`` says. With
``--no-bytecode`` they run with ``PYTHONDONTWRITEBYTECODE=1`` and no cache, compiling every spidp
module from source on every start (measured at load average 10: 0.09 s more CPU time for
``--list-params``, 0.02 s for ``--version``).

Run: .venv/bin/python bench/cli.py [--repeats R] [--no-bytecode] [--smoke]

``--smoke``: one timed run per command (the test suite's run, seconds).
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"

_PROBE = """
import sys
from spidp.app.cli import main
try:
    main(sys.argv[1:])
except SystemExit:
    pass
print("HEAVY=" + ",".join(m for m in ("torch", "trimesh") if m in sys.modules), file=sys.stderr)
"""


def commands(out_dir: Path) -> dict[str, list[str]]:
    script = str(EXAMPLES / "peg_in_hole.script")
    return {
        "version": ["--version"],
        "help": ["--help"],
        "list_plugins": ["--list-plugins"],
        "list_params": [script, "--config", str(EXAMPLES / "peg_in_hole.script.toml"), "--list-params"],
        "iterations_0": [script, "--iterations", "0", "-o", str(out_dir / "out.script")],
    }


def _time(args: list[str], env: dict[str, str]) -> tuple[float, float]:
    """(wall s, CPU s) of one run; the CPU time is the child's user + system time."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "spidp.app.cli", *args], check=True, stdout=subprocess.DEVNULL,
                   stderr=subprocess.DEVNULL, env=env)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def _env(tmp: Path, bytecode: bool) -> dict[str, str]:
    """The children's environment: their own bytecode cache under ``tmp``, or none at all."""
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONDONTWRITEBYTECODE", "PYTHONPYCACHEPREFIX")}
    if bytecode:
        env["PYTHONPYCACHEPREFIX"] = str(tmp / "pycache")
    else:
        env["PYTHONDONTWRITEBYTECODE"] = "1"
    return env


def _heavy(args: list[str]) -> list[str]:
    run = subprocess.run([sys.executable, "-c", _PROBE, *args], capture_output=True, text=True)
    line = next((ln for ln in run.stderr.splitlines() if ln.startswith("HEAVY=")), "HEAVY=?")
    return [m for m in line.split("=", 1)[1].split(",") if m]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=None, help="timed runs per command (default 5, smoke 1)")
    ap.add_argument("--no-bytecode", action="store_true",
                    help="run the commands without a bytecode cache (every module compiled on every start)")
    ap.add_argument("--smoke", action="store_true", help="one timed run per command (seconds)")
    args = ap.parse_args()
    repeats = args.repeats or (1 if args.smoke else 5)
    bytecode = not args.no_bytecode
    results: dict[str, dict] = {}
    load = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as tmp:
        env = _env(Path(tmp), bytecode)
        for name, argv in commands(Path(tmp)).items():
            _time(argv, env)                              # warm-up: Lark cache, bytecode cache, file system cache
            wall, cpu = zip(*(_time(argv, env) for _ in range(repeats)))
            heavy = _heavy(argv)
            results[name] = {"median_s": round(statistics.median(wall), 3), "min_s": round(min(wall), 3),
                             "cpu_median_s": round(statistics.median(cpu), 3), "cpu_min_s": round(min(cpu), 3),
                             "imports": heavy}
            print(f"{name:14s} wall median {statistics.median(wall):.3f} s  min {min(wall):.3f} s   "
                  f"cpu median {statistics.median(cpu):.3f} s  min {min(cpu):.3f} s   "
                  f"heavy imports: {', '.join(heavy) or 'none'}")
    load = max(load, os.getloadavg()[0])
    print(f"(python {sys.version.split()[0]}, {os.cpu_count()} cpus, load average up to {load:.1f}, "
          f"{'with' if bytecode else 'without'} bytecode; target <= 0.3 s each)")
    print(json.dumps({"commands": results, "bytecode": bytecode, "load_average": round(load, 2),
                      "max_median_s": max(r["median_s"] for r in results.values()),
                      "max_cpu_median_s": max(r["cpu_median_s"] for r in results.values()),
                      "heavy_imports": sorted({m for r in results.values() for m in r["imports"]})}))


if __name__ == "__main__":
    main()
