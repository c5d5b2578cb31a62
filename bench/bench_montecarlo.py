"""The Monte Carlo command's wall time, whole (not part of the test suite).

    python3 bench/bench_montecarlo.py [--runs 5] [--baseline-rev c0dc80c]

Runs ``lcv montecarlo antipodal --trials 10000 --low -1 --high 1 --order sequential`` as a user
does (a fresh interpreter each time, the histogram written), ``--runs`` times, and prints the
median and range of the wall time, twice: with the interpreter's bytecode cache (as an installed
Python runs; a warm-up run writes it) and without it (``PYTHONDONTWRITEBYTECODE=1``, as this
machine's sandbox sets: every module of the command and of its worker process is compiled at
every start). With ``--baseline-rev``, the same command from a git worktree of that revision runs
in the same session, alternating with this one, as the baseline.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import host

ROOT = Path(__file__).resolve().parent.parent
COMMAND = ["montecarlo", "antipodal", "--trials", "10000", "--low", "-1", "--high", "1", "--order", "sequential"]


def one_run(tree: Path, out: Path, bytecode_cache: bool) -> float:
    """Wall time [s] of the whole command run from source tree ``tree``; the picture must exist."""
    env = dict(os.environ, PYTHONPATH=str(tree))
    if bytecode_cache:
        env.pop("PYTHONDONTWRITEBYTECODE", None)
    else:
        env["PYTHONDONTWRITEBYTECODE"] = "1"
    t0 = time.perf_counter()
    subprocess.run(
        [sys.executable, "-m", "lcv", *COMMAND, "--out", str(out), "--force"],
        cwd=tree,
        env=env,
        check=True,
        stdout=subprocess.DEVNULL,
        timeout=120,
    )
    wall = time.perf_counter() - t0
    if not (out / "histogram.png").is_file():
        raise SystemExit(f"{tree}: no histogram written")
    return wall


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--baseline-rev", help="a git revision to time the same command from (a worktree)")
    args = ap.parse_args(argv)
    trees = {"this tree": ROOT}
    with tempfile.TemporaryDirectory(prefix="lcv-bench-mc-") as tmp:
        if args.baseline_rev:
            base = Path(tmp) / "baseline"
            subprocess.run(
                ["git", "-C", str(ROOT), "worktree", "add", "--detach", str(base), args.baseline_rev],
                check=True,
                capture_output=True,
            )
            trees[f"baseline {args.baseline_rev}"] = base
        try:
            print(f"{host.describe()}; lcv {' '.join(COMMAND)}", flush=True)
            for cache in (True, False):
                for tree in trees.values():
                    if cache:  # writes the bytecode cache
                        one_run(tree, Path(tmp) / "warm-up", True)
                times: dict[str, list[float]] = {name: [] for name in trees}
                for _ in range(args.runs):  # alternate, so both see the same machine
                    for name, tree in trees.items():
                        time.sleep(1.0)  # the previous run's worker processes have exited
                        times[name].append(one_run(tree, Path(tmp) / name.replace(" ", "_"), cache))
                label = "with the bytecode cache" if cache else "PYTHONDONTWRITEBYTECODE=1"
                for name, ts in times.items():
                    print(
                        f"  {label:26s} {name:22s} median {statistics.median(ts):.3f} s over {len(ts)} "
                        f"runs (min {min(ts):.3f}, max {max(ts):.3f})"
                    )
            print(f"at the end: {host.speed()}")
        finally:
            if args.baseline_rev:
                subprocess.run(
                    ["git", "-C", str(ROOT), "worktree", "remove", "--force", str(Path(tmp) / "baseline")],
                    capture_output=True,
                )
    return 0


if __name__ == "__main__":
    sys.exit(main())
