"""Time to load a trained run and to evaluate it, as a user sees them.

Usage: python benchmarks/policy_loading.py [--run results/reference] [--repeats 3]

Prints, for a run directory (default the committed 5-seed reference):

* ``wavefront_rl.load_policy(run)`` in a fresh Python process after ``import wavefront_rl``
  (median of ``--repeats`` processes; the import itself is reported apart);
* ``wavefront-rl evaluate RUN`` (all seeds, the 100 benchmark screens) as a whole command,
  wall clock, in a fresh process (median of ``--repeats``).

Targets (issue: one way to do each thing): ``load_policy`` of a 5-seed run under 2 s and
``evaluate`` of it well under a minute on the 2-core machine.
"""

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

LOAD = """
import time
t0 = time.perf_counter()
import wavefront_rl
t1 = time.perf_counter()
policy = wavefront_rl.load_policy({run!r})
t2 = time.perf_counter()
print(t1 - t0, t2 - t1)
"""


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", default="results/reference")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    run = str(Path(args.run).resolve())
    seeds = json.loads((Path(run) / "summary.json").read_text())["final_benchmark_strehl_per_seed"]
    imports, loads, evals = [], [], []
    for _ in range(args.repeats):
        out = subprocess.run([sys.executable, "-c", LOAD.format(run=run)], check=True,
                             capture_output=True, text=True).stdout.split()
        imports.append(float(out[0]))
        loads.append(float(out[1]))
        with tempfile.TemporaryDirectory() as tmp:
            t = time.perf_counter()
            subprocess.run([sys.executable, "-m", "wavefront_rl.cli", "evaluate", run, "--output",
                            str(Path(tmp) / "ev.json")], check=True, capture_output=True)
            evals.append(time.perf_counter() - t)
    print(f"run: {run} ({len(seeds)} seeds)")
    print(f"import wavefront_rl:        {statistics.median(imports):6.2f} s")
    print(f"load_policy(run):           {statistics.median(loads):6.2f} s   (target < 2 s)")
    print(f"wavefront-rl evaluate run:  {statistics.median(evals):6.2f} s   (whole command, target well under 60 s)")


if __name__ == "__main__":
    main()
