"""Write the docs site's benchmark page from a run of the benchmarks (not part of the test suite).

    python3 bench/docs_page.py [--out docs/benchmarks.md] [--quick]

Runs each benchmark below as its own process, in turn, on this machine, and writes what each
printed (every one prints its baseline beside its figures, and the host's speed first) into one
page, headed by the machine it ran on. The page holds the figures of one run and nothing else:
run it again to replace them. ``--quick``: fewer rounds and sizes (minutes, not a quarter hour).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import host  # noqa: E402

#: (title, what it measures and against what, script and arguments, quick arguments)
BENCHES = [
    (
        "The batch engine",
        "Wall times of each task's preset episode in both orders and of the 10,000-trial antipodal Monte "
        "Carlo, with the law compiled (lcv.kernel) beside numpy's law (the baseline), in the same run.",
        ["bench_batch.py", "--repeat", "3"],
        ["bench_batch.py", "--repeat", "1"],
    ),
    (
        "The Monte Carlo command, whole",
        "`lcv montecarlo antipodal --trials 10000` as a user runs it (a fresh interpreter, the histogram "
        "written): median and range, with and without the bytecode cache.",
        ["bench_montecarlo.py", "--runs", "5"],
        ["bench_montecarlo.py", "--runs", "2"],
    ),
    (
        "Lockstep through robot processes",
        "Steps per second with one OS process per robot, beside a bare zenoh-python lockstep loop over the "
        "same mutual TLS and access rules (the baseline), rounds alternating.",
        ["bench_distributed.py", "--seconds", "5", "--skip-realtime"],
        ["bench_distributed.py", "--seconds", "2", "--sizes", "4", "15", "--rounds", "1", "--skip-realtime"],
    ),
    (
        "Batch rows on a Dask cluster",
        "The antipodal Monte Carlo and episodes of the 100-robot pattern through this machine's pool (the "
        "baseline), a one-worker and a two-worker Dask cluster on this machine, the overhead per chunk, and a "
        "simulated scale-up to more workers.",
        ["bench_cluster.py", "--repeat", "3"],
        ["bench_cluster.py", "--repeat", "1", "--pattern-rows", "100"],
    ),
    (
        "Memory of an agent process",
        "Resident memory of each agent of a real-time swarm in a robot's venv as `lcv deploy` installs it, "
        "beside a bare zenoh client session.",
        ["bench_memory.py"],
        ["bench_memory.py"],
    ),
]


def run(args: list[str], timeout_s: float) -> tuple[str, float]:
    t0 = time.monotonic()
    r = subprocess.run(
        [sys.executable, str(HERE / args[0]), *args[1:]],
        capture_output=True,
        text=True,
        timeout=timeout_s,
        stdin=subprocess.DEVNULL,
    )
    text = r.stdout.rstrip()
    if r.returncode != 0:
        text += f"\n(exit code {r.returncode})\n" + r.stderr.strip()[-2000:]
    return text, time.monotonic() - t0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=str(HERE.parent / "docs" / "benchmarks.md"))
    ap.add_argument("--quick", action="store_true", help="fewer rounds and sizes")
    ap.add_argument("--timeout", type=float, default=1800.0, help="seconds for each benchmark at most")
    args = ap.parse_args(argv)
    lines = [
        "# Benchmarks",
        "",
        f"One run of `python3 bench/docs_page.py{' --quick' if args.quick else ''}` on "
        f"{time.strftime('%Y-%m-%d')}, on this machine:",
        "",
        f"    {host.describe()}",
        "",
        "A shared or virtual host's speed changes while it runs, so each benchmark prints the host's "
        "speed and measures its baseline in the same run: compare a figure with the one beside it, "
        "not with a figure of another run. Run the script again to replace this page.",
        "",
    ]
    for title, what, full, quick in BENCHES:
        print(f"{title} ...", file=sys.stderr, flush=True)
        text, took = run(quick if args.quick else full, args.timeout)
        lines += [
            f"## {title}",
            "",
            what,
            "",
            f"`python3 bench/{' '.join(quick if args.quick else full)}` ({took:.0f} s):",
            "",
            "```text",
            text,
            "```",
            "",
        ]
    Path(args.out).write_text("\n".join(lines))
    print(f"wrote {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
