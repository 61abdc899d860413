"""Parse and re-emit speed of the URScript frontend on a generated PolyScope-style program.

Generates a deterministic 3000-line e-Series export (waypoint globals, labelled moves, waits,
I/O, force nodes), then times ``parse`` and a no-op re-emit that splices every number's own
text back at its span. Prints the figures and ends with one JSON line.

Run: .venv/bin/python bench/parse.py [--lines N] [--repeats R] [--smoke]

``--smoke``: 200 lines, one repeat (the test suite's run, under a second).
"""
from __future__ import annotations

import argparse
import json
import random
import time

from spidp.lang import ir
from spidp.frontends.urscript import parse


def _pose(rng: random.Random) -> str:
    vals = [rng.uniform(-0.8, 0.8) for _ in range(3)] + [rng.uniform(-3.1, 3.1) for _ in range(3)]
    return "p[" + ", ".join(f"{v:.12f}".replace("0.", ".", 1) for v in vals) + "]"


def _joints(rng: random.Random) -> str:
    return "[" + ", ".join(repr(rng.uniform(-6.28, 6.28)) for _ in range(6)) + "]"


def generate_program(lines: int, seed: int = 7) -> str:
    """A PolyScope-like program of about ``lines`` lines (exactly, when lines >= 40)."""
    rng = random.Random(seed)
    head = ["def Bench_Program():", "  set_gravity([0.0, 0.0, 9.82])",
            "  set_tcp(p[0.0,0.0,0.15,0.0,0.0,0.0])", "  set_payload(1.25, [0.0, 0.0, 0.05])",
            "  set_tool_voltage(0)", "  set_safety_mode_transition_hardness(1)"]
    body: list[str] = []
    n = 0
    while len(head) + len(body) + 3 < lines:
        n += 1
        kind = n % 5
        if kind == 0:
            body.append(f'    $ {n} "Wait: 0.{n % 9 + 1}" "noBreak"')
            body.append(f"    sleep(0.{n % 9 + 1})")
        elif kind == 1:
            body.append(f"  global Waypoint_{n}_p={_pose(rng)}")
            body.append(f"  global Waypoint_{n}_q={_joints(rng)}")
            body.append(f'    $ {n} "Waypoint_{n}" "breakAfter"')
            body.append(f"    movej(get_inverse_kin(Waypoint_{n}_p, qnear=Waypoint_{n}_q), "
                        f"a=1.3962634015954636, v=1.0471975511965976)")
        elif kind == 2:
            body.append(f"    movel({_pose(rng)}, a=1.2, v=0.25, r=0.0{n % 7})  # approach")
        elif kind == 3:
            body.append(f"    set_standard_digital_out({n % 8}, {rng.choice(['True', 'False'])})")
        else:
            body.append("    force_mode(tool_pose(), [0, 0, 1, 0, 0, 0], [0.0, 0.0, -11.0, 0.0, 0.0, 0.0],"
                        " 2, [0.1, 0.1, 0.01, 0.3490658503988659, 0.3490658503988659, 0.3490658503988659])")
    out = head + ["  while (True):"] + body[: max(0, lines - len(head) - 3)] + ["  end", "end"]
    return "\n".join(out) + "\n"


def re_emit(program: ir.Program) -> str:
    """Splice every number's own text back at its span (a no-op edit)."""
    text = program.source.text
    pieces: list[str] = []
    pos = 0
    for node in sorted((n for n in program.walk() if isinstance(n, ir.Number)),
                       key=lambda n: n.span.start):
        pieces.append(text[pos:node.span.start])
        pieces.append(node.text)
        pos = node.span.end
    pieces.append(text[pos:])
    return "".join(pieces)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--lines", type=int, default=None, help="program length (default 3000, smoke 200)")
    ap.add_argument("--repeats", type=int, default=None, help="timed runs, best taken (default 5, smoke 1)")
    ap.add_argument("--smoke", action="store_true", help="200 lines, one repeat (under a second)")
    args = ap.parse_args()
    lines = args.lines or (200 if args.smoke else 3000)
    repeats = args.repeats or (1 if args.smoke else 5)
    text = generate_program(lines)
    n_lines = text.count("\n")
    parse(text)  # build the parser outside the timing
    parse_times, emit_times = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        program = parse(text, "bench.script")
        t1 = time.perf_counter()
        out = re_emit(program)
        t2 = time.perf_counter()
        if out != text:
            raise SystemExit("re-emit changed the text")
        parse_times.append(t1 - t0)
        emit_times.append(t2 - t1)
    parse_s, emit_s = min(parse_times), min(emit_times)
    total = parse_s + emit_s
    n_numbers = sum(isinstance(n, ir.Number) for n in program.walk())
    print(f"{n_lines} lines, {len(text)} chars, {n_numbers} numbers; best of {repeats}")
    print(f"parse {parse_s * 1e3:.1f} ms, re-emit {emit_s * 1e3:.1f} ms, total {total * 1e3:.1f} ms, "
          f"{n_lines / total:,.0f} lines/s")
    print(json.dumps({"lines": n_lines, "parse_s": round(parse_s, 4), "emit_s": round(emit_s, 4),
                      "total_s": round(total, 4), "lines_per_s": round(n_lines / total)}))


if __name__ == "__main__":
    main()
