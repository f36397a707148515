"""Turnaround of the command-line tool: the CPU time of a command run twice with a fresh compilation cache.

Each command runs as its own process (as a user runs it), first with an empty cache folder
(``CTPG_CACHE_DIR``), then again, identically, with the cache the first run left. The CPU time
(user + system, of the process and its children, ``resource.getrusage``) of each run and their
ratio are printed and, with ``--json``, written to a file. ``python -c pass`` is the floor of any
process. Run one benchmark at a time on a quiet machine; repeat it before trusting a number.

    python docs/examples/turnaround.py --repeats 2 --json docs/turnaround.json

Issue #35's targets: a second ``simulate`` of one scenario at most 0.5 of the first, a second
``validate --samples 1000`` at most 0.6 of the first, ``ctpg --help`` under 0.3 s of CPU.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

CTPG = [sys.executable, "-m", "ctpg.cli"]
#: name -> argv after ``ctpg`` (``{out}``: a fresh folder per run)
COMMANDS = {
    "help": ["--help"],
    "simulate": ["simulate", "missile", "--gains", "0.2,1,0.5", "--scenario", "h0=5000,V0=800,az_cmd=10"],
    "validate": ["validate", "missile", "--gains", "0.2,1,0.5", "--samples", "1000", "--no-progress", "--no-figures",
                 "--out", "{out}"],
}


def cpu_of(argv: list[str], env: dict[str, str]) -> float:
    """CPU seconds (user + system) of one process run to its end; raises if it fails."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    subprocess.run(argv, env=env, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def measure(name: str, argv: list[str], repeats: int) -> dict[str, object]:
    """First (empty cache) and second (warm cache) CPU time of ``ctpg argv``, ``repeats`` times each."""
    firsts, seconds = [], []
    for _ in range(repeats):
        cache = Path(tempfile.mkdtemp(prefix="ctpg-turnaround-"))
        env = {k: v for k, v in os.environ.items() if k not in ("JAX_COMPILATION_CACHE_DIR", "EQX_ON_ERROR")}
        env["CTPG_CACHE_DIR"] = str(cache)
        try:
            runs = []
            for _second in (False, True):
                out = cache.parent / f"{cache.name}-out"
                shutil.rmtree(out, ignore_errors=True)
                runs.append(cpu_of([*CTPG, *(a.replace("{out}", str(out)) for a in argv)], env))
                shutil.rmtree(out, ignore_errors=True)
        finally:
            shutil.rmtree(cache, ignore_errors=True)
        firsts.append(runs[0])
        seconds.append(runs[1])
    first, second = statistics.median(firsts), statistics.median(seconds)
    return {"command": "ctpg " + " ".join(argv), "first_cpu_s": firsts, "second_cpu_s": seconds,
            "first_median_s": first, "second_median_s": second, "ratio": second / first}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--only", nargs="*", choices=sorted(COMMANDS), help="these commands only")
    ap.add_argument("--json", type=Path, help="write the results here")
    args = ap.parse_args()
    floor = statistics.median(cpu_of([sys.executable, "-c", "pass"], dict(os.environ)) for _ in range(5))
    rows = {}
    for name in args.only or COMMANDS:
        rows[name] = r = measure(name, COMMANDS[name], args.repeats)
        print(f"{name:9s} first {r['first_median_s']:6.2f} s  second {r['second_median_s']:6.2f} s  ratio {r['ratio']:.2f}"
              f"   ({r['command']})", flush=True)
    print(f"python -c pass: {floor:.3f} s of CPU")
    if args.json:
        args.json.write_text(json.dumps({"machine": f"{platform.node()} ({os.cpu_count()} cores, {platform.machine()})",
                                         "python_pass_cpu_s": floor, "repeats": args.repeats, "commands": rows}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
