"""Side by side: this tree's planner and SPI-DP iteration benches against a base commit's.

The base commit is checked out into a temporary git worktree (removed at the end); the benches
then run in separate processes, alternating base and head round by round (base, head, head, base,
...: each side goes first equally often), with the same options and one torch thread
(``OMP_NUM_THREADS=1``, ``MKL_NUM_THREADS=1``; the planner also sets it while planning). Each
tree runs its own ``bench/planner.py`` (both print the same JSON keys); the SPI-DP outer iteration
is timed by this tree's ``bench/spidp_iteration.py --iteration-only`` against each tree's
``spidp`` (the base commit's own script may not run: issue 16), so only the package differs.
Prints each figure per round, the medians, head / base, the load average around the runs, and a
final JSON line. ``--paired N`` also runs N rounds of the bench's problems in two long-lived
workers (``bench/paired_worker.py``, one per tree) that take turns problem by problem (which side
goes first alternates), so that the machine's drift, which moves whole runs by 10-40 % here,
falls on both sides alike: per figure the medians, the median of the per-problem ratios and the
ratio of the sums. ``--smoke`` is the test suite's run (seconds, also in a shallow clone): this tree
against its own HEAD, one round, the planner on 3 problems of one scene and no batch (no
batch-16 figures), one timed iteration without warm-up, and one paired round of the first problem.
The suite also runs ``--smoke --base 2ad86fe --no-planner`` where the clone holds that commit, so
that this tree's iteration bench keeps running on the issue's base (the base's own planner bench
knows none of the smoke options).

    .venv/bin/python bench/compare_commits.py [--base 2ad86fe] [--rounds 2] [--paired 0] [--quick]
                                              [--smoke] [--no-planner] [--no-iteration] [--keep]
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCENES = ["table_cupboard", "engine_block", "cluttered_cell"]   # bench/planner.py's
PLANNER_FIGURES = {
    "median_forward_ms": ("median_forward_ms",),
    "fwd_bwd_implicit_ms": ("median_fwd_bwd_ms", "implicit"),
    "fwd_bwd_unrolled_ms": ("median_fwd_bwd_ms", "unrolled"),
    "batch16_implicit_ms": ("batch16_fwd_bwd_ms", "implicit"),
    "batch16_unrolled_ms": ("batch16_fwd_bwd_ms", "unrolled"),
    "peak_rss_mb": ("peak_rss_mb",),
    "success_rate": ("success_rate",),
    "median_iterations": ("median_iterations",),
}
SMOKE_PLANNER_ARGS = ["--quick", "--scenes", "table_cupboard", "--unrolled-per-scene", "1", "--batch", ""]  # no batch
ITERATION_FIGURES = {
    "outer_iteration_s": ("outer_iteration_s",),
    "iteration_forward_s": ("forward_s",),
    "iteration_backward_s": ("backward_s",),
}


def git(*args: str, cwd: Path = ROOT) -> str:
    return subprocess.run(["git", *args], cwd=cwd, check=True, capture_output=True, text=True).stdout.strip()


def revision(commit: str) -> str:
    """``commit``'s short hash, or a clear stop where this clone does not hold it."""
    try:
        return git("rev-parse", "--short", "--verify", f"{commit}^{{commit}}")
    except subprocess.CalledProcessError:
        raise SystemExit(f"commit {commit} is not in this clone (not a git checkout, or a shallow clone: "
                         "git fetch --unshallow; --smoke compares against HEAD)") from None


def checkout(commit: str, where: Path) -> Path:
    """A detached worktree of ``commit`` whose packages import from its own files: the folders
    that pyproject maps into ``spidp`` (``package-dir``) are linked into its ``spidp/``, since the
    editable install of this tree would otherwise serve them."""
    git("worktree", "add", "--detach", str(where), commit)
    mapping = tomllib.loads((where / "pyproject.toml").read_text()).get("tool", {}).get("setuptools", {})
    for package, folder in mapping.get("package-dir", {}).items():
        parts = package.split(".")
        if len(parts) == 2 and parts[0] == "spidp" and not (where / "spidp" / parts[1]).exists():
            (where / "spidp" / parts[1]).symlink_to(Path("..") / folder)
    return where


def last_json(text: str) -> dict:
    for line in reversed(text.strip().splitlines()):
        if line.startswith("{"):
            return json.loads(line)
    raise ValueError("no JSON line in the output")


