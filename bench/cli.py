"""Wall time of the commands that have nothing to optimize, each as a fresh subprocess.

``--version``, ``--help``, ``--list-plugins``, ``--list-params`` and ``--iterations 0`` must not
import torch or trimesh (issue 9, target <= 0.3 s each). Each command runs ``--repeats`` times
in a new process (after one warm-up run that fills the Lark parser cache); the median is
printed, and a final JSON line holds every median plus whether torch or trimesh was imported
(checked in a separate process that runs the same command in-process).

Run: .venv/bin/python bench/cli.py [--repeats R] [--smoke]

``--smoke``: one timed run per command (the test suite's run, seconds).
"""
from __future__ import annotations

import argparse
import json
import os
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


def _time(args: list[str]) -> float:
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "spidp.app.cli", *args], check=True, stdout=subprocess.DEVNULL,
                   stderr=subprocess.DEVNULL)
    return time.perf_counter() - t0


def _heavy(args: list[str]) -> list[str]:
    run = subprocess.run([sys.executable, "-c", _PROBE, *args], capture_output=True, text=True)
    line = next((ln for ln in run.stderr.splitlines() if ln.startswith("HEAVY=")), "HEAVY=?")
    return [m for m in line.split("=", 1)[1].split(",") if m]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=None, help="timed runs per command (default 5, smoke 1)")
    ap.add_argument("--smoke", action="store_true", help="one timed run per command (seconds)")
    args = ap.parse_args()
    repeats = args.repeats or (1 if args.smoke else 5)
    env_note = f"python {sys.version.split()[0]}, {os.cpu_count()} cpus"
    results: dict[str, dict] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, argv in commands(Path(tmp)).items():
            _time(argv)                                   # warm-up: Lark cache, file system cache
            times = [_time(argv) for _ in range(repeats)]
            heavy = _heavy(argv)
            results[name] = {"median_s": round(statistics.median(times), 3), "min_s": round(min(times), 3),
                             "imports": heavy}
            print(f"{name:14s} median {statistics.median(times):.3f} s  min {min(times):.3f} s  "
                  f"heavy imports: {', '.join(heavy) or 'none'}")
    print(f"({env_note}; target <= 0.3 s each)")
    print(json.dumps({"commands": results,
                      "max_median_s": max(r["median_s"] for r in results.values()),
                      "heavy_imports": sorted({m for r in results.values() for m in r["imports"]})}))


if __name__ == "__main__":
    main()
