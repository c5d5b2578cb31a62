"""What a benchmark ran on, and how fast the host was at the time (not part of the test suite).

    python3 bench/host.py

A shared or virtual host's speed changes while it runs; the 2-core VM these figures come from
ran up to 1.8 times slower for an hour at a time. A figure with no measure of the host's speed
beside it cannot be compared with one taken at another time, so every benchmark prints
``describe()`` first (and the long ones print ``speed()`` again at the end): the CPU, the cores,
Python, and two probes of the moment: an interpreter's start (``python3 -c pass``) and a fixed
pure-Python loop. Both grow when the host slows.
"""

from __future__ import annotations

import os
import platform
import statistics
import subprocess
import sys
import time


def cpu_model() -> str:
    """The CPU's model name (Linux), else what ``platform`` knows."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def interpreter_start_ms(runs: int = 5) -> float:
    """Median wall time of ``python3 -c pass`` [ms] over ``runs`` starts."""
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-c", "pass"], check=True, timeout=60)
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def loop_ms(runs: int = 5) -> float:
    """Median wall time of a fixed pure-Python loop (200,000 multiply-adds) [ms]."""
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        total = 0
        for i in range(200_000):
            total += i * i
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def speed() -> str:
    """The host's speed now: the two probes, one line."""
    return f"host speed now: python3 -c pass {interpreter_start_ms():.0f} ms, reference loop {loop_ms():.1f} ms"


def describe() -> str:
    """The machine and its speed now, one line (``machine: ...``)."""
    return f"machine: {cpu_model()}, {os.cpu_count()} cores, Python {platform.python_version()}; {speed()}"


if __name__ == "__main__":
    print(describe())