def run(tree: Path, script: Path, args: list[str], timeout: float) -> tuple[dict, float, float]:
    """One bench process with ``tree``'s spidp; returns its JSON line, wall time and load average."""
    env = dict(os.environ, PYTHONPATH=str(tree), OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, str(script), *args], cwd=tree, env=env, capture_output=True,
                          text=True, timeout=timeout)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"{script.name} on {tree} failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    return last_json(proc.stdout), wall, os.getloadavg()[0]


class Worker:
    """``bench/paired_worker.py`` with ``tree``'s spidp, answering one request at a time."""

    def __init__(self, tree: Path, per_scene: int, scenes: str) -> None:
        env = dict(os.environ, PYTHONPATH=str(tree), OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
        self.tree = tree
        self.n: int | None = None
        self.err = tempfile.TemporaryFile(mode="w+")   # not a pipe: nobody reads it until the worker fails
        self.proc = subprocess.Popen([sys.executable, str(ROOT / "bench" / "paired_worker.py"),
                                      str(ROOT / "bench" / "data" / "planner_problems.pt"), str(per_scene), scenes],
                                     cwd=tree, env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     stderr=self.err, text=True)

    def ready(self) -> int:
        """Waits for the worker's problems to load; their count."""
        if self.n is None:
            self.n = int(self._line().split()[1])
        return self.n

    def _line(self) -> str:
        line = self.proc.stdout.readline()
        if not line:
            code = self.proc.wait()
            self.err.seek(0)
            raise SystemExit(f"paired worker on {self.tree} stopped ({code}):\n{self.err.read()[-3000:]}")
        return line

    def ask(self, what: str, arg: int) -> float:
        self.proc.stdin.write(f"{what} {arg}\n")
        self.proc.stdin.flush()
        return float(self._line())

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait()
        self.err.close()


def paired(base: Path, rounds: int, per_scene: int, scenes: str, batch: int, limit: int | None = None) -> dict:
    """``rounds`` rounds of every problem (the first ``limit``) forward and implicit fwd+bwd (and
    ``batch``, 0: none), base and head taking turns; per figure the medians, median per-problem
    ratio and sum ratio."""
    sides = {}
    try:
        sides = {"base": Worker(base, per_scene, scenes), "head": Worker(ROOT, per_scene, scenes)}
        n = min(w.ready() for w in sides.values())
        asks = [(what, k) for what in ("fwd", "implicit") for k in range(min(n, limit or n))] + \
            ([("batch", batch)] if batch else [])
        times: dict[str, dict[str, list[float]]] = {"base": {}, "head": {}}
        for r in range(rounds):
            for i, (what, k) in enumerate(asks):
                for side in (("base", "head") if (r + i) % 2 == 0 else ("head", "base")):
                    times[side].setdefault(what, []).append(sides[side].ask(what, k))
    finally:
        for w in sides.values():
            w.close()
    names = {"fwd": "forward_ms", "implicit": "fwd_bwd_implicit_ms", "batch": f"batch{batch}_implicit_ms"}
    out = {}
    for what, b in times["base"].items():
        h = times["head"][what]
        out[names[what]] = {"base": round(statistics.median(b), 3), "head": round(statistics.median(h), 3),
                            "median_ratio": round(statistics.median(y / x for x, y in zip(b, h)), 4),
                            "sum_ratio": round(sum(h) / sum(b), 4), "pairs": len(b)}
    return out


def pick(data: dict, path: tuple[str, ...]):
    for key in path:
        data = data[key]
    return data


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", default=None, help="commit to compare against (default 2ad86fe, --smoke HEAD)")
    ap.add_argument("--rounds", type=int, default=2, help="runs per side and bench (default 2)")
    ap.add_argument("--quick", action="store_true",
                    help="short settings: bench/planner.py --quick, spidp_iteration --repeats 1, one round")
    ap.add_argument("--smoke", action="store_true",
                    help="seconds: HEAD against this tree, one round, 3 planner problems, one timed iteration")
    ap.add_argument("--no-planner", action="store_true")
    ap.add_argument("--no-iteration", action="store_true")
    ap.add_argument("--paired", type=int, default=None,
                    help="rounds of the problems in two workers taking turns problem by problem "
                         "(default 0; --smoke: 1 unless --no-planner)")
    ap.add_argument("--keep", action="store_true", help="keep the base worktree (its path is printed)")
    ap.add_argument("--timeout", type=float, default=1800.0, help="seconds per bench process")
    args = ap.parse_args()
    base_commit = args.base or ("HEAD" if args.smoke else "2ad86fe")
    rounds = 1 if args.quick or args.smoke else args.rounds
    planner_args = SMOKE_PLANNER_ARGS if args.smoke else ["--quick"] if args.quick else []
    iteration_args = ["--iteration-only", "--repeats", "1" if args.quick or args.smoke else "7"] + \
        (["--warmup", "0"] if args.smoke else [])
    planner_figures = {k: v for k, v in PLANNER_FIGURES.items() if not (args.smoke and k.startswith("batch16"))}
    base_rev = revision(base_commit)
    head_rev = git("rev-parse", "--short", "HEAD") + ("+dirty" if git("status", "--porcelain", "-uno") else "")
    tmp = Path(tempfile.mkdtemp(prefix="spidp-base-"))
    base = checkout(base_commit, tmp / "tree")
    results: dict[str, dict[str, list]] = {"base": {}, "head": {}}
    loads: list[float] = [os.getloadavg()[0]]
    benches = ([] if args.no_planner else [("planner", "bench/planner.py", planner_args, planner_figures, False)]) + \
              ([] if args.no_iteration else [("iteration", "bench/spidp_iteration.py", iteration_args,
                                             ITERATION_FIGURES, True)])
    try:
        for k in range(rounds):
            order = [("base", base), ("head", ROOT)] if k % 2 == 0 else [("head", ROOT), ("base", base)]
            for name, script, bench_args, figures, own_script in benches:
                for side, tree in order:
                    path = ROOT / script if own_script else tree / script
                    data, wall, load = run(tree, path, bench_args, args.timeout)
                    loads.append(load)
                    for fig, where in figures.items():
                        results[side].setdefault(fig, []).append(pick(data, where))
                    print(f"round {k + 1} {name:9s} {side}: {wall:6.1f} s, load {load:.2f}", flush=True)
        pair_rounds = args.paired if args.paired is not None else int(args.smoke and not args.no_planner)
        pairs = paired(base, pair_rounds, 3 if args.smoke or args.quick else 20,
                       "table_cupboard" if args.smoke else ",".join(SCENES), 0 if args.smoke or args.quick else 16,
                       limit=1 if args.smoke else None) if pair_rounds else {}
        loads.append(os.getloadavg()[0])
    finally:
        if args.keep:
            print(f"base worktree kept: {base}")
        else:
            git("worktree", "remove", "--force", str(base))
            shutil.rmtree(tmp, ignore_errors=True)
    print()
    print(f"base {base_rev} vs head {head_rev}, {rounds} round(s), one torch thread; "
          f"load average {min(loads):.2f}-{max(loads):.2f} (2-core machine: 2 = busy)")
    print(f"{'figure':22s} {'base runs':>22s} {'head runs':>22s} {'base':>9s} {'head':>9s} {'head/base':>9s}")
    summary = {}
    for fig in results["head"]:
        b, h = results["base"][fig], results["head"][fig]
        mb, mh = statistics.median(b), statistics.median(h)
        ratio = mh / mb if mb else float("nan")
        summary[fig] = {"base": round(mb, 4), "head": round(mh, 4), "ratio": round(ratio, 3),
                        "base_runs": b, "head_runs": h}
        fmt = lambda xs: " ".join(f"{x:.4g}" for x in xs)  # noqa: E731
        print(f"{fig:22s} {fmt(b):>22s} {fmt(h):>22s} {mb:9.4g} {mh:9.4g} {ratio:9.3f}")
    if pairs:
        print(f"\npaired, {pair_rounds} round(s), base and head taking turns problem by problem:")
        print(f"{'figure':22s} {'base median':>12s} {'head median':>12s} {'median ratio':>12s} {'sum ratio':>10s} {'pairs':>6s}")
        for fig, v in pairs.items():
            print(f"{fig:22s} {v['base']:12.4g} {v['head']:12.4g} {v['median_ratio']:12.4f} {v['sum_ratio']:10.4f} "
                  f"{v['pairs']:6d}")
    print(json.dumps({"base": base_rev, "head": head_rev, "rounds": rounds, "paired_rounds": pair_rounds,
                      "quick": args.quick, "smoke": args.smoke,
                      "load_min": round(min(loads), 2), "load_max": round(max(loads), 2), "figures": summary,
                      "paired": pairs}))


if __name__ == "__main__":
    main()
